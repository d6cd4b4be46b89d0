"""Local Lipschitz constants of a policy's noise network and of its reverse steps, by power iteration.

L_k (the constant the bound of rtidp.theory.contraction needs) is estimated as the spectral norm of
d eps / d A (the chunk flattened to T*A numbers) at forward-diffused dataset chunks A_k ~ q(A_k | A_0),
conditioned on the chunks' own observations. The maximum over samples is a lower estimate of a global
Lipschitz constant (the supremum over all inputs), not a certificate. The same power iteration on the
Jacobian of the whole scheduler step x_k -> x_{k-1} (clipping included, noise fixed) gives the local
map factor m_k, the tighter per-step factor that can fall below 1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch

from rtidp.model.policy import DiffusionPolicy
from rtidp.sampling.full import FullSampler

BatchMap = Callable[[torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class LipschitzEstimate:
    """Per-timestep spectral norms, max and mean over the sampled chunks."""

    timesteps: list[int]
    eps_max: np.ndarray  # L_k: ||d eps / d A||_2
    eps_mean: np.ndarray
    map_max: np.ndarray  # m_k: ||d x_{k-1} / d x_k||_2 of the scheduler step
    map_mean: np.ndarray


def _norms(x: torch.Tensor) -> torch.Tensor:
    return x.flatten(1).norm(dim=1)


def _unit(x: torch.Tensor) -> torch.Tensor:
    return x / _norms(x).clamp_min(1e-30).view(-1, *([1] * (x.ndim - 1)))


def jacobian_norms(
    f: BatchMap, x: torch.Tensor, n_iter: int = 10, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Spectral norm of each sample's Jacobian of the batched map `f` at `x`, shape (B,).

    `f` must treat batch rows independently (the U-Net does: GroupNorm and FiLM act per sample), so its
    Jacobian is block diagonal and one batched power iteration on J^T J (a jvp and a vjp per iteration)
    runs all B blocks at once. The estimate |J v| with unit v approaches the norm from below.
    """
    if n_iter < 1:
        raise ValueError(f"n_iter must be >= 1, got {n_iter}")
    _, vjp_fn = torch.func.vjp(f, x)
    v = _unit(torch.randn(x.shape, generator=generator, dtype=x.dtype))
    sigma = torch.zeros(x.shape[0], dtype=x.dtype)
    for _ in range(n_iter):
        jv = torch.func.jvp(f, (x,), (v,))[1]
        sigma = _norms(jv)
        v = _unit(vjp_fn(jv)[0])
    return sigma


@torch.no_grad()
def estimate_lipschitz(
    policy: DiffusionPolicy,
    obs: torch.Tensor,
    action: torch.Tensor,
    timesteps: Sequence[int],
    n_iter: int = 10,
    generator: torch.Generator | None = None,
) -> LipschitzEstimate:
    """L_k and m_k at `timesteps`, sampled at A_k ~ q(A_k | A_0) for raw windows obs (B, T, O), action (B, T, A).

    torch.func transforms differentiate through the outer no_grad, which only stops a graph over the weights.
    """
    policy.eval()
    scheduler = FullSampler(policy.cfg.noise).scheduler
    cond = policy.window_cond(obs)
    a0 = policy.action_normalizer.normalize(action)
    eps_max, eps_mean, map_max, map_mean = [], [], [], []
    for k in timesteps:
        t = torch.tensor(int(k))
        xk = scheduler.add_noise(a0, torch.randn(a0.shape, generator=generator, dtype=a0.dtype), t.reshape(1))

        def eps(s: torch.Tensor, t: torch.Tensor = t) -> torch.Tensor:
            return policy.eps(s, t, cond)

        def step(s: torch.Tensor, t: torch.Tensor = t) -> torch.Tensor:
            fixed = torch.Generator().manual_seed(0)  # the same noise on every call: it drops out of the Jacobian
            return scheduler.step(eps(s), t, s, generator=fixed).prev_sample

        for fn, mx, mean in ((eps, eps_max, eps_mean), (step, map_max, map_mean)):
            s = jacobian_norms(fn, xk, n_iter, generator)
            mx.append(float(s.max()))
            mean.append(float(s.mean()))
    arrays = (np.array(v) for v in (eps_max, eps_mean, map_max, map_mean))
    return LipschitzEstimate([int(k) for k in timesteps], *arrays)
