"""The DDPM/DDIM schedulers a noise schedule stands for (diffusers' implementations).

A schedule is either our NoiseConfig or a diffusers scheduler object a user already holds (e.g. a
diffusion_policy or LeRobot policy's `noise_scheduler`); both give the same betas to every sampler.
"""

from __future__ import annotations

from typing import Any, Union

from diffusers import DDIMScheduler, DDPMScheduler

from rtidp.config import NoiseConfig

Schedule = Union[NoiseConfig, DDPMScheduler, DDIMScheduler]


def num_train_timesteps(schedule: Schedule) -> int:
    return noise_config(schedule).num_train_timesteps


def noise_config(schedule: Schedule) -> NoiseConfig:
    """The NoiseConfig of a diffusers scheduler (for storing it in an rtidp checkpoint)."""
    if isinstance(schedule, NoiseConfig):
        return schedule
    if not isinstance(schedule, (DDPMScheduler, DDIMScheduler)):
        raise TypeError(f"expected a NoiseConfig or a diffusers DDPMScheduler / DDIMScheduler, got {type(schedule).__name__} "
                        "(other schedulers' steps are not what RTI's warm start assumes)")
    c = dict(schedule.config)
    if c.get("trained_betas") is not None:
        raise ValueError("schedulers with explicit trained_betas are not supported; use a named beta_schedule")
    if c.get("thresholding"):
        raise ValueError("schedulers with dynamic thresholding are not supported")
    return NoiseConfig(
        num_train_timesteps=int(c["num_train_timesteps"]),
        beta_start=float(c["beta_start"]),
        beta_end=float(c["beta_end"]),
        beta_schedule=str(c["beta_schedule"]),
        variance_type=str(c.get("variance_type", "fixed_small")),
        clip_sample=bool(c.get("clip_sample", True)),
        clip_sample_range=float(c.get("clip_sample_range", 1.0)),
        prediction_type=str(c.get("prediction_type", "epsilon")),
        num_inference_steps=getattr(schedule, "num_inference_steps", None),
    )


def _betas_kwargs(c: NoiseConfig) -> dict[str, Any]:
    """The constructor arguments DDPM and DDIM share."""
    return {"num_train_timesteps": c.num_train_timesteps, "beta_start": c.beta_start, "beta_end": c.beta_end,
            "beta_schedule": c.beta_schedule, "clip_sample": c.clip_sample, "clip_sample_range": c.clip_sample_range,
            "prediction_type": c.prediction_type}


def ddpm_scheduler(schedule: Schedule) -> DDPMScheduler:
    """A fresh DDPMScheduler over the schedule's betas."""
    c = noise_config(schedule)
    return DDPMScheduler(**_betas_kwargs(c), variance_type=c.variance_type)


def ddim_scheduler(schedule: Schedule) -> DDIMScheduler:
    """DDIM over the same betas: a copy of a user's own DDIMScheduler, else 'leading' spacing and alpha_0 = 1
    as Diffusion Policy's DDIM configs."""
    if isinstance(schedule, DDIMScheduler):
        return DDIMScheduler.from_config(schedule.config)
    return DDIMScheduler(**_betas_kwargs(noise_config(schedule)), set_alpha_to_one=True, steps_offset=0)
