"""Demonstrations in robomimic's hdf5 layout, written and read so a user's real robomimic file drops in.

Layout (robomimic's): `data` group with attrs `total` (samples in all demos) and `env_args` (JSON: env_name,
type, env_kwargs); one group `data/demo_<i>` per demonstration with attrs `num_samples` and `model_file` (MJCF
xml) and datasets `obs/<key>`, `actions`, `states` (flattened MuJoCo state), `rewards`, `dones`. Demos are
ordered by their integer suffix, as robomimic orders them.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rtidp.data.replay import DatasetError


@dataclass
class Demo:
    """One recorded episode: obs[t] is seen before actions[t] is taken."""

    obs: dict[str, np.ndarray]  # key -> (n, d)
    actions: np.ndarray  # (n, action_dim)
    states: np.ndarray  # (n, state_dim)
    rewards: np.ndarray  # (n,)
    dones: np.ndarray  # (n,)
    model_file: str = ""
    attrs: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.actions)


def _h5py() -> Any:
    try:
        import h5py
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError("h5py is needed for robomimic datasets: pip install h5py") from e
    return h5py


def write_demos(path: str | Path, demos: list[Demo], env_args: str, compression: str | None = "gzip") -> Path:
    """Write `demos` as robomimic does; the file is built beside `path` and renamed, so a crash leaves no half file."""
    h5py = _h5py()
    path = Path(path)
    if not demos:
        raise ValueError("no demonstrations to write")
    json.loads(env_args)  # must be valid JSON
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        for i, d in enumerate(demos):
            n = len(d)
            for name, arr in (("states", d.states), ("rewards", d.rewards), ("dones", d.dones), *d.obs.items()):
                if len(arr) != n:
                    raise ValueError(f"demo {i}: {name} has {len(arr)} steps, actions has {n}")
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = n
            g.attrs["model_file"] = d.model_file
            for k, v in d.attrs.items():
                g.attrs[k] = v
            g.create_dataset("actions", data=np.asarray(d.actions, dtype=np.float64), compression=compression)
            g.create_dataset("states", data=np.asarray(d.states, dtype=np.float64), compression=compression)
            g.create_dataset("rewards", data=np.asarray(d.rewards, dtype=np.float64), compression=compression)
            g.create_dataset("dones", data=np.asarray(d.dones, dtype=np.int64), compression=compression)
            obs = g.create_group("obs")
            for k, v in d.obs.items():
                obs.create_dataset(k, data=np.asarray(v, dtype=np.float64), compression=compression)
        data.attrs["total"] = int(sum(len(d) for d in demos))
        data.attrs["env_args"] = env_args
    tmp.replace(path)
    return path


def demo_keys(data: Any, path: Path) -> list[str]:
    """`demo_<i>` group names ordered by i."""
    keys = [k for k in data.keys() if re.fullmatch(r"demo_\d+", k)]
    if not keys:
        raise DatasetError(f"{path}: 'data' holds no demo_<i> groups")
    return sorted(keys, key=lambda k: int(k.split("_")[1]))


def _require(group: Any, key: str, path: Path) -> Any:
    if key not in group:
        raise DatasetError(f"{path}: missing '{group.name.lstrip('/')}/{key}' (robomimic layout expected)")
    return group[key]


def read_env_args(path: str | Path) -> dict[str, Any]:
    """The `env_args` JSON of a robomimic file."""
    h5py = _h5py()
    path = Path(path)
    with _open(h5py, path) as f:
        data = _require(f, "data", path)
        if "env_args" not in data.attrs:
            raise DatasetError(f"{path}: missing attribute 'data.attrs[\"env_args\"]'")
        return json.loads(data.attrs["env_args"])


def _open(h5py: Any, path: Path) -> Any:
    if not path.is_file():
        raise DatasetError(f"robomimic dataset not found: {path}")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"cannot open {path} as hdf5: {e}") from e


@dataclass
class LowdimDemos:
    """Observations (obs_keys concatenated) and actions of all demos back to back, like a replay buffer."""

    path: Path
    obs: np.ndarray  # (N, obs_dim) float32
    action: np.ndarray  # (N, action_dim) float32
    episode_ends: np.ndarray  # (n_episodes,) exclusive ends

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)


def read_lowdim(path: str | Path, obs_keys: tuple[str, ...]) -> LowdimDemos:
    """Read a robomimic hdf5 file's demos into flat arrays; a missing key is named in the error."""
    h5py = _h5py()
    path = Path(path)
    obs_parts, actions, ends = [], [], []
    with _open(h5py, path) as f:
        data = _require(f, "data", path)
        total = 0
        for key in demo_keys(data, path):
            g = data[key]
            act = np.asarray(_require(g, "actions", path)[:], dtype=np.float32)
            obs_group = _require(g, "obs", path)
            parts = []
            for k in obs_keys:
                arr = np.asarray(_require(obs_group, k, path)[:], dtype=np.float32)
                if len(arr) != len(act):
                    raise DatasetError(f"{path}: 'data/{key}/obs/{k}' has {len(arr)} steps, its actions have {len(act)}")
                parts.append(arr.reshape(len(act), -1))
            obs_parts.append(np.concatenate(parts, axis=1))
            actions.append(act)
            total += len(act)
            ends.append(total)
    obs, action = np.concatenate(obs_parts), np.concatenate(actions)
    for name, arr in (("obs", obs), ("actions", action)):
        if not np.isfinite(arr).all():
            raise DatasetError(f"{path}: {name} contains NaN or inf")
    return LowdimDemos(path, obs, action, np.asarray(ends, dtype=np.int64))

