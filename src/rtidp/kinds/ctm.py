"""Consistency Policy's distillation objective (CTM, as Prasad et al.'s code trains it), on the teacher's DDPM grid.

Per sample: a level t of the student's grid (every `grid_stride`-th teacher level from N-1 down, then CLEAN), a stop
level s <= t on it (CLEAN included) and u the next grid level below t (or t with probability 1 / (number of grid
steps from t to s + 1), CP's `randint(t, s + 1)` clamped to one solver step); x_t from the data, x_u by one step of the
teacher's probability-flow ODE (DDIM = Euler, or Heun as CP); the student's G(x_t, t, s) is pulled towards its own stop-gradient G(x_u, u, s), both mapped to
CLEAN by the stop-gradient student (CP's target network has EMA decay 0: the online weights, no gradient), under the
pseudo-Huber metric. Plus the denoising loss at stop CLEAN, weight `dsm_weight`: the clean estimate's MSE with CP's
"karras" weight (sigma^2 + sigma_data^2) / (sigma sigma_data)^2, i.e. the MSE of F against its target.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch.func import functional_call

from rtidp.sampling.consistency import CLEAN, SIGMA_DATA, Levels, ctm_g, student_grid, student_x0


if TYPE_CHECKING:
    from rtidp.model.policy import DiffusionPolicy


def pseudo_huber(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """sqrt(|a - b|^2 + c^2) - c per sample with c = 0.00054 sqrt(d) (iCT's metric; CP's `delta=-1`), batch mean."""
    d = a[0].numel()
    c = 0.00054 * math.sqrt(d)
    return (((a - b) ** 2).flatten(1).sum(1) + c * c).sqrt().sub(c).mean()


class CTMObjective:
    """Callable (obs, action, generator) -> loss of the student `policy` against the frozen `teacher` (a DP)."""

    def __init__(self, policy: "DiffusionPolicy", teacher: "DiffusionPolicy") -> None:
        if policy.method != "cp" or teacher.method != "dp":
            raise ValueError(f"CTM distils a DP teacher into a CP student, got {teacher.method} -> {policy.method}")
        if policy.cfg.vision.encoder or teacher.cfg.vision.encoder:
            raise ValueError("Consistency Policy distillation is built for low-dimensional policies only")
        if teacher.cfg.noise != policy.cfg.noise or teacher.horizon != policy.horizon:
            raise ValueError("the student must share the teacher's noise schedule and horizon")
        for name in ("obs_normalizer", "action_normalizer"):
            a, b = getattr(policy, name), getattr(teacher, name)
            if not (torch.equal(a.scale, b.scale) and torch.equal(a.offset, b.offset)):
                raise ValueError(f"the student's {name} differs from the teacher's (they must share the data space)")
        self.policy, self.teacher = policy, teacher.eval().requires_grad_(False)
        self.levels = Levels(policy.cfg.noise)
        section = policy.cfg.section
        self.solver = section.solver
        self.grid = student_grid(self.levels.n_train, section.grid_stride)
        self.dsm_weight = float(section.dsm_weight)

    def frozen_student(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """The student network's output F with its weights detached (gradients reach the input only)."""
        params = {k: v.detach() for k, v in self.policy.model.named_parameters()}
        return functional_call(self.policy.model, params, (x, t, cond, s))

    def teacher_x0(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.levels.clean_estimate(x, self.teacher.model(x, k, cond), k, clip=True)

    @torch.no_grad()
    def teacher_step(self, x: torch.Tensor, t: torch.Tensor, u: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """One solver step of the teacher's ODE from level t to level u (<= t; u = t: no step)."""
        eps = self.teacher.model(x, t, cond)
        x0 = self.levels.clean_estimate(x, eps, t, clip=True)
        if self.solver == "euler":  # DDIM (Euler in the variance-exploding variable), as the teacher's DDIM sampler steps
            return torch.where((u < t).reshape(-1, 1, 1), self.levels.ddim_step(x, eps, t, u), x)
        euler = self.levels.jump(x, x0, t, u)
        lv = self.levels
        at, au = lv.abar(t, x), lv.abar(u, x)
        sig_t, sig_u = ((1 - at) / at).sqrt(), ((1 - au) / au).sqrt()
        y, y_e = x / at.sqrt(), euler / au.sqrt()
        d1 = (y - x0) / sig_t
        heun_ok = (u >= 0) & (u < t)
        k2 = torch.where(heun_ok, u, torch.zeros_like(u))
        d2 = (y_e - self.teacher_x0(y_e * lv.abar(k2, x).sqrt(), k2, cond)) / sig_u.clamp(min=1e-12)
        y_h = y + (sig_u - sig_t) * (d1 + d2) / 2
        out = torch.where(heun_ok.reshape(-1, 1, 1), y_h * au.sqrt(), euler)
        return torch.where((u < t).reshape(-1, 1, 1), out, x)

    def __call__(self, obs: torch.Tensor, action: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        p = self.policy
        x_data = p.to_model_space(action)
        cond = p.window_cond(obs)
        B, N = x_data.shape[0], self.levels.n_train
        grid, n = self.grid, len(self.grid)  # descending levels, CLEAN last
        i_t = torch.randint(0, n - 1, (B,), generator=generator)
        i_s = i_t + (torch.rand(B, generator=generator) * (n - i_t).float()).floor().long()  # uniform in t..CLEAN
        stay = torch.rand(B, generator=generator) < 1.0 / (i_s - i_t + 1).float()
        t, s, u = grid[i_t], grid[i_s], grid[torch.where(stay, i_t, i_t + 1)]
        x_t = self.levels.add_noise(x_data, torch.randn(x_data.shape, generator=generator), t)
        x_u = self.teacher_step(x_t, t, u, cond)
        clean = torch.full_like(s, CLEAN)
        pred = ctm_g(p.eps, self.levels, x_t, t, s, cond)
        with torch.no_grad():
            target = ctm_g(self.frozen_student, self.levels, x_u, u, s, cond)
            target0 = ctm_g(self.frozen_student, self.levels, target, s, clean, cond)
        pred0 = ctm_g(self.frozen_student, self.levels, pred, s, clean, cond)
        loss = pseudo_huber(pred0, target0)
        if self.dsm_weight:
            k = torch.randint(0, N, (B,), generator=generator)
            x_k = self.levels.add_noise(x_data, torch.randn(x_data.shape, generator=generator), k)
            sigma = self.levels.sigma(k, x_data)
            weight = (sigma**2 + SIGMA_DATA**2) / (sigma * SIGMA_DATA) ** 2
            loss = loss + self.dsm_weight * (weight * (student_x0(p.eps, self.levels, x_k, k, clean, cond) - x_data) ** 2).mean()
        return loss
