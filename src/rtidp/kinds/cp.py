"""Consistency Policy (Prasad et al. 2024): a consistency-trajectory student of a DP teacher, sampled in 1 step or
along a short chain (rtidp.sampling.consistency), trained by CTM distillation (rtidp.kinds.ctm)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

from rtidp.config import int_at_least, require
from rtidp.kinds.base import Objective, PolicyKind, register_kind, require_global_cond
from rtidp.validate import is_int, is_number

if TYPE_CHECKING:
    import torch

    from rtidp.config import PolicyConfig
    from rtidp.model.policy import DiffusionPolicy
    from rtidp.sampling.base import Sampler, WarmSampler
    from rtidp.sampling.factory import SamplerSpec


@dataclass
class ConsistencyConfig:
    """CP's distillation: the teacher policy file (a DP checkpoint; its DDPM levels are the student's time grid), the
    teacher's ODE solver between adjacent levels, the DSM loss weight and the default multi-step chain (levels the
    1-step output is re-noised to and mapped to 0 from again)."""

    teacher: str | None = None
    solver: str = "euler"
    dsm_weight: float = 1.0
    grid_stride: int = 5
    chain: tuple[int, ...] = (99, 94, 44)  # sigma 2029 (pure noise), 12.0, 0.87: CP's bins 0, 27, 54 of its 80-bin grid, on a stride-5 grid

    def __post_init__(self) -> None:
        require(self.solver in ("heun", "euler"), "cp.solver", "must be 'heun' or 'euler'", self.solver)
        int_at_least(self, "cp", "grid_stride", 1)
        require(is_number(self.dsm_weight) and self.dsm_weight >= 0, "cp.dsm_weight", "must be >= 0", self.dsm_weight)
        require(len(self.chain) >= 1 and all(is_int(k) and k >= 0 for k in self.chain), "cp.chain",
                "must be a non-empty list of non-negative timesteps", self.chain)

    def check_policy(self, cfg: "PolicyConfig") -> None:
        top = cfg.noise.num_train_timesteps - 1
        require(self.chain[0] == top and all(a > b for a, b in zip(self.chain, self.chain[1:])),
                "cp.chain", f"must start at the top level {top} (pure noise) and decrease", self.chain)
        require_global_cond(cfg, "CP")


@register_kind
class ConsistencyKind(PolicyKind):
    name = "cp"
    section = ConsistencyConfig
    samplers = ("cp",)
    time_cond = "step_stop"
    description = "Consistency Policy: a CTM student of a DP teacher, 1 or a few steps"

    def make_samplers(self, spec: "SamplerSpec", cfg: "PolicyConfig") -> tuple["Sampler", "WarmSampler | None"]:
        from rtidp.sampling.consistency import ConsistencySampler

        n = spec.num_inference_steps or 1
        chain = cfg.section.chain
        if n > len(chain):
            raise ValueError(f"the policy's chain (cp.chain) has {len(chain)} levels; {n} steps were asked for")
        return ConsistencySampler(cfg.noise, chain[:n]), None

    def time_inputs(self, t: torch.Tensor, batch: int, horizon: int) -> tuple[torch.Tensor, ...]:
        import torch

        from rtidp.sampling.consistency import CLEAN

        return t.expand(batch), torch.full((batch,), CLEAN)

    def objective(self, policy: "DiffusionPolicy", load_policy: Callable[[str], "DiffusionPolicy"]) -> Objective:
        from rtidp.kinds.ctm import CTMObjective

        teacher = policy.cfg.section.teacher
        if not teacher:
            raise ValueError("a Consistency Policy run needs its teacher: set cp.teacher to a DP policy file")
        return CTMObjective(policy, load_policy(teacher))

    def noisy_levels(self, policy: "DiffusionPolicy", naction: torch.Tensor, noise: torch.Tensor,
                     generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
        raise ValueError("a Consistency Policy student trains against its teacher: rtidp.kinds.ctm.CTMObjective")

    def dp_weight(self, key: str, value: torch.Tensor, student: "DiffusionPolicy") -> tuple[str, torch.Tensor]:
        """CP's own warm start from its teacher: zero FiLM columns for the stop-time embedding (the student starts
        as the teacher for any stop time), and F = -eps (its clean estimate is the teacher's at small sigma)."""
        import torch

        dsed = student.cfg.model.diffusion_step_embed_dim
        if key.endswith("cond_encoder.1.weight"):
            value = torch.cat([value[:, :dsed], torch.zeros(value.shape[0], dsed, dtype=value.dtype), value[:, dsed:]], dim=1)
        elif key.startswith(f"final_conv.{len(student.model.final_conv) - 1}."):
            value = -value
        return key, value
