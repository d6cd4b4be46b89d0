"""The contraction question for a flow policy's ODE step (rtidp.sampling.flow), measured as DP's is.

The Euler step from t to t' = t - h is x' = x + (t' - t) v(x, t). With the ideal velocity v = (x - x0_hat(x, t)) / t
(pi0's path: x_t = t eps + (1 - t) x0), x' = (t'/t) x + (1 - t'/t) x0_hat, so its Jacobian is (t'/t) I + (1 - t'/t)
J_x0hat: near the data J_x0hat ~ P (the projection onto the data's tangent space), errors across the data shrink by
t'/t per step (to 0 at the last step, t' = 0) and errors along it stay: as for DDPM (rtidp.theory.contraction), RTI-flow
repairs off-data error of its guess and keeps its choice among valid chunks. The spectral norm of the step map, by
rtidp.theory.lipschitz's power iteration at path samples x_t of dataset chunks, says how far that holds for a trained
network: ~1 is the ideal (the along-data directions), > 1 an expanding step.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from rtidp.model.policy import DiffusionPolicy
from rtidp.sampling.flow import check_solver, integrate, interpolate, parse_flow_steps
from rtidp.theory.lipschitz import LipschitzEstimate, jacobian_norms


@torch.no_grad()
def estimate_flow_steps(policy: DiffusionPolicy, obs: torch.Tensor, action: torch.Tensor, steps: Sequence[int],
                        solver: str = "euler", n_iter: int = 10,
                        generator: torch.Generator | None = None) -> LipschitzEstimate:
    """Per step of the grid list `steps` (e.g. RTI-flow's [30, 15, 7, 3, 0]; grid times k / N): the spectral norm of
    the velocity network's Jacobian (in the estimate's eps fields) and of the solver step map from k to the next (its
    map fields), at x_t on the path of raw windows obs (B, T, O), action (B, T, A), max and mean over the windows."""
    policy.eval()
    n_grid = policy.cfg.noise.num_train_timesteps
    ks = parse_flow_steps(steps, n_grid)
    check_solver(solver)
    cond = policy.window_cond(obs)
    x0 = policy.to_model_space(action)
    vel_max, vel_mean, map_max, map_mean = [], [], [], []
    for k, k_next in zip(ks, ks[1:]):
        t, t_next = k / n_grid, k_next / n_grid
        xt = interpolate(x0, torch.randn(x0.shape, generator=generator, dtype=x0.dtype), t)

        def vel(s: torch.Tensor, t: float = t) -> torch.Tensor:
            return policy.eps(s, torch.full((s.shape[0],), n_grid * t, dtype=torch.float32), cond)

        def step(s: torch.Tensor, t: float = t, t_next: float = t_next) -> torch.Tensor:
            return integrate(policy.eps, s, cond, (t, t_next), solver, n_grid)

        for fn, mx, mean in ((vel, vel_max, vel_mean), (step, map_max, map_mean)):
            s = jacobian_norms(fn, xt, n_iter, generator)
            mx.append(float(s.max()))
            mean.append(float(s.mean()))
    arrays = (np.array(v) for v in (vel_max, vel_mean, map_max, map_mean))
    return LipschitzEstimate(ks[:-1], *arrays)
