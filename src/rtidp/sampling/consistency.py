"""Consistency Policy (CP; Prasad et al. 2024) sampling: a consistency-trajectory student G(x_t, t, s).

The student is a DP-shaped network that also sees a stop time s. Its time grid is the teacher's own DDPM levels
(k = 0..N-1, plus CLEAN = -1 for the data itself), so the teacher needs no new parameterisation. In the variance-
exploding variable y = x / sqrt(abar), sigma = sqrt((1 - abar) / abar), CTM's G(y, t, s) = (s/t) y + (1 - s/t) g
(CP's CTM_calc_out) is DDIM's jump from t to s given the clean estimate g; g = c_skip(t) y + c_out(t) F(x_t, t, s) with
CP's boundary scalings (sigma_data 0.5, sigma_min 0 = CLEAN), so F predicts the data where the noise is large (an
epsilon output would have to be exact to 1 / sigma_max = 5e-4 there). F starts as the teacher's network with its
output negated: at small sigma, c_skip -> 1 and c_out -> sigma, and g is the teacher's own clean estimate.
Sampling: one step G(noise, N-1, CLEAN); or a chain, CP's multi-step sampling: re-noise the clean estimate to each
further level of `chain` and map it to CLEAN again (CP's defaults re-noise to bins 27 and 54 of its 80-bin grid,
sigma 12.0 and 0.886; our levels 94 and 44, on the stride-5 grid).
"""

from __future__ import annotations

from typing import Callable, Sequence

import torch

from rtidp.sampling.noise import Schedule, ddpm_scheduler

SAMPLER = "cp"  # the SamplerSpec kind of this sampler

CLEAN = -1
SIGMA_DATA = 0.5  # CP's data_std
StudentFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
"""F(sample (B, T, A), t (B,), global_cond (B, C), stop (B,)) -> the student network's output (B, T, A)."""


class Levels:
    """abar of each grid level (CLEAN: 1) and the jumps between levels in the DP's variable x_k."""

    def __init__(self, schedule: Schedule) -> None:
        s = ddpm_scheduler(schedule)
        self.n_train = int(s.config.num_train_timesteps)
        self.clip = float(s.config.clip_sample_range) if s.config.clip_sample else None
        self._abar = torch.cat([torch.ones(1), s.alphas_cumprod.to(torch.float32)])  # index k + 1

    def abar(self, k: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """abar at levels k (B,), shaped to broadcast over `like` (B, T, A)."""
        a = self._abar.to(like.device)[k.long() + 1].to(like.dtype)
        return a.reshape(-1, *([1] * (like.ndim - 1)))

    def sigma(self, k: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        a = self.abar(k, like)
        return ((1 - a) / a).sqrt()

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        a = self.abar(k, x0)
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def clean_estimate(self, x: torch.Tensor, eps: torch.Tensor, t: torch.Tensor, clip: bool = False) -> torch.Tensor:
        """x0 from the noise estimate at level t (t >= 0); clipped to the data range if `clip` (as DDPM samples)."""
        a = self.abar(t, x)
        x0 = (x - (1 - a).sqrt() * eps) / a.sqrt()
        return x0.clamp(-self.clip, self.clip) if clip and self.clip is not None else x0

    def ddim_step(self, x: torch.Tensor, eps: torch.Tensor, t: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """diffusers' DDIM step (eta 0) from level t to s: the clipped clean estimate, the noise estimate as given."""
        x0 = self.clean_estimate(x, eps, t, clip=True)
        a = self.abar(s, x)
        return a.sqrt() * x0 + (1 - a).sqrt() * eps

    def jump(self, x: torch.Tensor, x0: torch.Tensor, t: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """DDIM's deterministic jump from level t to level s <= t given the clean estimate x0, the noise estimate
        re-derived from it (diffusers' use_clipped_model_output; s = t: x itself)."""
        at, as_ = self.abar(t, x), self.abar(s, x)
        ratio = torch.where(at < 1, ((1 - as_) / (1 - at).clamp(min=1e-12)).sqrt(), torch.ones_like(at))
        return ratio * x + (as_.sqrt() - ratio * at.sqrt()) * x0


def student_grid(n_train: int, stride: int) -> torch.Tensor:
    """The student's time grid: teacher levels N-1, N-1-stride, ... (>= 0), then CLEAN."""
    return torch.tensor([*range(n_train - 1, -1, -stride), CLEAN])


def boundary_scalings(sigma: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """CP's c_skip, c_out (its `scaling: boundary`, with sigma_min 0): g = y at sigma 0."""
    sd2 = SIGMA_DATA**2
    return sd2 / (sigma**2 + sd2), sigma * SIGMA_DATA / (sigma**2 + sd2).sqrt()


def student_x0(net: StudentFn, levels: Levels, x: torch.Tensor, t: torch.Tensor, s: torch.Tensor,
               cond: torch.Tensor) -> torch.Tensor:
    """The student's clean estimate g(x_t, t, s) = c_skip y + c_out F (F: the network on the VP sample x_t)."""
    sigma = levels.sigma(t, x)
    c_skip, c_out = boundary_scalings(sigma)
    return c_skip * x * (1 + sigma**2).sqrt() + c_out * net(x, t, cond, s)


def ctm_g(net: StudentFn, levels: Levels, x: torch.Tensor, t: torch.Tensor, s: torch.Tensor, cond: torch.Tensor,
          clip: bool = False) -> torch.Tensor:
    """The student's G(x_t, t, s): where the teacher's probability-flow trajectory through x_t is at level s
    (clip: the clean estimate clipped to the data range, as CP samples)."""
    x0 = student_x0(net, levels, x, t, s, cond)
    if clip and levels.clip is not None:
        x0 = x0.clamp(-levels.clip, levels.clip)
    return levels.jump(x, x0, t, s)


class ConsistencySampler:
    """CP's 1-step or chained sampling behind the samplers' interface (`sample`, `nfe`), so RTIController runs it
    as the full denoise of every prediction. chain: the levels each step starts from (first: N-1, pure noise)."""

    def __init__(self, schedule: Schedule, chain: Sequence[int]) -> None:
        self.levels = Levels(schedule)
        self.chain = tuple(int(k) for k in chain)
        if not self.chain or any(not 0 <= k < self.levels.n_train for k in self.chain):
            raise ValueError(f"chain must be levels in [0, {self.levels.n_train - 1}], got {list(chain)}")
        self.name = f"cp-{len(self.chain)}"

    @property
    def nfe(self) -> int:
        return len(self.chain)

    @torch.no_grad()
    def sample(self, eps: StudentFn, global_cond: torch.Tensor, shape: tuple[int, int, int],
               generator: torch.Generator | None = None) -> torch.Tensor:
        """A clean (B, T, A) chunk: noise at chain[0] mapped to CLEAN, re-noised to each later level and mapped again."""
        B = shape[0]
        kw = {"generator": generator, "dtype": global_cond.dtype, "device": global_cond.device}
        clean = torch.full((B,), CLEAN, dtype=torch.long, device=global_cond.device)
        x = torch.randn(shape, **kw)  # type: ignore[arg-type]
        out = x
        for i, k in enumerate(self.chain):
            t = torch.full((B,), k, dtype=torch.long, device=global_cond.device)
            if i:
                x = self.levels.add_noise(out, torch.randn(shape, **kw), t)  # type: ignore[arg-type]
            out = ctm_g(eps, self.levels, x, t, clean, global_cond, clip=True)
        return out
