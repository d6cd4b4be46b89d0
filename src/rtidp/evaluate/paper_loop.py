"""The RTI prediction as the paper's code runs it, for timing side by side with rtidp's.

The official RTI-DP policy (a diffusion_policy low-dim policy class) predicts with eager PyTorch: normalise the
observation, build zero conditioning data and an all-false mask, draw a noise tensor it does not use, shift the
previous chunk (repeating the last action), then per timestep apply the (empty) mask, call the network and
diffusers' `DDPMScheduler.step`; re-apply the mask, keep a copy of the chunk as the next guess, unnormalise and
slice the executed actions. This class does the same work on an rtidp policy (global-cond, raw guess), so a
timing of it is a timing of that method on the same weights; its chunks equal rtidp's raw RTI chunks for the
same noise (tested), which is what makes the comparison fair.
"""

from __future__ import annotations

from typing import Sequence

import torch

from rtidp.model.policy import DiffusionPolicy
from rtidp.sampling.full import FullSampler
from rtidp.sampling.noise import ddpm_scheduler


class PaperRTILoop:
    """predict(obs window (B, To, O)) -> executed actions; the first call of an episode is a full DDPM denoise."""

    def __init__(self, policy: DiffusionPolicy, steps: Sequence[int] = (2, 1, 0), n_action_steps: int = 1) -> None:
        if policy.inpaint:
            raise ValueError("the paper-loop timing covers global-cond policies")
        if policy.kind.output != "eps":
            raise ValueError(f"the paper-loop timing runs DP's DDPM steps; a {policy.kind.name} policy's network predicts a "
                             "velocity (leave paper-loop out of --backends)")
        self.policy = policy
        self.steps = torch.tensor(list(steps))
        self.scheduler = ddpm_scheduler(policy.cfg.noise)
        self.scheduler.set_timesteps(policy.cfg.noise.num_train_timesteps)
        self.n_action_steps = n_action_steps
        self.guess: torch.Tensor | None = None

    def reset(self) -> None:
        self.guess = None

    @torch.no_grad()
    def predict(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        p = self.policy
        cond = p.global_cond(obs)
        B, T, A = obs.shape[0], p.horizon, p.sample_dim
        cond_data = torch.zeros((B, T, A), dtype=cond.dtype)
        cond_mask = torch.zeros_like(cond_data, dtype=torch.bool)
        if self.guess is None:
            x = FullSampler(p.cfg.noise).sample(p.eps, cond, (B, T, A), generator)
        else:
            torch.randn((B, T - 1, A), dtype=cond.dtype, generator=generator)  # drawn and unused, as the paper's code
            x = torch.cat([self.guess[:, 1:, :], self.guess[:, -1, :].unsqueeze(1)], dim=1)
            for t in self.steps:
                x[cond_mask] = cond_data[cond_mask]
                out = p.model(x, t, cond)
                x = self.scheduler.step(out, t, x, generator=generator).prev_sample
        x[cond_mask] = cond_data[cond_mask]
        self.guess = x.clone().detach()
        actions = p.from_model_space(x)
        start = p.action_start
        return actions[:, start : start + self.n_action_steps]
