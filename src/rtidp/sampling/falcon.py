"""Falcon (Chen et al., ICML 2025, "Fast Visuomotor Policies via Partial Denoising"), training-free: keep the
partially denoised chunk of the previous prediction and continue denoising from it when it is consistent with the
current observation, else denoise from noise.

What is the paper's: the buffer of partially denoised actions from earlier predictions, shifted by the executed
actions; starting the denoise there (here over DDIM) instead of from Gaussian noise; a consistency threshold; the
cold fallback. What is ours (the paper's exact criterion and defaults were not read here): one buffer entry, the
sample `partial` DDIM steps before the end (default half the steps), its new tail re-noised at that level (`reentry`); its consistency is the rms, over the shifted
overlap, of the network's clean estimate of the shifted entry under the current observation minus the clean estimate
it had under its own; at most `threshold` (normalised units) it is reused (`partial` NFE: the check is its first
step), above it the prediction is a cold DDIM denoise (1 + steps NFE). The state is (B, T, 3A): the chunk, the buffered
sample and its clean estimate, side by side (`state_width` = 3; RTIController keeps it as its previous chunk).
"""

from __future__ import annotations

import torch

from rtidp.sampling.base import EpsFn
from rtidp.sampling.full import FullSampler
from rtidp.sampling.noise import Schedule
from rtidp.sampling.rti import shift_chunk

SAMPLER = "falcon"  # the SamplerSpec kind of this sampler
THRESHOLD = 0.1  # ours: rms of the clean estimates' change, normalised units


class Falcon:
    """Falcon's cold (`sample`) and warm (`run`) predictions over DDIM with `num_inference_steps` (None: the policy's
    own, else all train steps); `partial` steps continue a reused entry (None: half, rounded up)."""

    state_width = 3

    def __init__(self, schedule: Schedule, num_inference_steps: int | None = None, threshold: float = THRESHOLD,
                 partial: int | None = None) -> None:
        self.cold = FullSampler(schedule, "ddim", num_inference_steps)
        k = self.cold.nfe
        if k < 2:
            raise ValueError(f"Falcon reuses a partially denoised chunk: it needs at least 2 DDIM steps, got {k}")
        self.partial = (k + 1) // 2 if partial is None else int(partial)
        if not 1 <= self.partial < k:
            raise ValueError(f"falcon partial must be in [1, {k - 1}] (steps of a reused chunk), got {partial}")
        self.scheduler = self.cold.scheduler
        self.timesteps = self.scheduler.timesteps
        self.j = k - self.partial  # index of the buffered step in the timesteps
        self.threshold = float(threshold)

    @property
    def nfe(self) -> int:
        return self.cold.nfe

    def estimate(self, x: torch.Tensor, e: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        ab = self.scheduler.alphas_cumprod[int(t)].to(x.dtype)
        return (x - (1 - ab).sqrt() * e) / ab.sqrt()

    def denoise(self, eps: EpsFn, x: torch.Tensor, cond: torch.Tensor, start: int, generator: torch.Generator | None,
                e: torch.Tensor | None = None) -> torch.Tensor:
        """DDIM from sample x at timesteps[start] to the end (e: the network's output there, if already computed),
        returning the state (chunk, the sample at the buffered step, its clean estimate)."""
        part = est = x
        for i in range(start, len(self.timesteps)):
            t = self.timesteps[i]
            e = eps(x, t, cond) if e is None else e
            if i == self.j:
                part, est = x, self.estimate(x, e, t)
            x = self.scheduler.step(e, t, x, generator=generator).prev_sample
            e = None
        return torch.cat([x, part, est], dim=-1)

    @torch.no_grad()
    def sample(self, eps: EpsFn, global_cond: torch.Tensor, shape: tuple[int, int, int],
               generator: torch.Generator | None = None) -> torch.Tensor:
        """A cold state (B, T, 3A) from fresh noise."""
        x = torch.randn(shape, generator=generator, dtype=global_cond.dtype, device=global_cond.device)
        return self.denoise(eps, x, global_cond, 0, generator)

    def consistency(self, est_now: torch.Tensor, est_then: torch.Tensor, n_executed: torch.Tensor) -> torch.Tensor:
        """(B,) rms over positions 0 .. T - n of the clean estimates' difference."""
        T = est_now.shape[1]
        inside = torch.arange(T, device=est_now.device)[None, :] < (T - n_executed.to(est_now.device))[:, None]
        sq = ((est_now - est_then) ** 2).mean(dim=-1) * inside
        return (sq.sum(dim=1) / inside.sum(dim=1).clamp(min=1)).sqrt()

    def reentry(self, prev: torch.Tensor, n: torch.Tensor, generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The buffered sample and clean estimate shifted by the `n` (B,) executed actions. The last n positions, which
        no earlier sample covers, are put at the buffered step's noise level with fresh noise around the shifted
        estimate's last step (the shift alone would repeat one noisy sample there, noise that is not Gaussian)."""
        A = prev.shape[2] // 3
        part, est = shift_chunk(prev[..., A : 2 * A], n), shift_chunk(prev[..., 2 * A :], n)
        ab = self.scheduler.alphas_cumprod[int(self.timesteps[self.j])].to(part.dtype)
        noise = torch.randn(part.shape, generator=generator, dtype=part.dtype, device=part.device)
        T = part.shape[1]
        tail = torch.arange(T, device=part.device)[None, :] >= (T - n.to(part.device))[:, None]
        return torch.where(tail[..., None], ab.sqrt() * est + (1 - ab).sqrt() * noise, part), est

    @torch.no_grad()
    def run(self, eps: EpsFn, prev: torch.Tensor, n_executed: int | torch.Tensor, cond: torch.Tensor,
            generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The next states from the previous ones, `n_executed` of whose actions ran; (states, NFE per row)."""
        B, A = prev.shape[0], prev.shape[2] // 3
        n = torch.as_tensor(n_executed).long().expand(B)
        part, est = self.reentry(prev, n, generator)
        t = self.timesteps[self.j]
        e = eps(part, t, cond)
        ok = self.consistency(self.estimate(part, e, t), est, n) <= self.threshold
        out = torch.empty_like(prev)
        nfe = torch.where(ok, float(self.partial), float(1 + self.nfe)).cpu()
        keep, cold = torch.nonzero(ok).flatten(), torch.nonzero(~ok).flatten()
        if len(keep):
            out[keep] = self.denoise(eps, part[keep], cond[keep], self.j, generator, e[keep])
        if len(cold):
            out[cold] = self.sample(eps, cond[cold], (len(cold), prev.shape[1], A), generator)
        return out, nfe
