"""A whole prediction as one module: the warm start (shift, re-noise, K' DDPM steps) or the full denoise.

Python then runs one compiled call per prediction instead of a loop of network calls with tensor arithmetic
between them. Randomness enters as an input tensor `noise` (S, B, T, A), drawn in the order rtidp's samplers
draw it from their generator (the re-noise first if any, then one draw per step with t > 0), so a graph fed
the same draws reproduces the controller's chunks. Covered: DDPM steps with Diffusion Policy's scheduler
settings (epsilon prediction, fixed_small variance), global-cond policies, raw/renoise guesses, both tails,
RTI-clip. Adaptive RTI branches on data and stays in Python.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from rtidp.model.policy import DiffusionPolicy
from rtidp.sampling.ddpm_step import DDPMStep
from rtidp.sampling.discrete import clip_guess
from rtidp.sampling.rti import WarmStart, _tail


def _ddpm_steps(step: DDPMStep, timesteps: Sequence[int]) -> list[tuple[int, tuple[float | None, ...]]]:
    if not isinstance(step, DDPMStep) or not step.fast:
        raise ValueError("compiled predictions cover DDPM steps with epsilon prediction and fixed_small variance only")
    return [(int(t), step.coeffs(int(t))) for t in timesteps]


class _Denoise(nn.Module):
    """The DDPM reverse steps over fixed timesteps, with DDPMStep's exact arithmetic."""

    def __init__(self, policy: DiffusionPolicy, step: DDPMStep, timesteps: Sequence[int]) -> None:
        super().__init__()
        if policy.inpaint:
            raise ValueError("compiled predictions need a global-cond policy (obs-inpainting policies run eagerly)")
        self.model = policy.model
        self.steps = _ddpm_steps(step, timesteps)
        cfg = step.scheduler.config
        self.clip = float(cfg.clip_sample_range) if cfg.clip_sample else None

    def denoise(self, x: torch.Tensor, cond: torch.Tensor, noise: torch.Tensor, first: int) -> torch.Tensor:
        """noise[first + j] is the draw of the j-th step with t > 0."""
        j = first
        B = x.shape[0]
        for t, (sb, sa, c0, cx, std) in self.steps:
            e = self.model(x, torch.full((B,), float(t), dtype=torch.float32, device=x.device), cond)
            x0 = (x - sb * e) / sa
            if self.clip is not None:
                x0 = x0.clamp(-self.clip, self.clip)
            x = c0 * x0 + cx * x
            if std is not None:
                x = x + std * noise[j]
                j += 1
        return x


class WarmGraph(_Denoise):
    """forward(cond (B, C), prev (B, T, A) normalised, n_executed (B,) long, noise (S, B, T, A)) -> next chunk."""

    def __init__(self, policy: DiffusionPolicy, warm: WarmStart) -> None:
        if warm.fallback is not None:
            raise ValueError("adaptive RTI (escalate) branches per environment and is not compiled")
        if warm.step_kind != "ddpm":
            raise ValueError("compiled warm starts run DDPM steps only")
        super().__init__(policy, warm.step, [int(t) for t in warm.scheduler.timesteps])
        self.tail = warm.tail
        self.renoise = warm.guess_mode == "renoise" and warm.steps[0] > 0
        ab = warm.scheduler.alphas_cumprod[warm.steps[0]]
        self.noise_coeffs = (ab**0.5, (1 - ab) ** 0.5)  # scheduler.add_noise's
        self.discrete_dims, self.clip_factor = warm.discrete_dims, warm.clip_factor
        self.n_noise = int(self.renoise) + sum(1 for t in warm.steps if t > 0)

    def forward(self, cond: torch.Tensor, prev: torch.Tensor, n_executed: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        T = prev.shape[1]
        full = torch.cat([prev, _tail(prev, T, self.tail)], dim=1)
        idx = (torch.arange(T, device=prev.device)[None, :] + n_executed[:, None]).clamp(0, 2 * T - 1)
        x = torch.gather(full, 1, idx[:, :, None].expand(-1, -1, prev.shape[2]))
        if self.clip_factor is not None:
            x = clip_guess(x, self.discrete_dims, self.clip_factor)
        if self.renoise:
            sa, sb = self.noise_coeffs
            x = sa * x + sb * noise[0]
        return self.denoise(x, cond, noise, int(self.renoise))


class FullGraph(_Denoise):
    """forward(cond (B, C), noise (S, B, T, A)) -> chunk: the full DDPM denoise from noise[0]."""

    def __init__(self, policy: DiffusionPolicy, step: DDPMStep, timesteps: Sequence[int]) -> None:
        super().__init__(policy, step, timesteps)
        self.n_noise = 1 + sum(1 for t in timesteps if int(t) > 0)

    def forward(self, cond: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        return self.denoise(noise[0], cond, noise, 1)


def draw_noise(n: int, shape: tuple[int, ...], generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    """(n, *shape) standard normal draws, one randn call each in order, as the eager samplers draw them."""
    if n == 0:
        return torch.zeros((0, *shape), dtype=like.dtype, device=like.device)
    return torch.stack([torch.randn(shape, generator=generator, dtype=like.dtype, device=like.device) for _ in range(n)])
