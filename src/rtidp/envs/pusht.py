"""Push-T with Diffusion Policy's `pusht_lowdim` observation, on top of gym-pusht's simulator.

The wrapped `gym_pusht.envs.PushTEnv` has the same physics as Diffusion Policy's env (PD-controlled kinematic
agent, 10 Hz control, 10 physics steps of 0.01 s per action), the same coverage reward and the same start-state
ordering quirk, so rollouts here are comparable with DP's `pusht_lowdim` evaluation: replaying the recorded
actions of DP's demonstrations from their first state reproduces the recorded states (scripts/check_pusht_env.py).
"""

from __future__ import annotations

from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gym_pusht.envs.pusht import PushTEnv
from gymnasium import spaces

from rtidp.tasks import DP_STARTS, START_STATES
from rtidp.envs.pusht_keypoints import block_center_of_gravity, body_keypoints, world_keypoints

WORKSPACE = 512.0
MIN_RENDER_SIZE = 96  # below this gym-pusht draws its action marker with zero thickness, which OpenCV rejects
StartMode = Literal["dp", "gym"]


def dp_start_state(seed: int) -> np.ndarray:
    """The start state Diffusion Policy's Push-T env draws for `seed` (legacy `np.random.RandomState`)."""
    rs = np.random.RandomState(seed)
    return np.array(
        [rs.randint(50, 450), rs.randint(50, 450), rs.randint(100, 400), rs.randint(100, 400),
         rs.randn() * 2 * np.pi - np.pi],
        dtype=np.float64,
    )


def legacy_preimage(state: np.ndarray) -> np.ndarray:
    """The `reset_to_state` that makes gym-pusht's position-then-angle reset land exactly on `state`.

    gym-pusht places the block origin at state[2:4] with angle 0 and then sets the angle, which rotates the
    body about its centre of gravity c (body frame) and so moves the origin to p + c - R(angle) c. Passing
    p = target - c + R(angle) c undoes that.
    """
    state = np.asarray(state, dtype=np.float64).copy()
    cog = np.array(block_center_of_gravity())
    c, s = np.cos(state[4]), np.sin(state[4])
    state[2:4] += np.array([[c, -s], [s, c]]) @ cog - cog
    return state


def lowdim_obs(state: np.ndarray) -> np.ndarray:
    """DP's 20-d observation of a 5-d state: 9 block keypoints (x0, y0, ..., x8, y8), then agent xy."""
    state = np.asarray(state, dtype=np.float64)
    return np.concatenate([world_keypoints(state).reshape(-1), state[:2]]).astype(np.float32)


class PushTKeypointsEnv(gym.Env):
    """Push-T with a 20-d keypoint observation and a target-agent-position action (pixels, 0..512).

    reward: coverage / 0.95 clipped to [0, 1]; terminated: coverage > 0.95; truncated: after
    `max_episode_steps` steps. info has `coverage`, `is_success`, `state` (5-d) and gym-pusht's own fields.

    Start states (`reset`):
      - start="dp": DP's start for the seed (`dp_start_state`), set as DP's legacy mode does: block
        position first, then angle, so the block ends rotated about its centre of gravity and its observed
        position differs from the drawn one. This is DP's evaluation distribution, and the demonstrations'
        too: episode i of pusht_cchi_v7_replay starts at the "dp" start for seed i.
      - start="gym": gym-pusht's own random start for the seed (uniform angle, same ordering quirk).
      - options={"state": s}: exactly the 5-d state s (observed state == s). gym-pusht's `reset_to_state`
        cannot do this, as it sets the angle after the position; the wrapper passes it the preimage
        (`legacy_preimage`) so its reset lands on s. Velocities start at zero; options["agent_velocity"]
        (px/s, 2-d) overrides the agent's.
    Every reset ends with one 0.01 s physics step, as DP's does; it moves nothing unless bodies overlap.
    A seed makes the start deterministic; without one, "dp" draws a seed from the env's generator.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, start: StartMode = "dp", max_episode_steps: int = 300, render_size: int = 256) -> None:
        if start not in START_STATES:
            raise ValueError(f"start must be 'dp' or 'gym', got {start!r}")
        if render_size < MIN_RENDER_SIZE:
            raise ValueError(f"render_size must be >= {MIN_RENDER_SIZE} (gym-pusht's marker), got {render_size}")
        self.start = start
        self.max_episode_steps = max_episode_steps
        self.render_mode = "rgb_array"
        self.sim = PushTEnv(obs_type="state", render_mode="rgb_array",
                            visualization_width=render_size, visualization_height=render_size)
        # the T's keypoints reach up to its largest keypoint radius beyond the walls (a start may overlap a wall);
        # Diffusion Policy's [0, 512] box is left by about 1 start in 60
        reach = float(np.linalg.norm(body_keypoints(), axis=1).max())
        low = np.concatenate([np.full(18, -reach), np.zeros(2)]).astype(np.float32)
        high = np.concatenate([np.full(18, WORKSPACE + reach), np.full(2, WORKSPACE)]).astype(np.float32)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = spaces.Box(0.0, WORKSPACE, shape=(2,), dtype=np.float32)
        self._steps = 0

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = options or {}
        if options.get("state") is not None:
            sim_options = {"reset_to_state": legacy_preimage(options["state"])}
        elif self.start == DP_STARTS:
            dp_seed = seed if seed is not None else int(self.np_random.integers(0, 2**31 - 1))
            sim_options = {"reset_to_state": dp_start_state(dp_seed)}
        else:
            sim_options = None
        state, info = self.sim.reset(seed=seed, options=sim_options)
        if options.get("agent_velocity") is not None:
            self.sim.agent.velocity = tuple(float(v) for v in options["agent_velocity"])
            info["vel_agent"] = np.array(self.sim.agent.velocity)
        self._steps = 0
        info["coverage"] = self.sim._get_coverage()  # gym-pusht's reset leaves it out
        return lowdim_obs(state), self._info(state, info)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        state, reward, terminated, _, info = self.sim.step(np.asarray(action, dtype=np.float64).reshape(2))
        self._steps += 1
        truncated = self._steps >= self.max_episode_steps
        return lowdim_obs(state), float(reward), bool(terminated), truncated, self._info(state, info)

    def render(self) -> np.ndarray:
        """RGB frame (render_size, render_size, 3) uint8 of the whole table, last action marked, for videos."""
        return self.sim.render()

    def close(self) -> None:
        self.sim.close()

    def _info(self, state: np.ndarray, info: dict[str, Any]) -> dict[str, Any]:
        coverage = float(info["coverage"])
        return {**info, "coverage": coverage, "is_success": coverage > self.sim.success_threshold,
                "state": np.asarray(state, dtype=np.float64)}
