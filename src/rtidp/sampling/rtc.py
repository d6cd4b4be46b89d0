"""Real-Time Chunking (RTC; Black, Galliker, Levine 2025) on a DDIM epsilon policy: the next chunk is sampled from
fresh noise while its overlap with the previous chunk is inpainted by PiGDM-style guidance.

The facts follow the authors' code (github.com/Physical-Intelligence/real-time-chunking-kinetix, `realtime_action`,
`get_prefix_weights`), written there for a flow policy; here the same guidance in DDIM's variables. The target is the
previous chunk shifted by the actions executed since. Soft mask weights over the chunk (exp schedule): 1 on the frozen
prefix, the positions before `start` (the observed steps and the `delay` actions the previous plan executes while this
one computes); decaying from there to 0 at `end` = horizon - executed (where the shifted chunk's own content ends);
0 after. Each step: the clean estimate x0 = (x - sqrt(1 - abar) eps) / sqrt(abar) and its vector-Jacobian product g
with the weighted error W (y - x0); the guided estimate x0 + sqrt(1 - abar) w g, w = min(guidance, 1 / sqrt(abar
(1 - abar))), and DDIM's step from it. In the flow variable t = sqrt(abar) / (sqrt(abar) + sqrt(1 - abar)) this is
RTC's velocity correction min(beta, (1 - t) / (t r_t^2)) with r_t^2 = (1 - t)^2 / (t^2 + (1 - t)^2) = 1 - abar,
beta = 5 its default clip. The network's gradient is needed (eager or traced networks; not an onnx one).
"""

from __future__ import annotations

import math
from typing import Any

import torch

from rtidp.sampling.base import EpsFn
from rtidp.sampling.full import FullSampler
from rtidp.sampling.noise import Schedule
from rtidp.sampling.rti import shift_chunk

SAMPLER = "rtc"  # the SamplerSpec kind of this sampler
MAX_GUIDANCE = 5.0  # RTC's max_guidance_weight (beta)


def prefix_weights(start: torch.Tensor | int, end: torch.Tensor | int, total: int) -> torch.Tensor:
    """RTC's exp-schedule mask over `total` positions: 1 before `start`, decaying to 0 at `end`, 0 from `end` on
    (`start` is pushed down to `end` where it is larger). start/end: ints, or (B,) tensors for (B, total) weights."""
    s, e = torch.as_tensor(start), torch.as_tensor(end)
    s = torch.minimum(s, e).to(torch.float32)[..., None]
    e = e.to(torch.float32)[..., None]
    i = torch.arange(total, dtype=torch.float32)
    w = ((s - 1 - i) / (e - s + 1) + 1).clamp(0.0, 1.0)
    w = w * torch.expm1(w) / (math.e - 1)
    return torch.where(i >= e, 0.0, w)


class PrefixGuidance:
    """What RTC on DDIM and on flow share: a cold sampler `cold` (its NFE is a prediction's), the frozen prefix
    (`action_start` + `delay`) and the soft mask over the shifted previous chunk."""

    cold: Any
    delay: int
    action_start: int

    @property
    def nfe(self) -> int:
        """Network forwards per prediction (each guided step also runs one backward pass through the network)."""
        return self.cold.nfe

    def weights(self, horizon: int, n_executed: int | torch.Tensor, batch: int) -> torch.Tensor:
        """(B, T) mask weights of the shifted previous chunk."""
        n = torch.as_tensor(n_executed).long().expand(batch)
        return prefix_weights(torch.full((batch,), self.action_start + self.delay), horizon - n, horizon)

    def start(self, prev: torch.Tensor, n_executed: int | torch.Tensor,
              generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """A guided prediction's inputs: the target (the previous chunks shifted by `n_executed`), its (B, T, 1) mask
        weights and the fresh noise it starts from."""
        B, T, _ = prev.shape
        w = self.weights(T, n_executed, B).to(prev.device, prev.dtype)[..., None]
        x = torch.randn(prev.shape, generator=generator, dtype=prev.dtype, device=prev.device)
        return shift_chunk(prev, n_executed), w, x


class RealTimeChunking(PrefixGuidance):
    """RTC behind the warm sampler's interface (an episode's first prediction is plain DDIM over the same steps).

    num_inference_steps: DDIM steps (None: the policy's own, else all train steps); guidance: the weight clip beta
    (inf: the plain PiGDM weight); delay: actions of the previous plan executed while a prediction computes (frozen);
    action_start: the chunk index of the first executed action (To - 1 for DP). `needs_grad`: RTIController.from_policy
    runs it on the eager network whatever the backend (compiled ones give no gradient)."""

    needs_grad = True

    def __init__(self, schedule: Schedule, num_inference_steps: int | None = None, guidance: float = MAX_GUIDANCE,
                 delay: int = 0, action_start: int = 0) -> None:
        self.cold = FullSampler(schedule, "ddim", num_inference_steps)
        self.scheduler = self.cold.scheduler
        self.guidance = float(guidance)
        self.delay, self.action_start = int(delay), int(action_start)


    def guided_step(self, eps: EpsFn, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, y: torch.Tensor,
                    w: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        """One DDIM step from x at t with the clean estimate pulled toward y on the weights w (B, T, 1)."""
        ab = self.scheduler.alphas_cumprod[int(t)].to(x.dtype)
        with torch.inference_mode(False), torch.enable_grad():  # callers may hold inference tensors (bench)
            xg = x.clone().requires_grad_(True)
            e = eps(xg, t, cond.clone())
            if not e.requires_grad:
                raise ValueError("RTC's guidance needs the network's gradient; this network gives none (run it on "
                                 "the eager or a jit backend, not onnx)")
            x0 = (xg - (1 - ab).sqrt() * e) / ab.sqrt()
            (g,) = torch.autograd.grad(x0, xg, (y.clone() - x0.detach()) * w.clone())
        weight = min(self.guidance, float(1.0 / (ab * (1 - ab)).sqrt()))
        x0 = x0.detach() + (1 - ab).sqrt() * weight * g
        e_guided = (x - ab.sqrt() * x0) / (1 - ab).sqrt()
        return self.scheduler.step(e_guided, t, x, generator=generator).prev_sample

    @torch.no_grad()
    def run(self, eps: EpsFn, prev: torch.Tensor, n_executed: int | torch.Tensor, cond: torch.Tensor,
            generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The next chunks from fresh noise, guided toward the previous ones shifted by `n_executed`; (chunks, NFE)."""
        y, w, x = self.start(prev, n_executed, generator)
        for t in self.scheduler.timesteps:
            x = self.guided_step(eps, x, t, cond, y, w, generator)
        return x, torch.full((prev.shape[0],), float(self.nfe))
