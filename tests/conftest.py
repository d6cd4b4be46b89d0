"""Shared fixtures: a tiny policy config and a synthetic window dataset that train in seconds."""

from __future__ import annotations

import os
import tempfile

# the tests name their backend where it matters; the default `auto` would measure candidates in every test that
# builds a controller (tests/test_auto_backend.py tests auto itself)
os.environ.setdefault("RTIDP_BACKEND", "graph")
from typing import TYPE_CHECKING

import numpy as np
import pytest
import torch

from rtidp.checkout import set_checkout_defaults
from rtidp.config import DataConfig, ModelConfig, PolicyConfig, TrainConfig, default_pusht_zarr

set_checkout_defaults()  # the shared Push-T zarr beside the checkout, as the `rtidp` command finds it
# compiled graphs go to a cache of this test session (workers spawned by evaluations inherit it), not the user's
os.environ.setdefault("RTIDP_CACHE", tempfile.mkdtemp(prefix="rtidp-test-cache-"))
from rtidp.data.dataset import WindowDataset
from rtidp.data.windows import window_indices

if TYPE_CHECKING:
    from rtidp.data.robomimic_hdf5 import Demo


def tiny_config(**train: object) -> PolicyConfig:
    kw: dict = dict(batch_size=16, warmup_steps=2, max_steps=40, val_every=10, checkpoint_every=10,
                    snapshot_every=0, num_threads=1)
    kw.update(train)
    tc = TrainConfig(**kw)
    return PolicyConfig(
        data=DataConfig(horizon=16, n_obs_steps=2, n_action_steps=8),
        model=ModelConfig(obs_dim=20, action_dim=2, down_dims=(16, 32), diffusion_step_embed_dim=16),
        train=tc,
    )


def synthetic_dataset(n_episodes: int = 6, length: int = 40, seed: int = 0) -> WindowDataset:
    """Smooth random trajectories; actions are a fixed function of the observation, so they are learnable."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, length)
    obs, act = [], []
    for _ in range(n_episodes):
        phase = rng.uniform(0, 2 * np.pi, size=20)
        o = 200 + 100 * np.sin(2 * np.pi * t[:, None] + phase[None, :])
        obs.append(o)
        act.append(o[:, :2] + 10)
    obs_a = torch.tensor(np.concatenate(obs), dtype=torch.float32)
    act_a = torch.tensor(np.concatenate(act), dtype=torch.float32)
    ends = np.arange(1, n_episodes + 1) * length
    train = np.ones(n_episodes, dtype=bool)
    train[-1] = False
    tw = torch.from_numpy(window_indices(ends, 16, 1, 7, train))
    vw = torch.from_numpy(window_indices(ends, 16, 1, 7, ~train))
    return WindowDataset(obs_a, act_a, tw, vw, int(train.sum()), 1)


@pytest.fixture
def pusht_zarr():
    """The Push-T demonstrations. Missing: the test is skipped with where to get them, except in CI (CI=true),
    which has shared/ and must run every test."""
    from rtidp.data.pusht_download import HOW

    path = default_pusht_zarr()
    if not path.exists():
        msg = f"Push-T dataset not found at {path}: {HOW}"
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture
def one_thread():
    """Tiny networks run fastest single-threaded (and do not spin against a busy machine)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tiny_policy(cfg: PolicyConfig | None = None, obs: torch.Tensor | None = None, action: torch.Tensor | None = None,
                seed: int = 0):
    """A randomly initialised tiny policy with normalisers fitted to `obs`/`action` (default: Push-T-like ranges)."""
    from rtidp.model.policy import DiffusionPolicy

    cfg = cfg or tiny_config()
    torch.manual_seed(seed)
    p = DiffusionPolicy(cfg)
    if obs is None:
        obs = torch.rand(100, cfg.model.obs_dim) * 512
    if action is None:
        action = obs[:, : cfg.model.action_dim]
    p.set_normalizers(obs, action)
    return p


def started_from_tiny_dp(cfg: PolicyConfig, batch: int):
    """A tiny DP, an SDP or CP network of `cfg` started from it (rtidp.model.init_from), and random inputs
    x (batch, horizon, 2), cond (batch, 40)."""
    from rtidp.model.init_from import init_from_dp
    from rtidp.model.policy import DiffusionPolicy

    dp = tiny_policy()
    student = DiffusionPolicy(cfg)
    init_from_dp(student, dp)
    g = torch.Generator().manual_seed(0)
    return dp, student, torch.randn(batch, cfg.data.horizon, 2, generator=g), torch.rand(batch, 40, generator=g)


ENV_ARGS = '{"env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": 20}}'


def synthetic_demos(n: int = 3, obs_dim: tuple[int, ...] = (10, 3, 4, 2), seed: int = 0) -> list["Demo"]:
    """Random robomimic-style demos of lengths 20, 25, ...; the gripper (last action dim) switches -1 -> +1 midway."""
    from rtidp.data.robomimic_hdf5 import Demo
    from rtidp.envs.robosuite_lowdim import OBS_KEYS

    rng = np.random.default_rng(seed)
    demos = []
    for i in range(n):
        length = 20 + 5 * i
        obs = {k: rng.normal(size=(length, d)) for k, d in zip(OBS_KEYS, obs_dim)}
        actions = np.concatenate([rng.uniform(-1, 1, (length, 6)), np.where(np.arange(length) > length // 2, 1.0, -1.0)[:, None]], 1)
        dones = np.zeros(length, dtype=np.int64)
        dones[-1] = 1
        demos.append(Demo(obs, actions, rng.normal(size=(length, 32)), np.zeros(length), dones, model_file=f"<mujoco {i}/>"))
    return demos


def lift_config(path, scale: float | None = None) -> PolicyConfig:
    """A tiny Lift-shaped policy config (19-d obs, 7-d action, gripper dim 6) reading `path`."""
    import dataclasses

    from rtidp.config import DiscreteConfig

    cfg = tiny_config()
    return dataclasses.replace(
        cfg, task="lift_lowdim", data=dataclasses.replace(cfg.data, path=str(path), val_ratio=0.34),
        model=dataclasses.replace(cfg.model, obs_dim=19, action_dim=7), discrete=DiscreteConfig((6,), scale),
    )


def kill_and_resume(config_file, tmp_path) -> tuple[dict, dict, dict]:
    """A real `rtidp train` of `config_file` (checkpoints every 5 steps) run 30 steps in one go, and again killed with
    SIGKILL after its first checkpoint, then resumed to step 30: (policy tensors of the uninterrupted run, its
    metadata, policy tensors of the resumed run)."""
    import signal
    import subprocess
    import sys
    import time

    from rtidp.model.checkpoint import read_file

    env = {**os.environ, "PYTHONUNBUFFERED": "1"}

    def train(out, *extra):
        return [sys.executable, "-m", "rtidp.cli", "train", "--config", str(config_file), "--out", str(out),
                *map(str, extra)]

    subprocess.run(train(tmp_path / "a", "--max-steps", 30), check=True, capture_output=True, env=env, timeout=300)
    b = tmp_path / "b"
    p = subprocess.Popen(train(b), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    t0 = time.perf_counter()
    while not (b / "latest.safetensors").exists() and time.perf_counter() - t0 < 240 and p.poll() is None:
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    step = read_file(b / "latest.safetensors")[1]["step"]
    assert 5 <= step < 30
    subprocess.run(train(b, "--resume", b / "latest.safetensors", "--max-steps", 30), check=True, capture_output=True,
                   env=env, timeout=300)
    ta, meta = read_file(tmp_path / "a" / "policy.safetensors")
    tb, _ = read_file(b / "policy.safetensors")
    return ta, meta, tb
