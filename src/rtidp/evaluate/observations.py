"""Observation histories to time predictions on: the policy's own demonstrations when they are there, else the
task's simulator (so latency needs no dataset), else values drawn in the policy's observation range."""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import numpy as np
import torch

log = logging.getLogger(__name__)
SIM_STEPS = 8  # random actions after each reset: windows a little into an episode, not only its first frame


def observation_sample(policy: Any, n: int = 256, seed: int = 0, dataset: str | None = None) -> torch.Tensor:
    """(n, To, obs_dim) raw observation histories for latency timing.

    dataset: the demonstrations to draw from (None: the policy config's data.path / $RTIDP_PUSHT_ZARR). When the
    file is not there, the histories come from the task's simulator (seeded resets and random actions), and for a
    task with no simulator here from uniform draws inside the observation normaliser's range; either is logged."""
    from rtidp.config import ConfigError
    from rtidp.data.dataset import sample_observations
    from rtidp.data.replay import DatasetError

    cfg = policy.cfg if dataset is None else dataclasses.replace(
        policy.cfg, data=dataclasses.replace(policy.cfg.data, path=str(dataset)))
    try:
        return sample_observations(cfg, n, seed)
    except (DatasetError, ConfigError, FileNotFoundError) as e:
        if dataset is not None:
            raise
        reason = str(e)
    from rtidp.envs.registry import available_tasks

    if cfg.task in available_tasks():
        log.info("latency timed on %d observation windows from the %s simulator (%s)", n, cfg.task, reason)
        return simulator_observations(cfg.task, cfg.data.n_obs_steps, n, seed)
    log.info("latency timed on %d observations drawn in the policy's observation range (%s; no %s simulator)",
             n, reason, cfg.task)
    g = torch.Generator().manual_seed(seed)
    u = torch.rand((n, cfg.data.n_obs_steps, cfg.model.obs_dim), generator=g) * 2 - 1
    return policy.obs_normalizer.unnormalize(u.to(policy.obs_normalizer.scale.dtype))


def simulator_observations(task: str, n_obs_steps: int, n: int, seed: int = 0) -> torch.Tensor:
    """n windows of n_obs_steps consecutive observations from seeded episodes of `task` under random actions."""
    from rtidp.envs.registry import make_env

    env = make_env(task)
    rng = np.random.default_rng(seed)
    env.action_space.seed(seed)
    windows: list[np.ndarray] = []
    episode = 0
    try:
        while len(windows) < n:
            obs, _ = env.reset(seed=seed + episode)
            episode += 1
            history = [np.asarray(obs, dtype=np.float32)] * n_obs_steps  # a new episode's window: its first obs repeated
            for _ in range(int(rng.integers(0, SIM_STEPS + 1))):
                obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
                history = history[1:] + [np.asarray(obs, dtype=np.float32)]
                if terminated or truncated:
                    break
            windows.append(np.stack(history))
    finally:
        env.close()
    return torch.from_numpy(np.stack(windows))
