"""The gym_pusht_image task (LeRobot image folders) against gym-pusht's own `pixels_agent_pos` observation."""

from __future__ import annotations

import gymnasium as gym
import gym_pusht  # noqa: F401 (registers gym_pusht/PushT-v0)
import numpy as np
import pytest

from rtidp.envs.registry import make_env


def _lerobot_obs(o: dict) -> np.ndarray:
    """gym-pusht's pixels_agent_pos as LeRobot feeds it: [agent_pos, pixels (H, W, 3) / 255 as (3, H, W)], flat."""
    img = np.moveaxis(o["pixels"].astype(np.float32) / 255.0, -1, 0)
    return np.concatenate([o["agent_pos"], img.reshape(-1)]).astype(np.float32)


@pytest.mark.parametrize("seed", [0, 100000])
def test_frames_and_rewards_equal_gym_pusht_pixels_agent_pos(seed):
    """Same seed (gym-pusht's starts), same actions: the flat observation is gym-pusht's frame and agent position
    exactly, and the rewards and successes are gym-pusht's."""
    ours = make_env("gym_pusht_image", start="gym")
    theirs = gym.make("gym_pusht/PushT-v0", obs_type="pixels_agent_pos", max_episode_steps=300)
    o, _ = ours.reset(seed=seed)
    t, _ = theirs.reset(seed=seed)
    assert o.shape == (2 + 3 * 96 * 96,)
    np.testing.assert_allclose(o, _lerobot_obs(t), atol=1e-5)
    rng = np.random.default_rng(seed)
    for _ in range(6):
        a = rng.uniform(50, 450, size=2).astype(np.float32)
        o, r, term, _, info = ours.step(a)
        t, rt, tterm, _, tinfo = theirs.step(a)
        np.testing.assert_allclose(o, _lerobot_obs(t), atol=1e-5)
        assert r == pytest.approx(rt, abs=1e-12) and term == tterm and info["is_success"] == tinfo["is_success"]
    assert np.ptp(o[2:]) > 0.5  # a real frame, not a blank one
