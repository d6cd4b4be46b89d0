"""Cold-start sampling: the full DDPM reverse process, or DDIM with fewer steps."""

from __future__ import annotations

import torch
from diffusers import DDPMScheduler

from rtidp.sampling.base import EpsFn, between_steps
from rtidp.sampling.ddpm_step import DDPMStep
from rtidp.validate import is_int
from rtidp.sampling.noise import Schedule, ddim_scheduler, ddpm_scheduler, noise_config, num_train_timesteps

KINDS = ("ddpm", "ddim")


class FullSampler:
    """Denoise pure Gaussian noise over `num_inference_steps` steps of DDPM or DDIM (default: the schedule's
    own `num_inference_steps`, else all train steps).

    schedule: a NoiseConfig or a diffusers scheduler object (only its betas and settings are used).
    """

    def __init__(self, schedule: Schedule, kind: str = "ddpm", num_inference_steps: int | None = None) -> None:
        if kind not in KINDS:
            raise ValueError(f"unknown sampler kind {kind!r}; expected 'ddpm' or 'ddim'")
        n_train = num_train_timesteps(schedule)
        own = noise_config(schedule).num_inference_steps
        k = num_inference_steps if num_inference_steps is not None else own or n_train
        if not is_int(k) or not 1 <= k <= n_train:
            raise ValueError(f"num_inference_steps must be an integer in [1, {n_train}], got {num_inference_steps!r}")
        self.kind = kind
        self.scheduler = ddpm_scheduler(schedule) if kind == "ddpm" else ddim_scheduler(schedule)
        self.scheduler.set_timesteps(k)
        self.step = step_fn(self.scheduler)
        self.num_inference_steps = k
        self.name = f"{kind}-{k}"

    @property
    def nfe(self) -> int:
        return self.num_inference_steps

    @torch.no_grad()
    def sample(
        self,
        eps: EpsFn,
        global_cond: torch.Tensor,
        shape: tuple[int, int, int],
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """A (B, T, A) chunk denoised from fresh noise drawn with `generator`."""
        x = torch.randn(shape, generator=generator, dtype=global_cond.dtype, device=global_cond.device)
        return self.denoise(eps, x, global_cond, self.scheduler.timesteps, generator)

    def denoise(
        self,
        eps: EpsFn,
        x: torch.Tensor,
        global_cond: torch.Tensor,
        timesteps: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Run the scheduler's reverse step over `timesteps` starting from sample `x` (a pause point after each)."""
        for t in timesteps:
            x = self.step(eps(x, t, global_cond), t, x, generator)
            between_steps()
        return x


def step_fn(scheduler):  # type: ignore[no-untyped-def]
    """(eps_out, t, x, generator) -> previous sample: the cached DDPM step, or DDIM's own (eta = 0)."""
    if isinstance(scheduler, DDPMScheduler):
        return DDPMStep(scheduler)
    return lambda e, t, x, g: scheduler.step(e, t, x, generator=g).prev_sample
