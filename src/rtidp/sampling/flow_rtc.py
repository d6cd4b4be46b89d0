"""Real-Time Chunking (RTC; Black, Galliker, Levine 2025) on a flow policy, the setting it was written for: Euler
steps from fresh noise whose overlap with the previous chunk is inpainted by PiGDM-style guidance.

RTC's algorithm in its own time (tau = 0 noise, 1 data; its velocity points to the data): the clean estimate
f(A) = A + (1 - tau) v(A), the weighted error e = W (Y - f(A)), g = e^T df/dA, and the step
A <- A + (1/n) [v(A) + min(beta, (1 - tau) / (tau r^2)) g] with r^2 = (1 - tau)^2 / (tau^2 + (1 - tau)^2). In pi0's
variables here (rtidp.sampling.flow: t = 1 - tau, v = noise - x0 = -RTC's) the clean estimate is x - t v, the weight
min(beta, t / ((1 - t) r^2)) with r^2 = t^2 / (t^2 + (1 - t)^2), and the step x + (t' - t) v + (t - t') w g. The target
Y is the previous chunk shifted by the actions executed since, the soft mask RTC's exp schedule
(rtidp.sampling.rtc.prefix_weights: 1 on the observed steps and the `delay` frozen actions, decaying to 0 where the
shifted chunk's own content ends). The network's gradient is needed (from_policy runs it eager).
"""

from __future__ import annotations

import torch

from rtidp.sampling.base import EpsFn
from rtidp.sampling.flow import FlowSampler
from rtidp.sampling.rtc import PrefixGuidance


class FlowRealTimeChunking(PrefixGuidance):
    """RTC-flow behind the warm sampler's interface (an episode's first prediction: plain Euler over the same steps).
    guidance: beta, the weight clip (0: plain Euler; inf: no clip); delay: the frozen actions of the previous plan;
    action_start: the chunk index of the first executed action."""

    needs_grad = True

    def __init__(self, n_grid: int, num_steps: int, guidance: float = 5.0, delay: int = 0, action_start: int = 0) -> None:
        self.cold = FlowSampler(n_grid, num_steps, "euler")
        self.guidance, self.delay, self.action_start = float(guidance), int(delay), int(action_start)


    def guided_step(self, eps: EpsFn, x: torch.Tensor, t: float, t_next: float, cond: torch.Tensor, y: torch.Tensor,
                    w: torch.Tensor) -> torch.Tensor:
        """One Euler step from t to t_next with RTC's guidance toward y on the weights w (B, T, 1)."""
        level = torch.full((x.shape[0],), self.cold.n_grid * t, dtype=torch.float32, device=x.device)
        with torch.inference_mode(False), torch.enable_grad():  # callers may hold inference tensors (bench)
            xg = x.clone().requires_grad_(True)
            v = eps(xg, level, cond.clone())
            if not v.requires_grad:
                raise ValueError("RTC's guidance needs the network's gradient; this network gives none (run it eager)")
            x0 = xg - t * v
            (g,) = torch.autograd.grad(x0, xg, (y.clone() - x0.detach()) * w.clone())
        r2 = t * t / (t * t + (1 - t) ** 2)
        weight = self.guidance if t >= 1 else min(self.guidance, t / ((1 - t) * r2))
        return x + (t_next - t) * v.detach() + (t - t_next) * weight * g

    @torch.no_grad()
    def run(self, eps: EpsFn, prev: torch.Tensor, n_executed: int | torch.Tensor, cond: torch.Tensor,
            generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The next chunks from fresh noise, guided toward the previous ones shifted by `n_executed`; (chunks, NFE)."""
        y, w, x = self.start(prev, n_executed, generator)
        times = self.cold.times
        for t, t_next in zip(times, times[1:]):
            x = self.guided_step(eps, x, t, t_next, cond, y, w)
        return x, torch.full((prev.shape[0],), float(self.nfe))
