"""Typed configuration for a policy and its training run, round-tripping to JSON files."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

PUSHT_ZARR_ENV = "RTIDP_PUSHT_ZARR"  # the Push-T replay buffer used when a config names no data.path
DATA_ROOT_ENV = "RTIDP_DATA_ROOT"  # a second folder relative data.path values are looked up in


class ConfigError(ValueError):
    """A configuration file or dictionary has a missing, unknown or ill-typed field."""


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _require(ok: bool, field_name: str, rule: str, value: Any) -> None:
    if not ok:
        raise ConfigError(f"{field_name} {rule}, got {value!r}")


def _int_at_least(obj: Any, section: str, name: str, low: int, optional: bool = False) -> None:
    v = getattr(obj, name)
    if optional and v is None:
        return
    _require(_is_int(v) and v >= low, f"{section}.{name}", f"must be an integer >= {low}" + (" or null" if optional else ""), v)


def default_pusht_zarr() -> Path:
    """The Push-T replay buffer named by $RTIDP_PUSHT_ZARR (the `rtidp` command sets it to the checkout's
    shared copy when unset); the library itself assumes no file layout."""
    env = os.environ.get(PUSHT_ZARR_ENV)
    if not env:
        raise ConfigError(f"no Push-T dataset given: set data.path in the config or ${PUSHT_ZARR_ENV}")
    return Path(env)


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

    def __post_init__(self) -> None:
        for name, low in (("horizon", 1), ("n_obs_steps", 1), ("n_action_steps", 1), ("split_seed", 0)):
            _int_at_least(self, "data", name, low)
        _int_at_least(self, "data", "max_train_episodes", 1, optional=True)
        _int_at_least(self, "data", "action_start", 0, optional=True)
        _require(_is_num(self.val_ratio) and 0 <= self.val_ratio < 1, "data.val_ratio", "must be in [0, 1)", self.val_ratio)
        _require(self.path is None or isinstance(self.path, str), "data.path", "must be a string or null", self.path)
        _require(self.n_obs_steps <= self.horizon, "data.n_obs_steps", f"must be <= data.horizon ({self.horizon})", self.n_obs_steps)
        start = self.n_obs_steps - 1 if self.action_start is None else self.action_start
        _require(start + self.n_action_steps <= self.horizon, "data.n_action_steps",
                 f"must fit in the horizon after the first executed step {start} (at most {self.horizon - start})",
                 self.n_action_steps)
        _require(all(_is_int(i) for i in self.obs_index) and sorted(self.obs_index) == list(range(len(self.obs_index))),
                 "data.obs_index", "must be a permutation of 0..n-1 (or empty)", self.obs_index)

    def resolved_path(self) -> Path:
        """The dataset path; a relative one is taken from the working directory, else from $RTIDP_DATA_ROOT."""
        if not self.path:
            return default_pusht_zarr()
        p = Path(self.path)
        root = os.environ.get(DATA_ROOT_ENV)
        if p.is_absolute() or p.exists() or not root or not (Path(root) / p).exists():
            return p
        return Path(root) / p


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

    def __post_init__(self) -> None:
        for name, low in (("obs_dim", 1), ("action_dim", 1), ("kernel_size", 1), ("n_groups", 1),
                          ("diffusion_step_embed_dim", 4)):
            _int_at_least(self, "model", name, low)
        _require(self.kernel_size % 2 == 1, "model.kernel_size", "must be odd (same-length convolutions)", self.kernel_size)
        _require(self.diffusion_step_embed_dim % 2 == 0, "model.diffusion_step_embed_dim", "must be even", self.diffusion_step_embed_dim)
        _require(len(self.down_dims) >= 1 and all(_is_int(d) and d >= 1 for d in self.down_dims), "model.down_dims",
                 "must be a non-empty list of positive integers", self.down_dims)
        _require(_is_int(self.down_dims[0]) and self.down_dims[0] % 8 == 0, "model.down_dims",
                 "must start with a multiple of 8 (the final conv block has 8 GroupNorm groups)", self.down_dims)
        bad = [d for d in self.down_dims if _is_int(d) and d % self.n_groups]
        _require(not bad, "model.down_dims", f"must all be divisible by model.n_groups ({self.n_groups}) for GroupNorm", self.down_dims)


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

    BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")
    VARIANCE_TYPES = ("fixed_small", "fixed_small_log", "fixed_large", "fixed_large_log")

    def __post_init__(self) -> None:
        _int_at_least(self, "noise", "num_train_timesteps", 1)
        _require(_is_num(self.beta_start) and _is_num(self.beta_end) and 0 < self.beta_start < self.beta_end < 1,
                 "noise.beta_start/beta_end", "must satisfy 0 < beta_start < beta_end < 1", (self.beta_start, self.beta_end))
        _require(self.beta_schedule in self.BETA_SCHEDULES, "noise.beta_schedule", f"must be one of {self.BETA_SCHEDULES}", self.beta_schedule)
        _require(self.variance_type in self.VARIANCE_TYPES, "noise.variance_type", f"must be one of {self.VARIANCE_TYPES}", self.variance_type)
        _require(self.prediction_type == "epsilon", "noise.prediction_type",
                 "must be 'epsilon' (rtidp trains and warm-starts epsilon-prediction networks)", self.prediction_type)
        _require(_is_num(self.clip_sample_range) and self.clip_sample_range > 0, "noise.clip_sample_range", "must be > 0", self.clip_sample_range)
        _int_at_least(self, "noise", "num_inference_steps", 1, optional=True)
        if self.num_inference_steps is not None:
            _require(self.num_inference_steps <= self.num_train_timesteps, "noise.num_inference_steps",
                     f"must be <= noise.num_train_timesteps ({self.num_train_timesteps})", self.num_inference_steps)


@dataclass
class DiscreteConfig:
    """Discrete action dimensions (e.g. a gripper) and, for the 'scale' strategy, the training factor."""

    dims: tuple[int, ...] = ()
    scale_factor: float | None = None  # None: train on raw values (use the sampler's 'clip' if warm-starting)

    def __post_init__(self) -> None:
        _require(all(_is_int(d) for d in self.dims) and len(set(self.dims)) == len(self.dims), "discrete.dims",
                 "must be distinct integers", self.dims)
        _require(self.scale_factor is None or (_is_num(self.scale_factor) and self.scale_factor > 0),
                 "discrete.scale_factor", "must be a positive number or null", self.scale_factor)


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
    init_from: str | None = None  # a DP policy file whose weights (and normalisers) the network starts from

    def __post_init__(self) -> None:
        for name, low in (("batch_size", 1), ("warmup_steps", 0), ("max_steps", 1), ("val_every", 1), ("val_batches", 1),
                          ("checkpoint_every", 1), ("snapshot_every", 0), ("seed", 0), ("num_threads", 1)):
            _int_at_least(self, "train", name, low)
        _require(_is_num(self.lr) and self.lr > 0, "train.lr", "must be a positive finite number", self.lr)
        _require(_is_num(self.eps) and self.eps > 0, "train.eps", "must be a positive finite number", self.eps)
        _require(_is_num(self.weight_decay) and self.weight_decay >= 0, "train.weight_decay", "must be >= 0", self.weight_decay)
        _require(len(self.betas) == 2 and all(_is_num(b) and 0 <= b < 1 for b in self.betas), "train.betas",
                 "must be two numbers in [0, 1)", self.betas)
        _require(_is_num(self.ema_power) and self.ema_power > 0, "train.ema_power", "must be > 0", self.ema_power)
        _require(_is_num(self.ema_max_decay) and 0 <= self.ema_max_decay < 1, "train.ema_max_decay", "must be in [0, 1)", self.ema_max_decay)


ENCODERS = ("small_cnn", "resnet18_gn")


@dataclass
class VisionConfig:
    """Image observations (Push-T image): each flat observation is `lowdim_dim` low-dimensional values followed by
    an image of `image_shape` (C, H, W) in [0, 1]; the encoder maps a centre/random crop of `crop` pixels to
    `feature_dim` features. encoder None: a low-dimensional policy."""

    encoder: str | None = None
    lowdim_dim: int = 2
    image_shape: tuple[int, int, int] = (3, 96, 96)
    crop: int = 84
    feature_dim: int = 64
    width: int = 32  # small_cnn's channel width

    def __post_init__(self) -> None:
        _require(self.encoder is None or self.encoder in ENCODERS, "vision.encoder", f"must be one of {ENCODERS} or null",
                 self.encoder)
        for name, low in (("lowdim_dim", 0), ("crop", 8), ("feature_dim", 1), ("width", 16)):
            _int_at_least(self, "vision", name, low)
        _require(len(self.image_shape) == 3 and all(_is_int(d) and d >= 1 for d in self.image_shape) and self.image_shape[0] == 3,
                 "vision.image_shape", "must be (3, H, W)", self.image_shape)
        _require(self.crop <= min(self.image_shape[1:]), "vision.crop", f"must fit in the image {self.image_shape[1:]}", self.crop)
        _require(self.width % 16 == 0, "vision.width", "must be a multiple of 16 (GroupNorm groups of 16 channels)", self.width)

    @property
    def image_dim(self) -> int:
        c, h, w = self.image_shape
        return c * h * w


METHODS = ("dp", "sdp", "cp")
"""dp: Diffusion Policy (DDPM, one diffusion step per chunk); sdp: Streaming Diffusion Policy (per-position noise
levels rising along the horizon); cp: Consistency Policy (a consistency-trajectory student of a DP teacher)."""


@dataclass
class StreamingConfig:
    """Streaming Diffusion Policy's training mixture (Hoeg et al. 2024; their code's Push-T values): per batch,
    with probability `constant_weight` one uniform level per sample (as DP), else chunk-wise rising levels."""

    constant_weight: float = 0.2
    chunk_weight: float = 0.8

    def __post_init__(self) -> None:
        for name in ("constant_weight", "chunk_weight"):
            v = getattr(self, name)
            _require(_is_num(v) and 0 <= v <= 1, f"sdp.{name}", "must be in [0, 1]", v)
        _require(abs(self.constant_weight + self.chunk_weight - 1) < 1e-9, "sdp.chunk_weight",
                 "must sum to 1 with sdp.constant_weight", self.chunk_weight)


@dataclass
class ConsistencyConfig:
    """Consistency Policy's distillation (Prasad et al. 2024, CTM): the teacher policy file (a DP checkpoint; its
    DDPM levels are the student's time grid), the teacher's ODE solver between adjacent levels, the DSM loss weight
    and the default multi-step chain (levels the 1-step output is re-noised to and mapped to 0 from again)."""

    teacher: str | None = None
    solver: str = "euler"
    dsm_weight: float = 1.0
    grid_stride: int = 5
    chain: tuple[int, ...] = (99, 94, 44)  # sigma 2029 (pure noise), 12.0, 0.87: CP's bins 0, 27, 54 of its 80-bin grid, on a stride-5 grid

    def __post_init__(self) -> None:
        _require(self.solver in ("heun", "euler"), "cp.solver", "must be 'heun' or 'euler'", self.solver)
        _int_at_least(self, "cp", "grid_stride", 1)
        _require(_is_num(self.dsm_weight) and self.dsm_weight >= 0, "cp.dsm_weight", "must be >= 0", self.dsm_weight)
        _require(len(self.chain) >= 1 and all(_is_int(k) and k >= 0 for k in self.chain), "cp.chain",
                 "must be a non-empty list of non-negative timesteps", self.chain)


@dataclass
class PolicyConfig:
    """Everything needed to rebuild a policy: data layout, network and noise schedule."""

    task: str = "pusht_state"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    discrete: DiscreteConfig = field(default_factory=DiscreteConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    method: str = "dp"
    sdp: StreamingConfig = field(default_factory=StreamingConfig)
    cp: ConsistencyConfig = field(default_factory=ConsistencyConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)

    @property
    def cond_dim_per_step(self) -> int:
        """Conditioning features per observed step: the obs itself, or low-dim values + image features."""
        v = self.vision
        return self.model.obs_dim if v.encoder is None else v.lowdim_dim + v.feature_dim

    def __post_init__(self) -> None:
        _require(isinstance(self.task, str) and bool(self.task), "task", "must be a non-empty string", self.task)
        _require(self.method in METHODS, "method", f"must be one of {METHODS}", self.method)
        if self.method == "sdp":
            chunks = (self.data.horizon - (self.data.n_obs_steps - 1)) // self.data.n_action_steps
            _require(chunks >= 2, "data.horizon", "must hold at least two chunks of n_action_steps after the To - 1 "
                     "observed steps for SDP (Push-T: 20 with To 2, Ta 8)", self.data.horizon)
        top = self.noise.num_train_timesteps - 1
        _require(self.method != "cp" or (self.cp.chain[0] == top and all(a > b for a, b in zip(self.cp.chain, self.cp.chain[1:]))),
                 "cp.chain", f"must start at the top level {top} (pure noise) and decrease", self.cp.chain)
        _require(self.method == "dp" or self.model.obs_as_global_cond, "model.obs_as_global_cond",
                 "must be true for SDP and CP policies (obs inpainting is DP's only)", self.model.obs_as_global_cond)
        levels = len(self.model.down_dims) - 1
        _require(self.data.horizon % (2 ** levels) == 0, "data.horizon",
                 f"must be divisible by {2 ** levels} (the U-Net halves it {levels} times for {len(self.model.down_dims)} down_dims)",
                 self.data.horizon)
        _require(all(-self.model.action_dim <= d < self.model.action_dim for d in self.discrete.dims), "discrete.dims",
                 f"must index the {self.model.action_dim} action dims", self.discrete.dims)
        if self.vision.encoder is not None:
            v = self.vision
            _require(self.model.obs_dim == v.lowdim_dim + v.image_dim, "model.obs_dim",
                     f"must be vision.lowdim_dim + the image's C*H*W ({v.lowdim_dim + v.image_dim}) for an image policy",
                     self.model.obs_dim)
            _require(self.model.obs_as_global_cond and not self.data.obs_index, "vision.encoder",
                     "needs model.obs_as_global_cond true and no data.obs_index", self.vision.encoder)
        _require(not self.data.obs_index or len(self.data.obs_index) == self.model.obs_dim, "data.obs_index",
                 f"must reorder all model.obs_dim ({self.model.obs_dim}) columns", self.data.obs_index)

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
    try:
        return cls(**kwargs)
    except ConfigError as e:
        raise ConfigError(f"{where.split('.')[0]}: {e}") from None
    except TypeError as e:
        raise ConfigError(f"{where}: {e}") from None


def _has_default(f: dataclasses.Field) -> bool:  # type: ignore[type-arg]
    return f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING  # type: ignore[misc]
