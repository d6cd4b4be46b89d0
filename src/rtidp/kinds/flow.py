"""Flow-matching policies (rectified flow, pi0's convention; rtidp.sampling.flow): Diffusion Policy's U-Net predicting
a velocity, trained by conditional flow matching, sampled cold by Euler or midpoint steps, warm-started by RTI-flow, or by RTC (its own setting).

The network and data windows are DP's; `noise.num_train_timesteps` (N) is the time grid (t = k / N, the network sees
N t) and `noise.num_inference_steps` the cold sampler's K; the DDPM betas are unused.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

from rtidp.config import require
from rtidp.kinds.base import Objective, PolicyKind, register_kind, require_global_cond
from rtidp.validate import is_number

if TYPE_CHECKING:
    import torch

    from rtidp.config import PolicyConfig
    from rtidp.model.policy import DiffusionPolicy
    from rtidp.sampling.base import Sampler, WarmSampler
    from rtidp.sampling.factory import SamplerSpec

TIME_SAMPLING = ("uniform", "beta")


@dataclass
class FlowConfig:
    """The training times: t = t_min + (1 - t_min) s with s uniform, or s ~ Beta(beta_alpha, 1) (pi0: alpha 1.5,
    t_min 0.001, weighting noisier times). Uniform is the default because RTI-flow integrates from tau <= 0.3, the
    times pi0's beta weights least (density ~ s^0.5); the beta option is there to measure the other choice."""

    time_sampling: str = "uniform"
    beta_alpha: float = 1.5
    t_min: float = 0.001

    def __post_init__(self) -> None:
        require(self.time_sampling in TIME_SAMPLING, "flow.time_sampling", f"must be one of {TIME_SAMPLING}",
                self.time_sampling)
        require(is_number(self.beta_alpha) and self.beta_alpha > 0, "flow.beta_alpha", "must be > 0", self.beta_alpha)
        require(is_number(self.t_min) and 0 <= self.t_min < 1, "flow.t_min", "must be in [0, 1)", self.t_min)

    def check_policy(self, cfg: "PolicyConfig") -> None:
        require_global_cond(cfg, "flow")

    def times(self, n: int, generator: "torch.Generator | None") -> "torch.Tensor":
        """n training times in [t_min, 1] (Beta(alpha, 1) by inversion, s = u^(1/alpha), so the run's generator
        alone draws them and a resumed run repeats them)."""
        import torch

        u = torch.rand(n, generator=generator)
        s = u if self.time_sampling == "uniform" else u.pow(1.0 / self.beta_alpha)
        return self.t_min + (1 - self.t_min) * s


class FlowObjective:
    """Conditional flow matching: MSE of the network's velocity at x_t = t eps + (1 - t) x0 against eps - x0."""

    def __init__(self, policy: "DiffusionPolicy") -> None:
        self.policy = policy

    def __call__(self, obs: "torch.Tensor", action: "torch.Tensor",
                 generator: "torch.Generator | None" = None) -> "torch.Tensor":
        import torch
        import torch.nn.functional as F

        from rtidp.sampling.flow import interpolate, velocity_target

        p = self.policy
        x0 = p.to_model_space(action)
        cond = p.window_cond(obs, generator)
        noise = torch.randn(x0.shape, generator=generator, dtype=x0.dtype)
        t = p.cfg.section.times(x0.shape[0], generator).to(x0.dtype)
        n_grid = p.cfg.noise.num_train_timesteps
        return F.mse_loss(p.model(interpolate(x0, noise, t), n_grid * t, cond), velocity_target(x0, noise))


@register_kind
class FlowKind(PolicyKind):
    name = "flow"
    section = FlowConfig
    samplers = ("rti", "euler", "midpoint", "rtc")  # rtc: rtidp.sampling.flow_rtc, Euler steps with RTC guidance
    output = "velocity"
    description = "flow matching: the U-Net predicts a velocity (pi0's path), Euler / midpoint ODE steps"

    def default_spec(self, cfg: "PolicyConfig") -> "SamplerSpec":
        """RTI's default preset (the one default of an rti spec), as RTI-flow."""
        from rtidp.sampling.factory import SamplerSpec

        return SamplerSpec.default().for_policy(cfg)

    def check_spec(self, spec: "SamplerSpec") -> None:
        super().check_spec(spec)
        if spec.kind != "rti":
            return
        if spec.step_kind != "ddpm" or spec.first_kind != "ddpm":
            raise ValueError("step_kind and first_kind choose DP's schedulers; a flow policy's RTI integrates its ODE "
                             "with solver (euler | midpoint)")
        if spec.escalate is not None:
            raise ValueError("adaptive RTI (escalate) is not built for flow policies")

    def make_samplers(self, spec: "SamplerSpec", cfg: "PolicyConfig") -> tuple["Sampler", "WarmSampler | None"]:
        from rtidp.sampling.flow import FlowSampler, FlowWarm

        self.check_spec(spec)
        n = cfg.noise.num_train_timesteps
        k = spec.num_inference_steps or cfg.noise.num_inference_steps or n
        if spec.kind == "rtc":
            from rtidp.sampling.flow_rtc import FlowRealTimeChunking

            d = cfg.data
            start = d.n_obs_steps - 1 if d.action_start is None else d.action_start
            rtc = FlowRealTimeChunking(n, k, spec.guidance, spec.delay or 0, start)  # type: ignore[arg-type]
            return rtc.cold, rtc
        if spec.kind != "rti":
            return FlowSampler(n, k, spec.kind), None
        solver = spec.solver or "euler"
        warm = FlowWarm(n, spec.rti_steps, spec.guess, solver, cfg.discrete.dims, spec.clip_factor, spec.tail)  # type: ignore[arg-type]
        return FlowSampler(n, k, solver), warm

    def objective(self, policy: "DiffusionPolicy", load_policy: Callable[[str], "DiffusionPolicy"]) -> Objective:
        return FlowObjective(policy)

    def noisy_levels(self, policy: "DiffusionPolicy", naction: "torch.Tensor", noise: "torch.Tensor",
                     generator: "torch.Generator | None") -> tuple["torch.Tensor", "torch.Tensor"]:
        raise ValueError("a flow policy trains by flow matching (rtidp.kinds.flow.FlowObjective), not epsilon matching")
