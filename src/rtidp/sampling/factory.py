"""A small typed spec of how chunks are sampled, so workers, the CLI and the harness describe samplers alike."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from rtidp.sampling.full import FullSampler
from rtidp.sampling.noise import Schedule
from rtidp.sampling.rti import GUESS_MODES, STEP_KINDS, WarmStart

KINDS = ("ddpm", "ddim", "rti")


@dataclass(frozen=True)
class SamplerSpec:
    """Which sampler to run.

    ddpm / ddim: cold start with `num_inference_steps` (None: all train steps) at every prediction.
    rti: warm start over `rti_steps`; `guess` raw|renoise; `step_kind` of the warm steps; the first
    prediction of an episode by `first_kind` with `num_inference_steps`; `clip_factor` snaps the
    guess's discrete dims (the policy's `discrete.dims`) to +-1/factor.
    """

    kind: str = "ddpm"
    num_inference_steps: int | None = None
    rti_steps: tuple[int, ...] = (2, 1, 0)
    guess: str = "raw"
    step_kind: str = "ddpm"
    first_kind: str = "ddpm"
    clip_factor: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown sampler {self.kind!r}; expected one of: {', '.join(KINDS)}")
        k = self.num_inference_steps
        if k is not None and (isinstance(k, bool) or not isinstance(k, int) or k < 1):
            raise ValueError(f"num_inference_steps must be a positive integer, got {k!r}")
        if self.guess not in GUESS_MODES:
            raise ValueError(f"guess must be one of {GUESS_MODES}, got {self.guess!r}")
        for name in ("step_kind", "first_kind"):
            if getattr(self, name) not in STEP_KINDS:
                raise ValueError(f"{name} must be one of {STEP_KINDS}, got {getattr(self, name)!r}")
        c = self.clip_factor
        if c is not None and (isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c) or c <= 0):
            raise ValueError(f"clip_factor must be a positive number, got {c!r}")

    def default_n_action_steps(self, policy_n_action_steps: int) -> int:
        """Actions executed per prediction when none is asked for: 1 for RTI (closed loop), the policy's own else."""
        return 1 if self.kind == "rti" else policy_n_action_steps

    @property
    def label(self) -> str:
        if self.kind == "rti":
            extra = f",clip{self.clip_factor:g}" if self.clip_factor else ""
            kind = "" if self.step_kind == "ddpm" else f",{self.step_kind}"
            return f"rti[{','.join(map(str, self.rti_steps))}]-{self.guess}{kind}{extra}"
        return self.kind if self.num_inference_steps is None else f"{self.kind}-{self.num_inference_steps}"

    def to_dict(self) -> dict:
        return asdict(self)


def make_first(spec: SamplerSpec, schedule: Schedule) -> FullSampler:
    """The cold sampler: every prediction for ddpm/ddim, an episode's first for rti."""
    kind = spec.first_kind if spec.kind == "rti" else spec.kind
    return FullSampler(schedule, kind, spec.num_inference_steps)


def make_warm(spec: SamplerSpec, schedule: Schedule, discrete_dims: tuple[int, ...] = ()) -> WarmStart | None:
    """RTI's warm start, or None for the cold samplers."""
    if spec.kind != "rti":
        return None
    return WarmStart(schedule, spec.rti_steps, spec.guess, spec.step_kind, discrete_dims, spec.clip_factor)
