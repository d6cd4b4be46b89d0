"""What every sampler calls (the network, EpsFn) and what the controller calls on a sampler (Sampler, WarmSampler)."""

from __future__ import annotations

import threading
from contextlib import contextmanager
from typing import Callable, Iterator, Protocol, runtime_checkable

import torch


class EpsFn(Protocol):
    """The network: eps(sample (B, T, A), timestep, global_cond (B, C), *extra) -> output (B, T, A).

    timestep: a scalar long tensor (DP), a (B,) tensor, or (B, T) levels per position (SDP); extra: a Consistency
    Policy's stop time (B,). Its output is the predicted noise (DP, SDP) or the student's F (CP)."""

    def __call__(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor,
                 *extra: torch.Tensor) -> torch.Tensor: ...


def checked_eps(eps: EpsFn) -> EpsFn:
    """A caller's own network, each output checked to be a tensor of the sample's shape (a ValueError naming both
    instead of a shape error deep inside a sampler)."""

    def call(sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor, *extra: torch.Tensor) -> torch.Tensor:
        out = eps(sample, timestep, global_cond, *extra)
        if not isinstance(out, torch.Tensor) or out.shape != sample.shape:
            got = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            raise ValueError(f"eps returned {got}; it must return a tensor of the sample's shape {tuple(sample.shape)}")
        return out

    return call


@runtime_checkable
class Sampler(Protocol):
    """A cold sampler: a whole chunk from fresh noise (an episode's first prediction, or every one)."""

    @property
    def nfe(self) -> int:
        """Network evaluations per sample."""
        ...

    def sample(self, eps: EpsFn, global_cond: torch.Tensor, shape: tuple[int, int, int],
               generator: torch.Generator | None = None) -> torch.Tensor: ...


@runtime_checkable
class WarmSampler(Protocol):
    """A warm sampler: the next chunks from the previous ones, `n_executed` (B,) of whose actions ran since."""

    def run(self, eps: EpsFn, prev: torch.Tensor, n_executed: int | torch.Tensor, cond: torch.Tensor,
            generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(next chunks (B, T, A), network evaluations of each row (B,))."""
        ...


_hooks = threading.local()


def between_steps() -> None:
    """A pause point: long samplers call it after each denoising step. It runs the hook this thread installed with
    `pausing` (a server runs its robots' queued short predictions there, so an episode start delays them by one
    step, not a whole denoise), else nothing. The hook is off while it runs, so its own predictions do not recurse."""
    hook = getattr(_hooks, "hook", None)
    if hook is not None:
        _hooks.hook = None
        try:
            hook()
        finally:
            _hooks.hook = hook


@contextmanager
def pausing(hook: Callable[[], None]) -> Iterator[None]:
    """Within the block, this thread's `between_steps` calls run `hook`."""
    before = getattr(_hooks, "hook", None)
    _hooks.hook = hook
    try:
        yield
    finally:
        _hooks.hook = before
