"""Push-T with Diffusion Policy's `pusht_image` observation: the 96x96 RGB frame and the agent position.

The frame is gym-pusht's own observation rendering (drawn at 512 px, resized to 96), which reproduces the frames
stored in the demonstrations' `data/img` (scripts/check_pusht_image.py: 99.65 % of pixel values equal, mean absolute
difference 0.08 of 255 over 100 recorded states; the rest are a few edge pixels per frame). Layout as DP's
PushTImageEnv hands it to its policy: image (3, 96, 96) float32 in [0, 1], agent_pos (2,) in pixels.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from rtidp.data.images import FLAT_OBS_DIM, IMAGE_SIZE, dataset_image
from rtidp.envs.pusht import WORKSPACE, PushTKeypointsEnv, StartMode


class FlatPushTImageEnv(gym.ObservationWrapper):
    """PushTImageEnv with the flat observation the policies take (rtidp.data.images.flat_image_obs's layout)."""

    def __init__(self, env: "PushTImageEnv") -> None:
        super().__init__(env)
        self.observation_space = spaces.Box(0.0, WORKSPACE, shape=(FLAT_OBS_DIM,), dtype=np.float32)

    def observation(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([observation["agent_pos"], observation["image"].reshape(-1)]).astype(np.float32)


class PushTImageEnv(gym.Env):
    """Push-T whose observation is {"image": (3, 96, 96), "agent_pos": (2,)}; physics, starts, reward and info are
    PushTKeypointsEnv's (info["state"] holds the 5-d state)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, start: StartMode = "dp", max_episode_steps: int = 300, render_size: int = 256) -> None:
        self.lowdim = PushTKeypointsEnv(start=start, max_episode_steps=max_episode_steps, render_size=render_size)
        if (self.lowdim.sim.observation_width, self.lowdim.sim.observation_height) != (IMAGE_SIZE, IMAGE_SIZE):
            raise RuntimeError("gym-pusht's observation frame is not 96x96; the dataset's frames are")
        self.render_mode = "rgb_array"
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0.0, 1.0, shape=(3, IMAGE_SIZE, IMAGE_SIZE), dtype=np.float32),
            "agent_pos": spaces.Box(0.0, WORKSPACE, shape=(2,), dtype=np.float32),
        })
        self.action_space = self.lowdim.action_space

    def frame(self) -> np.ndarray:
        """The current 96x96 RGB frame, uint8 (96, 96, 3), as the dataset stores it."""
        return self.lowdim.sim._render(visualize=False)

    def _obs(self, info: dict[str, Any]) -> dict[str, np.ndarray]:
        return {"image": dataset_image(self.frame()), "agent_pos": info["state"][:2].astype(np.float32)}

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        _, info = self.lowdim.reset(seed=seed, options=options)
        return self._obs(info), info

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        _, reward, terminated, truncated, info = self.lowdim.step(action)
        return self._obs(info), reward, terminated, truncated, info

    def render(self) -> np.ndarray:
        return self.lowdim.render()

    def close(self) -> None:
        self.lowdim.close()
