"""Streaming Diffusion Policy (SDP; Hoeg, Du, Egeland 2024): an action buffer whose noise levels rise along the horizon.

The buffer is split into chunks of Ta actions after the To - 1 observed steps; at steady state chunk c sits at
level floor(N (c + 1) / h) - 1 (Push-T, N = 100, h = 2 chunks: 49 and 99). A prediction lowers every position by one
level per network call until the first chunk is clean (N / h = 50 calls), executes it, shifts the buffer by Ta,
drops the leftover partial chunk and appends pure noise at level N - 1. The facts follow the authors' code
(github.com/Streaming-Diffusion-Policy/streaming_diffusion_policy, "TEDi" there), including its buffer start
(zeros noised to the steady-state levels) and that the observed steps keep the clean executed action while being
labelled with the first chunk's level. Nothing here holds state between predictions; RTIController keeps the buffer.
"""

from __future__ import annotations

import torch

from rtidp.sampling.base import EpsFn
from rtidp.sampling.noise import Schedule, ddpm_scheduler

SAMPLER = "sdp"  # the SamplerSpec kind of this sampler


def n_chunks(horizon: int, n_obs_steps: int, n_action_steps: int) -> int:
    """Complete chunks of Ta actions after the To - 1 observed steps."""
    return (horizon - (n_obs_steps - 1)) // n_action_steps


def chunk_index(horizon: int, n_obs_steps: int, n_action_steps: int) -> torch.Tensor:
    """(T,) chunk of each position: observed steps in chunk 0, the leftover partial chunk in the last one."""
    h = n_chunks(horizon, n_obs_steps, n_action_steps)
    idx = (torch.arange(horizon) - (n_obs_steps - 1)).clamp(min=0) // n_action_steps
    return idx.clamp(max=h - 1)


def chunk_levels(horizon: int, n_obs_steps: int, n_action_steps: int, n_train: int,
                 offset: torch.Tensor | int = 0) -> torch.Tensor:
    """Levels floor(N (c + 1) / h) - 1 - offset per position: (T,) for an int offset, (B, T) for a (B,) one."""
    h = n_chunks(horizon, n_obs_steps, n_action_steps)
    top = (n_train * (chunk_index(horizon, n_obs_steps, n_action_steps) + 1)) // h - 1
    off = torch.as_tensor(offset)
    return top - off if off.ndim == 0 else top[None, :] - off[:, None]


def training_levels(batch: int, horizon: int, n_obs_steps: int, n_action_steps: int, n_train: int,
                    constant_weight: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """(B, T) training levels of one batch: with probability constant_weight one uniform level per sample (DP's),
    else the chunk-wise levels with one random offset j in [0, N / h) per sample (SDP's mixture, drawn per batch)."""
    if float(torch.rand((), generator=generator)) < constant_weight:
        return torch.randint(0, n_train, (batch, 1), generator=generator).expand(batch, horizon).clone()
    h = n_chunks(horizon, n_obs_steps, n_action_steps)
    j = torch.randint(0, n_train // h, (batch,), generator=generator)
    return chunk_levels(horizon, n_obs_steps, n_action_steps, n_train, j)


class PositionDDPM:
    """SDP's per-position DDPM step (epsilon, fixed_small, clip_sample): every position at its own level lowered by one,
    with the authors' DDPMTEDiScheduler's formulas (the schedule's betas; diffusers' DDPM step derives them from the
    cumulative products instead, the same to float rounding)."""

    def __init__(self, schedule: Schedule) -> None:
        s = ddpm_scheduler(schedule)
        c = s.config
        if c.prediction_type != "epsilon" or c.variance_type != "fixed_small" or c.thresholding:
            raise ValueError("SDP's per-position step supports epsilon prediction with fixed_small variance only")
        self.clip = float(c.clip_sample_range) if c.clip_sample else None
        self.betas = s.betas.to(torch.float32)
        self.alphas = 1.0 - self.betas
        self.a = torch.cumprod(self.alphas, dim=0)
        self.a_prev = torch.cat([torch.ones(1), self.a[:-1]])
        self.std = ((1 - self.a_prev) / (1 - self.a) * self.betas).clamp(min=1e-20) ** 0.5
        self.n_train = int(c.num_train_timesteps)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, levels: torch.Tensor) -> torch.Tensor:
        """q(x_k | x_0) per position: levels (B, T) or (T,)."""
        a = self.a.to(x0.device, x0.dtype)[levels.clamp(min=0).to(x0.device)]
        while a.ndim < x0.ndim:
            a = a[..., None]
        return a**0.5 * x0 + (1 - a) ** 0.5 * noise

    def step(self, eps: torch.Tensor, levels: torch.Tensor, x: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """One reverse step at each position's level (B, T): variance noise where the level is > 0; positions below 0
        are already clean and kept."""
        k = levels.clamp(min=0)
        a, ap, beta, alpha, std = (v.to(x.device, x.dtype)[k][..., None]
                                   for v in (self.a, self.a_prev, self.betas, self.alphas, self.std))
        x0 = (x - (1 - a) ** 0.5 * eps) / a**0.5
        if self.clip is not None:
            x0 = x0.clamp(-self.clip, self.clip)
        prev = (ap**0.5 * beta) / (1 - a) * x0 + alpha**0.5 * (1 - ap) / (1 - a) * x
        prev = torch.where((levels > 0)[..., None], prev + std * noise, prev)
        return torch.where((levels >= 0)[..., None], prev, x)


class StreamingSampler:
    """SDP's predictions behind the samplers' interfaces: `sample` (an episode's first: zeros noised to the
    steady-state levels) and `run` (later ones: the previous buffer shifted by Ta and refilled with noise).

    Both denoise until the first chunk is clean: N / h network calls (Push-T: 50), eps(x, levels (B, T), cond).
    """

    def __init__(self, schedule: Schedule, horizon: int, n_obs_steps: int, n_action_steps: int) -> None:
        self.ddpm = PositionDDPM(schedule)
        self.horizon, self.n_obs_steps, self.n_action_steps = horizon, n_obs_steps, n_action_steps
        self.h = n_chunks(horizon, n_obs_steps, n_action_steps)
        if self.h < 2:
            raise ValueError(f"SDP needs at least two chunks of {n_action_steps} actions in the horizon {horizon}")
        self.levels = chunk_levels(horizon, n_obs_steps, n_action_steps, self.ddpm.n_train)
        self.last = n_obs_steps - 1 + n_action_steps - 1  # the last executed position: clean when a prediction ends
        self.keep = n_obs_steps - 1 + n_action_steps * (self.h - 1)  # positions kept after a shift (the rest is new)

    @property
    def nfe(self) -> int:
        return int(self.levels[self.last]) + 1

    def denoise(self, eps: EpsFn, x: torch.Tensor, cond: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        """From the steady-state levels until the first chunk is clean."""
        levels = self.levels.to(x.device)[None].expand(x.shape[0], -1)
        for _ in range(self.nfe):
            noise = torch.randn(x.shape, generator=generator, dtype=x.dtype, device=x.device)
            x = self.ddpm.step(eps(x, levels, cond), levels, x, noise)
            levels = (levels - 1).clamp(min=-1)
        return x

    @torch.no_grad()
    def sample(self, eps: EpsFn, global_cond: torch.Tensor, shape: tuple[int, int, int],
               generator: torch.Generator | None = None) -> torch.Tensor:
        """An episode's first prediction: zeros noised to the steady-state levels (SDP's 'zero' buffer start)."""
        noise = torch.randn(shape, generator=generator, dtype=global_cond.dtype, device=global_cond.device)
        x = self.ddpm.add_noise(torch.zeros_like(noise), noise, self.levels.to(noise.device)[None].expand(shape[0], -1))
        return self.denoise(eps, x, global_cond, generator)

    def refill(self, prev: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        """The previous buffer shifted by Ta, its partial chunk dropped and pure noise appended."""
        kept = prev[:, self.n_action_steps : self.n_action_steps + self.keep]
        new = torch.randn((prev.shape[0], self.horizon - self.keep, prev.shape[2]), generator=generator,
                          dtype=prev.dtype, device=prev.device)
        return torch.cat([kept, new], dim=1)

    @torch.no_grad()
    def run(self, eps: EpsFn, prev: torch.Tensor, n_executed: int | torch.Tensor, cond: torch.Tensor,
            generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The next buffer from the previous one, of which all Ta actions ran; (buffer, NFE per row)."""
        n = torch.as_tensor(n_executed)
        if bool((n != self.n_action_steps).any()):
            raise ValueError(f"SDP shifts its buffer by the {self.n_action_steps} actions of a chunk; "
                             f"{n.tolist()} were executed (run it with n_action_steps {self.n_action_steps})")
        out = self.denoise(eps, self.refill(prev, generator), cond, generator)
        return out, torch.full((prev.shape[0],), float(self.nfe))
