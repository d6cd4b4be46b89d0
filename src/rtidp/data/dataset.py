"""A task's demonstrations as in-memory tensors plus train/val window indices."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from rtidp.config import PolicyConfig
from rtidp.data.gym_pusht_state import gym_pusht_obs
from rtidp.data.replay import DatasetError, ReplayBuffer, pusht_image_obs, pusht_lowdim_obs
from rtidp.data.robomimic_hdf5 import LowdimDemos, read_lowdim
from rtidp.data.windows import downsample_mask, val_mask, window_indices
from rtidp.tasks import BLOCKPUSH, OBS_KEYS, PUSHT_TASKS, TASKS as ROBOMIMIC_TASKS


@dataclass
class WindowDataset:
    """Whole-buffer obs/action tensors and the buffer indices of each training and validation window."""

    obs: torch.Tensor  # (N, obs_dim)
    action: torch.Tensor  # (N, action_dim)
    train_windows: torch.Tensor  # (n_train, horizon) long
    val_windows: torch.Tensor  # (n_val, horizon) long
    n_train_episodes: int
    n_val_episodes: int
    obs_steps: int | None = None  # gather only a window's first obs_steps observations (image policies); None: all

    def batch(self, windows: torch.Tensor, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        rows = windows[idx]
        return self.obs[rows[:, : self.obs_steps]], self.action[rows]


def check_array(cfg: PolicyConfig, path: str | Path, name: str, arr: np.ndarray) -> None:
    """`name` ("obs" or "action") read from `path` must have the model's width and hold only finite values."""
    dim = getattr(cfg.model, f"{name}_dim")
    if arr.shape[-1] != dim:
        raise DatasetError(f"{path}: {name} has {arr.shape[-1]} dims, config model.{name}_dim is {dim}")
    if not np.isfinite(arr).all():
        raise DatasetError(f"{path}: {name} contains NaN or inf")


def check_dataset(cfg: PolicyConfig) -> Path:
    """The configured dataset's path, if it is there; else a DatasetError that says how to get it (before any work)."""
    from rtidp.data.pusht_download import HOW

    if cfg.task in ROBOMIMIC_TASKS and not cfg.data.path:
        raise DatasetError(f"task {cfg.task!r} needs data.path: a robomimic hdf5 file (make one with `rtidp demos`)")
    if cfg.task == BLOCKPUSH and not cfg.data.path:
        raise DatasetError(f"task {BLOCKPUSH} needs data.path: a zarr replay buffer (make one with `rtidp demos {BLOCKPUSH}`)")
    path = cfg.data.resolved_path()
    if not path.exists():
        hint = HOW if cfg.task in PUSHT_TASKS else f"make it with `rtidp demos {cfg.task}` or give --dataset"
        raise DatasetError(f"dataset not found: {path}; {hint}")
    return path


def load_task_arrays(cfg: PolicyConfig) -> tuple[ReplayBuffer | LowdimDemos, np.ndarray, np.ndarray]:
    """Observation and action arrays of the configured task, checked against the model's dimensions.

    pusht_state and blockpush read Diffusion Policy's zarr replay buffer; the robosuite tasks read a robomimic hdf5 file
    (ours from `rtidp demos`, or a real robomimic low_dim.hdf5) with DP's low-dim observation keys.
    """
    check_dataset(cfg)
    if cfg.task in PUSHT_TASKS:
        buffer: ReplayBuffer | LowdimDemos = ReplayBuffer(cfg.data.resolved_path())
        obs = {"pusht_state": pusht_lowdim_obs, "gym_pusht_state": gym_pusht_obs}.get(cfg.task, pusht_image_obs)(buffer)  # type: ignore[arg-type]
        action = buffer.get("action").astype(np.float32)  # type: ignore[union-attr]
    elif cfg.task == BLOCKPUSH:  # DP's multimodal_push_seed.zarr layout: data/obs (N, 16), data/action (N, 2)
        buffer = ReplayBuffer(cfg.data.resolved_path())
        obs, action = buffer.get("obs").astype(np.float32), buffer.get("action").astype(np.float32)
    elif cfg.task in ROBOMIMIC_TASKS:
        if not cfg.data.path:
            raise DatasetError(f"task {cfg.task!r} needs data.path: a robomimic hdf5 file (make one with `rtidp demos`)")
        buffer = read_lowdim(cfg.data.resolved_path(), OBS_KEYS)
        obs, action = buffer.obs, buffer.action
    else:
        raise DatasetError(f"unknown task {cfg.task!r}; available: {[*PUSHT_TASKS, BLOCKPUSH, *ROBOMIMIC_TASKS]}")
    for name, arr in (("obs", obs), ("action", action)):
        check_array(cfg, buffer.path, name, arr)
    for d in cfg.discrete.dims:
        if not 0 <= d < action.shape[-1]:
            raise DatasetError(f"config discrete.dims has {d}, but actions have {action.shape[-1]} dims")
        values = np.unique(action[:, d])
        if not np.all(np.isin(values, (-1.0, 1.0))):
            raise DatasetError(f"{buffer.path}: discrete action dim {d} must hold only -1/+1, found {values[:8]}")
    return buffer, obs, action


def split_windows(cfg: PolicyConfig, episode_ends: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Train and validation window indices (n, horizon) of a buffer, and the episode count of each split."""
    d = cfg.data
    val = val_mask(len(episode_ends), d.val_ratio, d.split_seed)
    train = downsample_mask(~val, d.max_train_episodes, d.split_seed)
    pad_before, pad_after = d.n_obs_steps - 1, d.n_action_steps - 1
    tw = window_indices(episode_ends, d.horizon, pad_before, pad_after, train)
    vw = window_indices(episode_ends, d.horizon, pad_before, pad_after, val)
    return tw, vw, int(train.sum()), int(val.sum())


def build_dataset(cfg: PolicyConfig) -> WindowDataset:
    buffer, obs, action = load_task_arrays(cfg)
    tw, vw, n_train, n_val = split_windows(cfg, buffer.episode_ends)
    return WindowDataset(
        obs=torch.from_numpy(obs),
        action=torch.from_numpy(action),
        train_windows=torch.from_numpy(tw),
        val_windows=torch.from_numpy(vw),
        n_train_episodes=n_train,
        n_val_episodes=n_val,
        obs_steps=cfg.data.n_obs_steps if cfg.vision.encoder else None,
    )


def sample_observations(cfg: PolicyConfig, n: int, seed: int = 0) -> torch.Tensor:
    """n real (n, To, obs_dim) observation histories from random training windows (latency timing, probes).

    The same windows as `build_dataset(cfg).batch(train_windows, idx)` would give; Push-T image reads only the
    frames those windows use instead of decoding and converting the whole 2.8 GB image array."""
    to = cfg.data.n_obs_steps
    if cfg.task != "pusht_image":
        data = build_dataset(cfg)
        idx = torch.randint(len(data.train_windows), (n,), generator=torch.Generator().manual_seed(seed))
        return data.batch(data.train_windows, idx)[0][:, :to]
    buffer = ReplayBuffer(cfg.data.resolved_path())
    tw = split_windows(cfg, buffer.episode_ends)[0]
    idx = torch.randint(len(tw), (n,), generator=torch.Generator().manual_seed(seed))
    rows = tw[idx.numpy()][:, :to]
    unique, inverse = np.unique(rows, return_inverse=True)
    obs = pusht_image_obs(buffer, unique)
    check_array(cfg, buffer.path, "obs", obs)
    return torch.from_numpy(obs[inverse.reshape(rows.shape)])
