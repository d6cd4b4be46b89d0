"""diffusers' DDPMScheduler.step with its per-timestep coefficients computed once.

The scheduler's step recomputes about 25 scalar tensor ops and two timestep look-ups per call, which
is a tenth of a small network's forward time at batch 1. This computes the same coefficients with the
scheduler's own formulas once per timestep and then applies exactly the same tensor expressions, so
its output is bit-identical to `scheduler.step(...).prev_sample` (tested) for the configuration
Diffusion Policy uses (epsilon prediction, fixed_small variance, clip_sample, no thresholding).
Other configurations fall back to the scheduler's own step.
"""

from __future__ import annotations

import torch
from diffusers import DDPMScheduler


class DDPMStep:
    """Callable (eps_out, t, sample, generator) -> previous sample."""

    def __init__(self, scheduler: DDPMScheduler) -> None:
        self.scheduler = scheduler
        c = scheduler.config
        self.fast = c.prediction_type == "epsilon" and c.variance_type == "fixed_small" and not c.thresholding
        self._coeffs: dict[int, tuple[torch.Tensor, ...]] = {}

    def coeffs(self, t: int) -> tuple[torch.Tensor, ...]:
        if t not in self._coeffs:
            s = self.scheduler
            prev_t = s.previous_timestep(t)
            a_t = s.alphas_cumprod[t]
            a_prev = s.alphas_cumprod[prev_t] if prev_t >= 0 else s.one
            b_t, b_prev = 1 - a_t, 1 - a_prev
            cur_a = a_t / a_prev
            cur_b = 1 - cur_a
            x0_coeff = (a_prev ** (0.5) * cur_b) / b_t
            x_coeff = cur_a ** (0.5) * b_prev / b_t
            std = s._get_variance(t) ** 0.5 if t > 0 else None
            self._coeffs[t] = (b_t ** (0.5), a_t ** (0.5), x0_coeff, x_coeff, std)  # type: ignore[assignment]
        return self._coeffs[t]

    def apply(self, model_output: torch.Tensor, t: int, sample: torch.Tensor, noise: torch.Tensor | None) -> torch.Tensor:
        """The fast step with its variance noise given (None where t = 0): __call__'s arithmetic, also what the
        compiled graphs of rtidp.deploy.graph trace."""
        sb, sa, c0, cx, std = self.coeffs(t)
        x0 = (sample - sb * model_output) / sa
        if self.scheduler.config.clip_sample:
            r = self.scheduler.config.clip_sample_range
            x0 = x0.clamp(-r, r)
        prev = c0 * x0 + cx * sample
        if std is not None:
            prev = prev + std * noise
        return prev

    def adds_noise(self, t: int) -> bool:
        """Whether the step at t draws variance noise (every t > 0)."""
        return self.coeffs(t)[4] is not None

    def __call__(
        self, model_output: torch.Tensor, t: torch.Tensor | int, sample: torch.Tensor, generator: torch.Generator | None
    ) -> torch.Tensor:
        if not self.fast:
            return self.scheduler.step(model_output, t, sample, generator=generator).prev_sample
        t = int(t)
        noise = None
        if self.adds_noise(t):
            noise = torch.randn(model_output.shape, generator=generator, device=model_output.device,
                                dtype=model_output.dtype)
        return self.apply(model_output, t, sample, noise)
