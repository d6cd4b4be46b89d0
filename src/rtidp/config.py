"""Typed configuration for a policy and its training run, round-tripping to JSON files."""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from rtidp.validate import LIMITS, is_int, is_number

PUSHT_ZARR_ENV = "RTIDP_PUSHT_ZARR"  # the Push-T replay buffer used when a config names no data.path
DATA_ROOT_ENV = "RTIDP_DATA_ROOT"  # a second folder relative data.path values are looked up in


class ConfigError(ValueError):
    """A configuration file or dictionary has a missing, unknown or ill-typed field."""


def require(ok: bool, field_name: str, rule: str, value: Any) -> None:
    """Raise ConfigError naming the field and its rule unless ok."""
    if not ok:
        raise ConfigError(f"{field_name} {rule}, got {value!r}")


def int_at_least(obj: Any, section: str, name: str, low: int, optional: bool = False, limit: str | None = None) -> None:
    """obj.name is an integer >= low (and <= rtidp.validate.LIMITS[limit], when a limit is named)."""
    v = getattr(obj, name)
    if optional and v is None:
        return
    require(is_int(v) and v >= low, f"{section}.{name}", f"must be an integer >= {low}" + (" or null" if optional else ""), v)
    if limit is not None:
        require(v <= LIMITS[limit], f"{section}.{name}", f"must be <= {LIMITS[limit]:,} (the {limit} limit)", v)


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
    obs_features: tuple[tuple[str, int], ...] = ()  # the network's inputs by name and width, in its order (LeRobot's
    # "observation.state", ...): what a controller's dict observation is keyed by; (): flat observations only

    def __post_init__(self) -> None:
        for name, low in (("horizon", 1), ("n_obs_steps", 1), ("n_action_steps", 1), ("split_seed", 0)):
            int_at_least(self, "data", name, low, limit=None if name == "split_seed" else "horizon")
        int_at_least(self, "data", "max_train_episodes", 1, optional=True)
        int_at_least(self, "data", "action_start", 0, optional=True)
        require(is_number(self.val_ratio) and 0 <= self.val_ratio < 1, "data.val_ratio", "must be in [0, 1)", self.val_ratio)
        require(self.path is None or isinstance(self.path, str), "data.path", "must be a string or null", self.path)
        require(self.n_obs_steps <= self.horizon, "data.n_obs_steps", f"must be <= data.horizon ({self.horizon})", self.n_obs_steps)
        start = self.n_obs_steps - 1 if self.action_start is None else self.action_start
        require(start + self.n_action_steps <= self.horizon, "data.n_action_steps",
                 f"must fit in the horizon after the first executed step {start} (at most {self.horizon - start})",
                 self.n_action_steps)
        try:
            self.obs_features = tuple((str(n), int(d)) for n, d in self.obs_features)
        except (TypeError, ValueError):
            raise ConfigError(f"data.obs_features must be [name, width] pairs, got {self.obs_features!r}") from None
        require(all(d >= 1 for _, d in self.obs_features) and len({n for n, _ in self.obs_features}) == len(self.obs_features),
                "data.obs_features", "must name distinct features of positive width", self.obs_features)
        require(all(is_int(i) for i in self.obs_index) and sorted(self.obs_index) == list(range(len(self.obs_index))),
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
        for name, low, limit in (("obs_dim", 1, "obs_dim"), ("action_dim", 1, "action_dim"), ("kernel_size", 1, "kernel_size"),
                                 ("n_groups", 1, "width"), ("diffusion_step_embed_dim", 4, "width")):
            int_at_least(self, "model", name, low, limit=limit)
        require(self.kernel_size % 2 == 1, "model.kernel_size", "must be odd (same-length convolutions)", self.kernel_size)
        require(self.diffusion_step_embed_dim % 2 == 0, "model.diffusion_step_embed_dim", "must be even", self.diffusion_step_embed_dim)
        require(len(self.down_dims) >= 1 and all(is_int(d) and d >= 1 for d in self.down_dims), "model.down_dims",
                 "must be a non-empty list of positive integers", self.down_dims)
        require(len(self.down_dims) <= LIMITS["levels"] and max(self.down_dims) <= LIMITS["width"], "model.down_dims",
                f"must have at most {LIMITS['levels']} widths of at most {LIMITS['width']:,} (the levels and width limits)",
                self.down_dims)
        require(is_int(self.down_dims[0]) and self.down_dims[0] % 8 == 0, "model.down_dims",
                 "must start with a multiple of 8 (the final conv block has 8 GroupNorm groups)", self.down_dims)
        bad = [d for d in self.down_dims if is_int(d) and d % self.n_groups]
        require(not bad, "model.down_dims", f"must all be divisible by model.n_groups ({self.n_groups}) for GroupNorm", self.down_dims)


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
        int_at_least(self, "noise", "num_train_timesteps", 1, limit="num_train_timesteps")
        require(is_number(self.beta_start) and is_number(self.beta_end) and 0 < self.beta_start < self.beta_end < 1,
                 "noise.beta_start/beta_end", "must satisfy 0 < beta_start < beta_end < 1", (self.beta_start, self.beta_end))
        require(self.beta_schedule in self.BETA_SCHEDULES, "noise.beta_schedule", f"must be one of {self.BETA_SCHEDULES}", self.beta_schedule)
        require(self.variance_type in self.VARIANCE_TYPES, "noise.variance_type", f"must be one of {self.VARIANCE_TYPES}", self.variance_type)
        require(self.prediction_type == "epsilon", "noise.prediction_type",
                 "must be 'epsilon' (rtidp trains and warm-starts epsilon-prediction networks)", self.prediction_type)
        require(is_number(self.clip_sample_range) and self.clip_sample_range > 0, "noise.clip_sample_range", "must be > 0", self.clip_sample_range)
        int_at_least(self, "noise", "num_inference_steps", 1, optional=True)
        if self.num_inference_steps is not None:
            require(self.num_inference_steps <= self.num_train_timesteps, "noise.num_inference_steps",
                     f"must be <= noise.num_train_timesteps ({self.num_train_timesteps})", self.num_inference_steps)


@dataclass
class DiscreteConfig:
    """Discrete action dimensions (e.g. a gripper) and, for the 'scale' strategy, the training factor."""

    dims: tuple[int, ...] = ()
    scale_factor: float | None = None  # None: train on raw values (RTI then clips the guess, see clip_factor)
    clip_factor: float | None = None  # RTI-clip's factor for this policy's raw discrete dims (None: the study's 10)

    def __post_init__(self) -> None:
        require(all(is_int(d) for d in self.dims) and len(set(self.dims)) == len(self.dims), "discrete.dims",
                 "must be distinct integers", self.dims)
        for name in ("scale_factor", "clip_factor"):
            v = getattr(self, name)
            require(v is None or (is_number(v) and v > 0), f"discrete.{name}", "must be a positive number or null", v)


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
            int_at_least(self, "train", name, low, limit={"batch_size": "batch", "num_threads": "threads"}.get(name))
        require(is_number(self.lr) and self.lr > 0, "train.lr", "must be a positive finite number", self.lr)
        require(is_number(self.eps) and self.eps > 0, "train.eps", "must be a positive finite number", self.eps)
        require(is_number(self.weight_decay) and self.weight_decay >= 0, "train.weight_decay", "must be >= 0", self.weight_decay)
        require(len(self.betas) == 2 and all(is_number(b) and 0 <= b < 1 for b in self.betas), "train.betas",
                 "must be two numbers in [0, 1)", self.betas)
        require(is_number(self.ema_power) and self.ema_power > 0, "train.ema_power", "must be > 0", self.ema_power)
        require(is_number(self.ema_max_decay) and 0 <= self.ema_max_decay < 1, "train.ema_max_decay", "must be in [0, 1)", self.ema_max_decay)


ENCODERS = ("small_cnn", "resnet18_gn")


@dataclass
class VisionConfig:
    """Image observations (Push-T image): each flat observation is `lowdim_dim` low-dimensional values followed by
    an image of `image_shape` (C, H, W) in [0, 1]; the encoder maps a centre/random crop of `crop` pixels to
    `feature_dim` features. encoder None: a low-dimensional policy. `num_kp` spatial-softmax keypoints; `out_relu`: a
    ReLU after the final linear layer (LeRobot's DiffusionRgbEncoder has one, Diffusion Policy's encoder none)."""

    encoder: str | None = None
    lowdim_dim: int = 2
    image_shape: tuple[int, int, int] = (3, 96, 96)
    crop: int = 84
    feature_dim: int = 64
    width: int = 32  # small_cnn's channel width
    num_kp: int = 32
    out_relu: bool = False

    def __post_init__(self) -> None:
        require(self.encoder is None or self.encoder in ENCODERS, "vision.encoder", f"must be one of {ENCODERS} or null",
                 self.encoder)
        for name, low, limit in (("lowdim_dim", 0, "obs_dim"), ("crop", 8, "image_side"), ("feature_dim", 1, "width"),
                                 ("width", 16, "width"), ("num_kp", 1, "width")):
            int_at_least(self, "vision", name, low, limit=limit)
        require(len(self.image_shape) == 3 and all(is_int(d) and 1 <= d <= LIMITS["image_side"] for d in self.image_shape)
                and self.image_shape[0] == 3, "vision.image_shape", f"must be (3, H, W), H and W <= {LIMITS['image_side']}",
                self.image_shape)
        require(self.crop <= min(self.image_shape[1:]), "vision.crop", f"must fit in the image {self.image_shape[1:]}", self.crop)
        require(isinstance(self.out_relu, bool), "vision.out_relu", "must be true or false", self.out_relu)
        require(self.width % 16 == 0, "vision.width", "must be a multiple of 16 (GroupNorm groups of 16 channels)", self.width)

    @property
    def image_dim(self) -> int:
        c, h, w = self.image_shape
        return c * h * w


KIND_SECTIONS: dict[str, type | None] = {}
"""Policy kind (PolicyConfig.method) -> the dataclass of its config section (None: it has none). Filled by
rtidp.kinds, which `import rtidp` loads, so every built-in kind is known wherever a config is read."""


def register_section(method: str, section: type | None) -> None:
    """Make `method` a known policy kind whose files hold `section` under the key `method`."""
    KIND_SECTIONS[method] = section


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
    vision: VisionConfig = field(default_factory=VisionConfig)
    section: Any = None  # the kind's own settings (rtidp.kinds; None: its defaults, or a kind without a section)

    @property
    def cond_dim_per_step(self) -> int:
        """Conditioning features per observed step: the obs itself, or low-dim values + image features."""
        v = self.vision
        return self.model.obs_dim if v.encoder is None else v.lowdim_dim + v.feature_dim

    def __post_init__(self) -> None:
        require(isinstance(self.task, str) and bool(self.task), "task", "must be a non-empty string", self.task)
        require(self.method in KIND_SECTIONS, "method", f"must be one of {tuple(KIND_SECTIONS)}", self.method)
        section = KIND_SECTIONS[self.method]
        if section is None:
            require(self.section is None, "section", f"must be null for a {self.method} policy", self.section)
        elif self.section is None:
            self.section = section()
        else:
            require(isinstance(self.section, section), self.method, f"must be a {section.__name__}", self.section)
        levels = len(self.model.down_dims) - 1
        require(self.data.horizon % (2 ** levels) == 0, "data.horizon",
                 f"must be divisible by {2 ** levels} (the U-Net halves it {levels} times for {len(self.model.down_dims)} down_dims)",
                 self.data.horizon)
        require(all(-self.model.action_dim <= d < self.model.action_dim for d in self.discrete.dims), "discrete.dims",
                 f"must index the {self.model.action_dim} action dims", self.discrete.dims)
        if self.vision.encoder is not None:
            v = self.vision
            require(self.model.obs_dim == v.lowdim_dim + v.image_dim, "model.obs_dim",
                     f"must be vision.lowdim_dim + the image's C*H*W ({v.lowdim_dim + v.image_dim}) for an image policy",
                     self.model.obs_dim)
            require(self.model.obs_as_global_cond and not self.data.obs_index, "vision.encoder",
                     "needs model.obs_as_global_cond true and no data.obs_index", self.vision.encoder)
        require(not self.data.obs_index or len(self.data.obs_index) == self.model.obs_dim, "data.obs_index",
                 f"must reorder all model.obs_dim ({self.model.obs_dim}) columns", self.data.obs_index)
        require(not self.data.obs_features or sum(d for _, d in self.data.obs_features) == self.model.obs_dim,
                "data.obs_features", f"must add up to model.obs_dim ({self.model.obs_dim})", self.data.obs_features)
        check = getattr(self.section, "check_policy", None)
        if check is not None:
            check(self)  # the kind's own rules across sections (rtidp.kinds)

    def to_dict(self) -> dict[str, Any]:
        """The file form: the kind's section under the kind's own name, no other kind's."""
        d = dataclasses.asdict(self)
        section = d.pop("section")
        if section is not None:
            d[self.method] = section
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PolicyConfig":
        """Read the file form; files from before kinds had sections of their own carry every kind's section
        beside "method": only the policy's own kind's is kept."""
        if not isinstance(d, dict):
            raise ConfigError(f"config: expected an object, got {type(d).__name__}")
        d = dict(d)
        method = d.get("method", "dp")
        raw = {k: d.pop(k) for k in list(d) if k in KIND_SECTIONS}
        cfg_kind = KIND_SECTIONS.get(method) if isinstance(method, str) else None
        if "section" in d:
            raise ConfigError("config: unknown field(s) ['section']")
        if cfg_kind is not None and method in raw:
            d["section"] = _from_dict(cfg_kind, raw[method], f"config.{method}")
        return _from_dict(cls, d, "config")

    def save(self, path: str | Path) -> None:
        from rtidp.paths import write_atomic

        write_atomic(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "PolicyConfig":
        from rtidp.paths import read_json

        return cls.from_dict(read_json(path, ConfigError, "config file"))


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
