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
from rtidp.deploy import DEFAULT_BACKEND
from rtidp.deploy.compiled import fast_samplers
from rtidp.model.policy import DiffusionPolicy
from rtidp.model.runtime import make_eps, sample_shape
from rtidp.sampling.base import EpsFn
from rtidp.sampling.factory import SamplerSpec

COLUMNS = ("sampler", "batch", "backend", "nfe", "pred_ms_median", "pred_ms_p90", "forward_ms_median",
           "forward_ms_p90", "encode_ms_median", "encoder_share", "overhead", "speedup_vs_first_spec")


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
    obs = torch.rand((batch, policy.n_obs_steps, policy.cfg.model.obs_dim), generator=g)
    low = policy.cfg.vision.lowdim_dim if policy.cfg.vision.encoder else obs.shape[-1]  # pixels stay in [0, 1]
    obs[..., :low] *= 512
    return obs


def _forward_ms(policy: DiffusionPolicy, eps: EpsFn, obs: torch.Tensor, n_calls: int, warmup: int, seed: int) -> list[float]:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn((obs.shape[0], *sample_shape(policy)), generator=g)
    cond = policy.global_cond(obs)
    t = torch.tensor(policy.cfg.noise.num_train_timesteps // 2)
    times = policy.kind.time_inputs(t, x.shape[0], x.shape[1])
    return _timed(lambda: eps(x, times[0], cond, *times[1:]), n_calls, warmup)


PAPER_LOOP = "paper-loop"
"""A bench 'backend' that times RTI as the paper's code runs it (rtidp.evaluate.paper_loop), eager PyTorch."""


def _steady_runner(policy: DiffusionPolicy, spec: SamplerSpec, backend: str, obs: torch.Tensor,
                   seed: int) -> tuple[Callable[[], Any], Callable[[], float]]:
    """(one steady-state prediction, the NFE of the last one) for `spec` on `backend`, after an untimed first call.

    Each call hands over the newest observation of `obs` and executes one action, so RTI's warm start continues the
    chunk after one executed action; 'paper-loop' runs rtidp.evaluate.paper_loop on the whole window instead."""
    if backend == PAPER_LOOP:
        from rtidp.evaluate.paper_loop import PaperRTILoop

        loop = PaperRTILoop(policy, spec.rti_steps)
        g = torch.Generator().manual_seed(seed)
        loop.predict(obs, g)  # the full denoise, untimed
        return (lambda: loop.predict(obs, g)), (lambda: float(len(spec.rti_steps)))
    if "rti" not in policy.kind.samplers:  # a baseline: a chunk per prediction, all of it executed (SDP's buffer shifts by a chunk)
        ctl = RTIController.from_policy(policy, spec, backend=backend, generator=torch.Generator().manual_seed(seed))
        ctl.predict(obs)
        return (lambda: ctl.predict(obs)), (lambda: ctl.last_nfe)
    ctl = RTIController.from_policy(policy, spec, n_action_steps=1, backend=backend,
                                    generator=torch.Generator().manual_seed(seed))
    newest = obs[:, -1]
    ctl.select_action(newest)  # RTI's full denoise, untimed
    return (lambda: ctl.select_action(newest)), (lambda: ctl.last_nfe)


def _predict_ms(
    policy: DiffusionPolicy, spec: SamplerSpec, backend: str, obs: torch.Tensor, n_calls: int, warmup: int, seed: int
) -> tuple[list[float], list[float]]:
    """Per-call milliseconds and NFE of steady-state predictions (RTI: warm starts only, checked)."""
    call, last_nfe = _steady_runner(policy, spec, backend, obs, seed)
    nfe: list[float] = []
    ms = _timed(call, n_calls, warmup, lambda: nfe.append(last_nfe()))
    nfe = nfe[warmup:]
    fixed = spec.refresh is None and spec.escalate is None  # else the NFE of a warm prediction varies by design
    if spec.kind == "rti" and fixed and any(n != len(spec.rti_steps) for n in nfe):
        raise RuntimeError(f"{spec.label}: a timed call was not a warm start (NFE {sorted(set(nfe))})")
    return ms, nfe


def bench(
    policy: DiffusionPolicy,
    specs: Sequence[SamplerSpec],
    batches: Sequence[int] = (1, 10),
    backend: str = DEFAULT_BACKEND,
    n_calls: int = 200,
    warmup: int = 20,
    obs: torch.Tensor | None = None,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """One row per (batch, spec): prediction and forward latency, NFE, overhead and speed-up (see COLUMNS).

    overhead = pred_ms_median / (nfe * forward_ms_median): 1 means the network is all the cost.
    encode_ms: the observation conditioning alone (normalise, and an image policy's encoder), which every
    prediction pays once (RTI's warm steps reuse it); encoder_share = encode_ms_median / pred_ms_median.
    speedup_vs_first_spec: the first spec's pred_ms_median over this one's, at the same batch.
    obs: real observation histories (N, To, O); None: random ones.
    backend: a controller backend (rtidp.deploy.CONTROLLER_BACKENDS; its forward column is the network
    alone, traced for 'graph') or 'paper-loop' (RTI specs only: the paper's eager loop; forward: eager).
    """
    if not specs:
        raise ValueError("bench needs at least one sampler spec")
    if backend == PAPER_LOOP:  # the paper's loop runs its own method only: raw-guess RTI
        specs = [s for s in specs if s.kind == "rti" and s.guess == "raw"]
    net = {"graph": "jit", PAPER_LOOP: "eager"}.get(backend, backend)
    if policy.kind.time_cond == "step":
        eps = make_eps(policy, net, batch_sizes=tuple(batches))
    else:  # the network the baseline's controller runs
        eps = fast_samplers(policy, specs[0], backend).eps
    rows: list[dict[str, Any]] = []
    with torch.inference_mode():
        for b in batches:
            o = _observations(policy, obs, b, seed)
            fwd = _forward_ms(policy, eps, o, n_calls, warmup, seed)
            enc = _timed(lambda: policy.global_cond(o), n_calls, warmup)
            first = None
            for spec in specs:
                slow = spec.kind != "rti" and (spec.num_inference_steps or policy.cfg.noise.num_train_timesteps) >= 50
                calls = max(20, n_calls // 5) if slow else n_calls  # a full DDPM call is ~30 warm ones
                ms, nfe = _predict_ms(policy, spec, backend, o, calls, min(warmup, calls), seed)
                row = {
                    "sampler": spec.label,
                    "batch": b,
                    "backend": backend,
                    "nfe": float(np.mean(nfe)),
                    "pred_ms_median": float(np.median(ms)),
                    "pred_ms_p90": float(np.percentile(ms, 90)),
                    "forward_ms_median": float(np.median(fwd)),
                    "forward_ms_p90": float(np.percentile(fwd, 90)),
                    "encode_ms_median": float(np.median(enc)),
                    "encode_ms_p90": float(np.percentile(enc, 90)),
                    "encoder": policy.cfg.vision.encoder,
                }
                row["encoder_share"] = row["encode_ms_median"] / row["pred_ms_median"]
                row["overhead"] = row["pred_ms_median"] / (row["nfe"] * row["forward_ms_median"])
                first = first if first is not None else row
                row["speedup_vs_first_spec"] = first["pred_ms_median"] / row["pred_ms_median"]
                rows.append(row)
    return rows


def interleaved(policy: DiffusionPolicy, contenders: Sequence[tuple[str, SamplerSpec]], obs: torch.Tensor,
                rounds: int = 10, calls: int = 20, warmup: int = 5, seed: int = 0) -> list[dict[str, Any]]:
    """Steady-state prediction latency of (backend, spec) contenders at batch 1, timed in alternating rounds of
    `calls` calls each so that a slower or faster stretch of a shared machine hits every contender alike.

    One row per contender: median / p90 ms over all rounds and the speed-up against the first contender.
    """
    o = _observations(policy, obs, 1, seed)
    runners = [_steady_runner(policy, spec, backend, o, seed)[0] for backend, spec in contenders]
    times: list[list[float]] = [[] for _ in contenders]
    with torch.inference_mode():
        for run in runners:
            _timed(run, 0, warmup)
        for _ in range(rounds):
            for i, run in enumerate(runners):
                times[i] += _timed(run, calls, 0)
    rows = []
    for (backend, spec), ms in zip(contenders, times):
        rows.append({"sampler": spec.label, "backend": backend, "batch": 1, "calls": len(ms), "nfe": len(spec.rti_steps),
                     "pred_ms_median": float(np.median(ms)), "pred_ms_p90": float(np.percentile(ms, 90))})
    for r in rows:
        r["speedup_vs_first"] = rows[0]["pred_ms_median"] / r["pred_ms_median"]
    return rows


def startup(policy: DiffusionPolicy, spec: SamplerSpec, backend: str = DEFAULT_BACKEND) -> dict[str, float]:
    """Seconds from nothing to the first warm-start action at batch 1: building the controller (network trace),
    its first call (the full denoise) and its first warm call (the compiled warm step: traced into an empty
    compile cache, then loaded from it)."""
    import os
    import tempfile

    from rtidp.deploy.compiled import CACHE_ENV

    out: dict[str, float] = {}
    old = os.environ.get(CACHE_ENV)
    newest = _observations(policy, None, 1, 0)[:, -1]
    try:
        with tempfile.TemporaryDirectory(prefix="rtidp-startup-") as tmp:
            os.environ[CACHE_ENV] = tmp
            for cache in ("cold", "warm"):
                t0 = time.perf_counter()
                ctl = RTIController.from_policy(policy, spec, n_action_steps=1, backend=backend)
                t1 = time.perf_counter()
                ctl.select_action(newest)
                t2 = time.perf_counter()
                ctl.select_action(newest)
                t3 = time.perf_counter()
                out[f"{cache}_build_s"], out[f"{cache}_first_call_s"], out[f"{cache}_first_warm_call_s"] = t1 - t0, t2 - t1, t3 - t2
    finally:
        if old is None:
            os.environ.pop(CACHE_ENV, None)
        else:
            os.environ[CACHE_ENV] = old
    return out


def format_bench(rows: Sequence[dict[str, Any]]) -> str:
    """A Markdown table of bench rows."""

    def cell(v: Any) -> str:
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(cell(r[c]) for c in COLUMNS) + " |" for r in rows]
    return "\n".join(lines)
