"""How strongly a warm start reacts to the observation, relative to a full denoise.

For pairs of unrelated observation histories (a, b) from the demonstrations: the previous chunk is a full
DDPM denoise for a; the full denoise itself moves by |full(b) - full(a)| between the two observations
(same noise), a warm start from that previous chunk by |warm(b) - warm(a)| (same noise). Their ratio is
how much of the observation's effect the warm start lets through: near 0, the prediction replays the
previous plan whatever it sees (an open loop in disguise); near 1, it reacts as a full denoise does.
Norms are over the whole normalised chunk (T x A), averaged over the pairs.
"""

from __future__ import annotations

from typing import Any

import torch

from rtidp.sampling.factory import SamplerSpec, make_warm
from rtidp.sampling.full import FullSampler


@torch.no_grad()
def observation_sensitivity(policy: Any, spec: SamplerSpec, n_pairs: int = 32, seed: int = 0,
                            obs: torch.Tensor | None = None, n_executed: int = 1) -> dict[str, float]:
    """{"full": mean |full(b) - full(a)|, "warm": mean |warm(b) - warm(a)|, "ratio": warm / full, "nfe": mean}.

    n_executed: actions run since the previous chunk (the warm start's shift): 1 closed loop, 8 for a chunk of 8."""
    if spec.kind != "rti":
        raise ValueError("observation sensitivity is a property of RTI warm starts (sampler kind 'rti')")
    spec = spec.for_policy(policy.cfg)
    policy.kind.check_spec(spec)
    if obs is None:
        from rtidp.evaluate.observations import observation_sample

        obs = observation_sample(policy, 2 * n_pairs, seed)
    a, b = obs[:n_pairs], obs[n_pairs : 2 * n_pairs]
    ca, cb = policy.global_cond(a), policy.global_cond(b)
    shape = (n_pairs, policy.horizon, policy.sample_dim)
    full = FullSampler(policy.cfg.noise)
    prev = full.sample(policy.eps, ca, shape, torch.Generator().manual_seed(seed))
    fa = full.sample(policy.eps, ca, shape, torch.Generator().manual_seed(seed + 1))
    fb = full.sample(policy.eps, cb, shape, torch.Generator().manual_seed(seed + 1))
    warm = make_warm(spec, policy.cfg.noise, policy.cfg.discrete.dims)
    wa, na = warm.run(policy.eps, prev, n_executed, ca, torch.Generator().manual_seed(seed + 2))  # type: ignore[union-attr]
    wb, nb = warm.run(policy.eps, prev, n_executed, cb, torch.Generator().manual_seed(seed + 2))  # type: ignore[union-attr]
    d_full = float((fb - fa).flatten(1).norm(dim=1).mean())
    d_warm = float((wb - wa).flatten(1).norm(dim=1).mean())
    return {"full": d_full, "warm": d_warm, "ratio": d_warm / d_full, "nfe": float(torch.cat([na, nb]).mean())}
