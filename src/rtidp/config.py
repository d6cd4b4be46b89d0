"""Typed configuration for a policy and its training run, round-tripping to JSON files."""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_PUSHT_ZARR = REPO_ROOT.parent / "shared" / "data" / "pusht" / "pusht_cchi_v7_replay.zarr"
PUSHT_ZARR_ENV = "RTIDP_PUSHT_ZARR"


class ConfigError(ValueError):
    """A configuration file or dictionary has a missing, unknown or ill-typed field."""


def default_pusht_zarr() -> Path:
    """The shared Push-T replay buffer, overridable by the RTIDP_PUSHT_ZARR environment variable."""
    env = os.environ.get(PUSHT_ZARR_ENV)
    return Path(env) if env else DEFAULT_PUSHT_ZARR


@dataclass
class DataConfig:
    """Where the demonstrations are and how training windows are cut from them."""

    path: str | None = None  # None: the shared Push-T dataset (or $RTIDP_PUSHT_ZARR)
    horizon: int = 16
    n_obs_steps: int = 2
    n_action_steps: int = 8
    val_ratio: float = 0.02
    split_seed: int = 42
    max_train_episodes: int | None = None
    action_start: int | None = None  # first executed action in a chunk; None: n_obs_steps - 1 (DP, LeRobot)
    obs_index: tuple[int, ...] = ()  # environment obs columns in the network's order; (): as they come

    def resolved_path(self) -> Path:
        """The dataset path; a relative one is taken from the working directory, else from the repository root."""
        if not self.path:
            return default_pusht_zarr()
        p = Path(self.path)
        return p if p.is_absolute() or p.exists() or not (REPO_ROOT / p).exists() else REPO_ROOT / p


@dataclass
class ModelConfig:
    """Shape of the ConditionalUnet1D noise-prediction network."""

    obs_dim: int = 20
    action_dim: int = 2
    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 256
    cond_predict_scale: bool = True
    obs_as_global_cond: bool = True  # False: diffusion_policy's obs-inpainting variant (obs denoised beside actions)


@dataclass
class NoiseConfig:
    """DDPM noise schedule, as Diffusion Policy configures diffusers' DDPMScheduler."""

    num_train_timesteps: int = 100
    beta_start: float = 0.0001
    beta_end: float = 0.02
    beta_schedule: str = "squaredcos_cap_v2"
    variance_type: str = "fixed_small"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    prediction_type: str = "epsilon"
    num_inference_steps: int | None = None  # the policy's own step count for a full denoise (None: all train steps)


@dataclass
class DiscreteConfig:
    """Discrete action dimensions (e.g. a gripper) and, for the 'scale' strategy, the training factor."""

    dims: tuple[int, ...] = ()
    scale_factor: float | None = None  # None: train on raw values (use the sampler's 'clip' if warm-starting)


@dataclass
class TrainConfig:
    """Optimiser, schedule, EMA and bookkeeping of a training run."""

    batch_size: int = 256
    lr: float = 1e-4
    betas: tuple[float, float] = (0.95, 0.999)
    eps: float = 1e-8
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    max_steps: int = 15000
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    val_every: int = 500
    val_batches: int = 8
    checkpoint_every: int = 500
    snapshot_every: int = 2500
    seed: int = 42
    num_threads: int = 2


@dataclass
class PolicyConfig:
    """Everything needed to rebuild a policy: data layout, network and noise schedule."""

    task: str = "pusht_state"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    discrete: DiscreteConfig = field(default_factory=DiscreteConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PolicyConfig":
        return _from_dict(cls, d, "config")

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "PolicyConfig":
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file not found: {p}")
        try:
            d = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise ConfigError(f"config file {p} is not valid JSON: {e}") from e
        return cls.from_dict(d)


T = TypeVar("T")


def _from_dict(cls: type[T], d: Any, where: str) -> T:
    """Build dataclass `cls` from `d`, rejecting unknown fields and coercing lists to tuples."""
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: expected an object, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = set(d) - set(fields)
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {sorted(unknown)}")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        if name not in d:
            continue
        value = d[name]
        default = getattr(cls(), name) if _has_default(f) else None
        if dataclasses.is_dataclass(default):
            value = _from_dict(type(default), value, f"{where}.{name}")
        elif isinstance(default, tuple):
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"{where}.{name}: expected a list, got {value!r}")
            value = tuple(value)
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{where}.{name}: expected true/false, got {value!r}")
        elif isinstance(default, (int, float)) and not isinstance(default, bool):
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise ConfigError(f"{where}.{name}: expected a number, got {value!r}")
            if isinstance(default, int) and isinstance(value, float):
                if not value.is_integer():
                    raise ConfigError(f"{where}.{name}: expected an integer, got {value!r}")
                value = int(value)
        kwargs[name] = value
    return cls(**kwargs)


def _has_default(f: dataclasses.Field) -> bool:  # type: ignore[type-arg]
    return f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING  # type: ignore[misc]
