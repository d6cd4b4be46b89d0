"""Streaming Diffusion Policy (Hoeg et al. 2024): a level per chunk position rising along the horizon; its buffer
(rtidp.sampling.streaming) serves both the first prediction and the warm ones."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from rtidp.config import require
from rtidp.kinds.base import PolicyKind, register_kind, require_global_cond
from rtidp.validate import is_number

if TYPE_CHECKING:
    import torch

    from rtidp.config import PolicyConfig
    from rtidp.model.policy import DiffusionPolicy
    from rtidp.sampling.base import Sampler, WarmSampler
    from rtidp.sampling.factory import SamplerSpec


@dataclass
class StreamingConfig:
    """SDP's training mixture (their code's Push-T values): per batch, with probability `constant_weight` one uniform
    level per sample (as DP), else chunk-wise rising levels."""

    constant_weight: float = 0.2
    chunk_weight: float = 0.8

    def __post_init__(self) -> None:
        for name in ("constant_weight", "chunk_weight"):
            v = getattr(self, name)
            require(is_number(v) and 0 <= v <= 1, f"sdp.{name}", "must be in [0, 1]", v)
        require(abs(self.constant_weight + self.chunk_weight - 1) < 1e-9, "sdp.chunk_weight",
                "must sum to 1 with sdp.constant_weight", self.chunk_weight)

    def check_policy(self, cfg: "PolicyConfig") -> None:
        chunks = (cfg.data.horizon - (cfg.data.n_obs_steps - 1)) // cfg.data.n_action_steps
        require(chunks >= 2, "data.horizon", "must hold at least two chunks of n_action_steps after the To - 1 "
                "observed steps for SDP (Push-T: 20 with To 2, Ta 8)", cfg.data.horizon)
        require_global_cond(cfg, "SDP")


@register_kind
class StreamingKind(PolicyKind):
    name = "sdp"
    section = StreamingConfig
    samplers = ("sdp",)
    time_cond = "per_position"
    description = "Streaming Diffusion Policy: a level per position, a rolling buffer"

    def check_spec(self, spec: "SamplerSpec") -> None:
        super().check_spec(spec)
        if spec.num_inference_steps is not None:
            raise ValueError("SDP's network calls per prediction follow from its levels (Push-T: 50); "
                             "num_inference_steps does not apply")

    def check_n_action_steps(self, n_action_steps: int, cfg: "PolicyConfig") -> None:
        n = cfg.data.n_action_steps
        if n_action_steps != n:
            raise ValueError(f"an SDP buffer executes its whole first chunk: n_action_steps must be {n}, got {n_action_steps}")

    def make_samplers(self, spec: "SamplerSpec", cfg: "PolicyConfig") -> tuple["Sampler", "WarmSampler | None"]:
        from rtidp.sampling.streaming import StreamingSampler

        d = cfg.data
        sdp = StreamingSampler(cfg.noise, d.horizon, d.n_obs_steps, d.n_action_steps)
        return sdp, sdp

    def embed_horizon(self, cfg: "PolicyConfig") -> int | None:
        return cfg.data.horizon

    def time_inputs(self, t: torch.Tensor, batch: int, horizon: int) -> tuple[torch.Tensor, ...]:
        return (t.expand(batch, horizon),)

    def noisy_levels(self, policy: "DiffusionPolicy", naction: torch.Tensor, noise: torch.Tensor,
                     generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
        """SDP's per-position levels (its chunk-wise mixture) and q(x_k | x_0) per position."""
        from rtidp.sampling.streaming import PositionDDPM, training_levels

        d, n_train = policy.cfg.data, policy.cfg.noise.num_train_timesteps
        t = training_levels(naction.shape[0], d.horizon, d.n_obs_steps, d.n_action_steps, n_train,
                            policy.cfg.section.constant_weight, generator)
        return PositionDDPM(policy.cfg.noise).add_noise(naction, noise, t), t

    def dp_weight(self, key: str, value: torch.Tensor, student: "DiffusionPolicy") -> tuple[str, torch.Tensor]:
        """The per-position embedding's first layer gets the DP's divided by the horizon in every position's block,
        so a uniform level gives the DP's embedding."""
        if not key.startswith("diffusion_step_encoder."):
            return key, value
        i, rest = key.split(".")[1:]
        if i == "1" and rest == "weight":
            value = (value / student.horizon).repeat(1, student.horizon)
        return f"diffusion_step_encoder.{int(i) + 2}.{rest}", value



