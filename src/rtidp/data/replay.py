"""A diffusion_policy replay buffer stored as zarr (`data/<key>`, `meta/episode_ends`): read access, and
`write_replay` for the buffers rtidp makes (BlockPush demonstrations)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import zarr

from rtidp.data.images import flat_image_obs


class DatasetError(ValueError):
    """A dataset file is missing or does not have the expected layout."""


class ReplayBuffer:
    """Episodes stored back to back; `episode_ends[i]` is the exclusive end index of episode i."""

    def __init__(self, path: str | Path, mode: str = "r") -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise DatasetError(f"replay buffer not found: {self.path}")
        try:
            self.root = zarr.open(str(self.path), mode=mode)
        except Exception as e:  # zarr raises several types for a broken store
            raise DatasetError(f"cannot open {self.path} as a zarr store: {e}") from e
        for group in ("data", "meta"):
            if group not in self.root:
                raise DatasetError(f"{self.path}: missing group '{group}' (expected diffusion_policy replay layout)")
        if "episode_ends" not in self.root["meta"]:
            raise DatasetError(f"{self.path}: missing array 'meta/episode_ends'")
        self.episode_ends = np.asarray(self.root["meta/episode_ends"][:], dtype=np.int64)
        if self.episode_ends.ndim != 1 or len(self.episode_ends) == 0:
            raise DatasetError(f"{self.path}: 'meta/episode_ends' must be a non-empty 1-d array")
        if np.any(np.diff(self.episode_ends) <= 0) or self.episode_ends[0] <= 0:
            raise DatasetError(f"{self.path}: 'meta/episode_ends' must be strictly increasing and positive")
        for key in self.keys():
            n = self.root["data"][key].shape[0]
            if n != self.n_steps:
                raise DatasetError(
                    f"{self.path}: 'data/{key}' has {n} steps but meta/episode_ends says {self.n_steps}"
                )

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def n_steps(self) -> int:
        return int(self.episode_ends[-1])

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], self.episode_ends[:-1]])

    def keys(self) -> list[str]:
        return sorted(self.root["data"].array_keys())

    def get(self, key: str, rows: np.ndarray | None = None) -> np.ndarray:
        """The array `data/<key>` in memory (only the given step `rows` when set: a sample of a large image array
        without decoding all of it); a missing or unreadable chunk is an error, never zeros."""
        if key not in self.root["data"]:
            raise DatasetError(f"{self.path}: missing array 'data/{key}' (has {self.keys()})")
        arr = self.root["data"][key]
        have, want = arr.nchunks_initialized, arr.nchunks
        if have < want:
            raise DatasetError(f"{self.path}: 'data/{key}' has {want - have} of its {want} chunks missing on disk "
                               "(zarr would read them as zeros); re-copy the dataset")
        try:
            return np.asarray(arr[:] if rows is None else arr.get_orthogonal_selection((np.asarray(rows),)))
        except Exception as e:  # numcodecs/blosc raise several types for a damaged chunk
            raise DatasetError(f"{self.path}: cannot decode 'data/{key}' (a corrupt chunk?): {type(e).__name__}: {e}") from e

    def episode(self, i: int, key: str) -> np.ndarray:
        if not 0 <= i < self.n_episodes:
            raise IndexError(f"episode {i} out of range [0, {self.n_episodes})")
        start = 0 if i == 0 else int(self.episode_ends[i - 1])
        return np.asarray(self.root["data"][key][start : int(self.episode_ends[i])])


def write_replay(path: str | Path, episodes: list[dict[str, np.ndarray]], attrs: dict | None = None) -> Path:
    """Write episodes (each key -> (n_steps, ...) array, every episode the same keys) back to back as DP's
    ReplayBuffer does; built beside `path` and renamed, so a crash leaves no half store. `attrs`: the root's attrs."""
    if not episodes:
        raise ValueError("no episodes to write")
    keys = sorted(episodes[0])
    for i, ep in enumerate(episodes):
        if sorted(ep) != keys:
            raise ValueError(f"episode {i} has keys {sorted(ep)}, episode 0 has {keys}")
        lengths = {k: len(v) for k, v in ep.items()}
        if len(set(lengths.values())) != 1 or min(lengths.values()) == 0:
            raise ValueError(f"episode {i}: its arrays must have one non-zero length, got {lengths}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    root = zarr.open(str(tmp), mode="w")
    for k in keys:
        root.create_dataset(f"data/{k}", data=np.concatenate([ep[k] for ep in episodes]))
    root.create_dataset("meta/episode_ends", data=np.cumsum([len(ep[keys[0]]) for ep in episodes]).astype(np.int64))
    root.attrs.update(attrs or {})
    if path.exists():
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    tmp.rename(path)
    return path


def pusht_lowdim_obs(buffer: ReplayBuffer) -> np.ndarray:
    """Diffusion Policy's `pusht_lowdim` observation: 9 T keypoints (18) then agent position (2)."""
    keypoint = buffer.get("keypoint")
    state = buffer.get("state")
    return np.concatenate([keypoint.reshape(len(keypoint), -1), state[:, :2]], axis=-1).astype(np.float32)


def pusht_image_obs(buffer: ReplayBuffer, rows: np.ndarray | None = None) -> np.ndarray:
    """Diffusion Policy's `pusht_image` observation, flat: agent position (2), then the frame (3, 96, 96) in [0, 1];
    `rows`: only those steps (sorted, unique)."""
    img = buffer.get("img", rows)
    state = buffer.get("state", rows)
    return flat_image_obs(img, state[:, :2])
