"""Real-time iteration (RTI-DP), the stateless part: build the warm-start guess, run a few reverse steps.

Every prediction after an episode's first takes the previous normalised chunk, shifts it by the number
of actions executed since (repeating the last action), and uses it as the sample at timestep
K' = steps[0] ('raw', as the paper's code) or re-noises it with the forward process q(A_K' | A_0)
('renoise'); then runs the scheduler's reverse steps over `steps`. What was predicted before and how
much of it ran is the caller's state (see rtidp.control.RTIController); this module holds none.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from diffusers import DDIMScheduler, DDPMScheduler

from rtidp.sampling.base import EpsFn
from rtidp.sampling.discrete import clip_guess
from rtidp.sampling.full import step_fn
from rtidp.sampling.noise import Schedule, ddim_scheduler, ddpm_scheduler, num_train_timesteps

GUESS_MODES = ("raw", "renoise")
STEP_KINDS = ("ddpm", "ddim")


def shift_chunk(chunk: torch.Tensor, n: int | torch.Tensor) -> torch.Tensor:
    """Drop the first n steps of a (B, T, A) chunk and repeat its last step n times at the end.

    `n` is one count for every row, or a (B,) tensor of counts, one per environment.
    """
    if isinstance(n, torch.Tensor) and n.ndim > 0:
        if n.shape != (chunk.shape[0],):
            raise ValueError(f"per-row shift counts must have shape ({chunk.shape[0]},), got {tuple(n.shape)}")
        if bool((n == n[0]).all()):
            return shift_chunk(chunk, int(n[0]))
        T = chunk.shape[1]
        idx = (torch.arange(T, device=chunk.device)[None, :] + n.to(chunk.device).long()[:, None]).clamp(0, T - 1)
        return torch.gather(chunk, 1, idx[:, :, None].expand(-1, -1, chunk.shape[2]))
    n = int(n)
    if n < 0:
        raise ValueError(f"cannot shift a chunk by a negative count ({n})")
    if n == 0:
        return chunk
    T = chunk.shape[1]
    n = min(n, T)
    tail = chunk[:, -1:].expand(-1, n, -1)
    return torch.cat([chunk[:, n:], tail], dim=1)


def parse_steps(steps: Sequence[int], num_train_timesteps: int) -> list[int]:
    """Validate a strictly descending list of integer timesteps in [0, num_train_timesteps) ending at 0."""
    s = []
    for k in steps:
        if isinstance(k, bool) or not isinstance(k, (int, float)) and not hasattr(k, "__index__"):
            raise ValueError(f"RTI steps must be integers, got {list(steps)}")
        if isinstance(k, float) and (not math.isfinite(k) or not k.is_integer()):
            raise ValueError(f"RTI steps must be integers, got {list(steps)}")
        s.append(int(k))
    if not s:
        raise ValueError("RTI step list is empty")
    if any(a <= b for a, b in zip(s, s[1:])):
        raise ValueError(f"RTI steps must be strictly descending, got {s}")
    if s[-1] != 0 or s[0] >= num_train_timesteps:
        raise ValueError(f"RTI steps must lie in [0, {num_train_timesteps}) and end at 0, got {s}")
    return s


def steps_from(start: int, stride: int = 1) -> list[int]:
    """[start, start - stride, ..., 0] (start must be a multiple of stride)."""
    if stride < 1 or start < 0 or start % stride:
        raise ValueError(f"start {start} must be a non-negative multiple of stride {stride}")
    return list(range(start, -1, -stride))


class WarmStart:
    """The warm prediction of RTI: guess from the previous chunk, then `len(steps)` reverse steps.

    schedule: a NoiseConfig or a diffusers scheduler object (its betas are used; the warm steps run
    DDPM or DDIM by `step_kind`). discrete_dims + clip_factor: RTI-clip's snap of the guess.
    """

    def __init__(
        self,
        schedule: Schedule,
        steps: Sequence[int] = (2, 1, 0),
        guess: str = "raw",
        step_kind: str = "ddpm",
        discrete_dims: Sequence[int] = (),
        clip_factor: float | None = None,
    ) -> None:
        if guess not in GUESS_MODES:
            raise ValueError(f"guess must be one of {GUESS_MODES}, got {guess!r}")
        if step_kind not in STEP_KINDS:
            raise ValueError(f"unknown step kind {step_kind!r}; expected one of {STEP_KINDS}")
        if clip_factor is not None and not (math.isfinite(clip_factor) and clip_factor > 0):
            raise ValueError(f"clip_factor must be a positive number, got {clip_factor!r}")
        n_train = num_train_timesteps(schedule)
        self.steps = parse_steps(steps, n_train)
        self.guess_mode = guess
        self.step_kind = step_kind
        self.scheduler = self._scheduler(schedule, step_kind, n_train)
        self.step = step_fn(self.scheduler)
        self.discrete_dims = tuple(int(d) for d in discrete_dims)
        self.clip_factor = clip_factor

    def _scheduler(self, schedule: Schedule, kind: str, n_train: int) -> DDPMScheduler | DDIMScheduler:
        if kind == "ddpm":
            s = ddpm_scheduler(schedule)
            s.set_timesteps(timesteps=self.steps)
            return s
        strides = {a - b for a, b in zip(self.steps, self.steps[1:])} or {1}
        if len(strides) != 1 or n_train % next(iter(strides)):
            raise ValueError(f"DDIM warm steps need a uniform stride dividing {n_train}, got {self.steps}")
        s = ddim_scheduler(schedule)
        s.set_timesteps(n_train // next(iter(strides)))
        s.timesteps = torch.tensor(self.steps, dtype=torch.long)
        return s

    @property
    def nfe(self) -> int:
        return len(self.steps)

    def guess(self, prev: torch.Tensor, n_executed: int | torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """The sample at K' built from the previous chunk: shift, discrete clip, optional re-noise."""
        g = shift_chunk(prev, n_executed)
        if self.clip_factor is not None:
            g = clip_guess(g, self.discrete_dims, self.clip_factor)
        if self.guess_mode == "renoise" and self.steps[0] > 0:
            z = torch.randn(g.shape, generator=generator, dtype=g.dtype, device=g.device)
            g = self.scheduler.add_noise(g, z, torch.tensor([self.steps[0]], device=g.device))
        return g

    def denoise(self, eps: EpsFn, x: torch.Tensor, cond: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """The reverse steps over `steps` from sample `x`."""
        for t in self.scheduler.timesteps:
            x = self.step(eps(x, t, cond), t, x, generator)
        return x

    @torch.no_grad()
    def __call__(
        self,
        eps: EpsFn,
        prev: torch.Tensor,
        n_executed: int | torch.Tensor,
        cond: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """The next normalised chunk from the previous one, `n_executed` of whose actions ran since."""
        return self.denoise(eps, self.guess(prev, n_executed, generator), cond, generator)
