"""Inference latency in steady state: the bare network forward and whole predictions per sampler and batch.

RTI is timed only on warm-start calls: its first (full-denoise) prediction is untimed, every later call
continues the previous chunk after one executed action, and each timed call is checked to have made
exactly len(rti_steps) network evaluations.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable, Sequence

import numpy as np
import torch

from rtidp.control.controller import RTIController
from rtidp.model.policy import DiffusionPolicy
from rtidp.model.runtime import make_eps, sample_shape
from rtidp.sampling.base import EpsFn
from rtidp.sampling.factory import SamplerSpec

COLUMNS = ("sampler", "batch", "backend", "nfe", "pred_ms_median", "pred_ms_p90", "forward_ms_median",
           "forward_ms_p90", "overhead", "speedup_vs_first_spec")


def resized_policy(policy: DiffusionPolicy, down_dims: Sequence[int], seed: int = 0) -> DiffusionPolicy:
    """A randomly initialised policy with other U-Net widths and everything else of `policy` (task, data layout,
    noise schedule, normalisers): latency depends on the shapes, not on the values of the weights."""
    cfg = dataclasses.replace(policy.cfg, model=dataclasses.replace(policy.cfg.model, down_dims=tuple(down_dims)))
    torch.manual_seed(seed)
    out = DiffusionPolicy(cfg)
    out.obs_normalizer.load_state_dict(policy.obs_normalizer.state_dict())
    out.action_normalizer.load_state_dict(policy.action_normalizer.state_dict())
    return out.eval()


def _timed(call: Callable[[], Any], n_calls: int, warmup: int, after: Callable[[], None] = lambda: None) -> list[float]:
    """Milliseconds of each of `n_calls` calls that follow `warmup` untimed ones; `after` runs untimed after each."""
    out = []
    for i in range(warmup + n_calls):
        t0 = time.perf_counter()
        call()
        dt = time.perf_counter() - t0
        after()
        if i >= warmup:
            out.append(dt * 1e3)
    return out


def _observations(policy: DiffusionPolicy, obs: torch.Tensor | None, batch: int, seed: int) -> torch.Tensor:
    """`batch` observation histories: rows of `obs` (cycled) if given, else uniform in [0, 512]."""
    if obs is not None:
        return obs[torch.arange(batch) % obs.shape[0]].to(torch.float32)
    g = torch.Generator().manual_seed(seed)
    return torch.rand((batch, policy.n_obs_steps, policy.cfg.model.obs_dim), generator=g) * 512


def _forward_ms(policy: DiffusionPolicy, eps: EpsFn, obs: torch.Tensor, n_calls: int, warmup: int, seed: int) -> list[float]:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn((obs.shape[0], *sample_shape(policy)), generator=g)
    cond = policy.global_cond(obs)
    t = torch.tensor(policy.cfg.noise.num_train_timesteps // 2)
    return _timed(lambda: eps(x, t, cond), n_calls, warmup)


def _predict_ms(
    policy: DiffusionPolicy, spec: SamplerSpec, eps: EpsFn, obs: torch.Tensor, n_calls: int, warmup: int, seed: int
) -> tuple[list[float], list[float]]:
    """Per-call milliseconds and NFE of steady-state predictions through the controller (RTI: warm starts only).

    Each call hands the controller the newest observation of `obs` and gets one action back, predicting every
    time (one action per prediction), so RTI's warm start continues the chunk after one executed action.
    """
    ctl = RTIController.from_policy(policy, spec, n_action_steps=1, eps=eps,
                                    generator=torch.Generator().manual_seed(seed))
    newest = obs[:, -1]
    ctl.select_action(newest)  # RTI's full denoise, untimed
    nfe: list[float] = []
    ms = _timed(lambda: ctl.select_action(newest), n_calls, warmup, lambda: nfe.append(ctl.last_nfe))
    nfe = nfe[warmup:]
    if spec.kind == "rti" and any(n != len(spec.rti_steps) for n in nfe):
        raise RuntimeError(f"{spec.label}: a timed call was not a warm start (NFE {sorted(set(nfe))})")
    return ms, nfe


def bench(
    policy: DiffusionPolicy,
    specs: Sequence[SamplerSpec],
    batches: Sequence[int] = (1, 10),
    backend: str = "eager",
    n_calls: int = 200,
    warmup: int = 20,
    obs: torch.Tensor | None = None,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """One row per (batch, spec): prediction and forward latency, NFE, overhead and speed-up (see COLUMNS).

    overhead = pred_ms_median / (nfe * forward_ms_median): 1 means the network is all the cost.
    speedup_vs_first_spec: the first spec's pred_ms_median over this one's, at the same batch.
    obs: real observation histories (N, To, O); None: random ones.
    """
    if not specs:
        raise ValueError("bench needs at least one sampler spec")
    eps = make_eps(policy, backend, batch_sizes=tuple(batches))
    rows: list[dict[str, Any]] = []
    with torch.inference_mode():
        for b in batches:
            o = _observations(policy, obs, b, seed)
            fwd = _forward_ms(policy, eps, o, n_calls, warmup, seed)
            first = None
            for spec in specs:
                ms, nfe = _predict_ms(policy, spec, eps, o, n_calls, warmup, seed)
                row = {
                    "sampler": spec.label,
                    "batch": b,
                    "backend": backend,
                    "nfe": float(np.mean(nfe)),
                    "pred_ms_median": float(np.median(ms)),
                    "pred_ms_p90": float(np.percentile(ms, 90)),
                    "forward_ms_median": float(np.median(fwd)),
                    "forward_ms_p90": float(np.percentile(fwd, 90)),
                }
                row["overhead"] = row["pred_ms_median"] / (row["nfe"] * row["forward_ms_median"])
                first = first if first is not None else row
                row["speedup_vs_first_spec"] = first["pred_ms_median"] / row["pred_ms_median"]
                rows.append(row)
    return rows


def format_bench(rows: Sequence[dict[str, Any]]) -> str:
    """A Markdown table of bench rows."""

    def cell(v: Any) -> str:
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(cell(r[c]) for c in COLUMNS) + " |" for r in rows]
    return "\n".join(lines)
