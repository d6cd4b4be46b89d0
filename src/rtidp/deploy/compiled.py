"""Compiled predictions behind the samplers' interfaces, so RTIController runs them unchanged.

CompiledWarm stands in for a WarmStart (`run`): it holds a frozen TorchScript trace of rtidp.deploy.graph's
WarmGraph per batch size and draws the noise from the caller's generator in the eager order, so chunks match the
eager controller's (checked when each trace is made or loaded). Full denoises run the traced network in a loop:
a whole 100-step graph takes over a minute to trace and saves little once per episode.
"""

from __future__ import annotations

import logging
import os
import time
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import torch

from rtidp.deploy import CONTROLLER_BACKENDS, DEFAULT_BACKEND
from rtidp.deploy.auto import AUTO, Choice, choose
from rtidp.deploy.cache import cache_dir, cache_key, warm_fields, weights_digest
from rtidp.deploy.graph import draw_noise, warm_example, warm_graph
from rtidp.deploy.onnx_warm import OnnxWarm
from rtidp.model.policy import DiffusionPolicy
from rtidp.model.runtime import LRU, BackendMismatch, frozen_trace, kept_reference
from rtidp.sampling.base import EpsFn, Sampler, WarmSampler
from rtidp.sampling.flow import FlowWarm
from rtidp.sampling.rti import WarmStart

if TYPE_CHECKING:
    from rtidp.sampling.factory import SamplerSpec

log = logging.getLogger(__name__)


def load_cached(path: Path | None) -> torch.jit.ScriptModule | None:
    """A saved graph, or None when absent or unreadable (then it is traced again)."""
    if path is None or not path.is_file():
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            return torch.jit.load(str(path))
    except (RuntimeError, OSError):
        return None


def save_cached(fn: torch.jit.ScriptModule, path: Path | None) -> None:
    """Keep a traced graph; a cache that cannot be written only costs the next start-up a trace."""
    if path is None:
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.jit.save(fn, str(tmp))
        tmp.replace(path)
    except OSError:
        pass


class CompiledWarm:
    """A WarmStart run as one compiled graph per prediction, traced per batch size on first use, checked against
    the eager warm start there (max abs difference <= atol, else BackendMismatch) and kept in the compile cache
    (on disk; in memory the MAX_GRAPHS most recently used batch sizes)."""

    def __init__(self, policy: DiffusionPolicy, warm: WarmStart | FlowWarm, atol: float = 1e-5, cache: bool = True) -> None:
        self.warm = warm
        self.policy = policy
        self.graph = warm_graph(policy, warm)
        self.atol = atol
        self.cache = cache
        self.traced = LRU()  # batch size -> graph, the MAX_GRAPHS most recent (each holds a copy of the weights)
        self.max_abs_diff: dict[int, float] = {}
        self.build_s: dict[int, float] = {}
        self._weights: str | None = None  # weights_digest, taken once for every batch size
        self.any_batch: torch.jit.ScriptModule | None = None  # the one graph, when it serves every batch size

    @property
    def nfe(self) -> int:
        return self.warm.nfe

    def _example(self, batch: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
        return warm_example(self.policy, self.graph.n_noise, batch, seed)

    def _diff(self, fn: torch.jit.ScriptModule, batch: int, keep: Path | None) -> float:
        """Max abs difference of `fn` from the eager warm start itself at `batch`, fed the same draws (eager's
        output kept in `keep` beside the graph)."""
        cond, prev, n, _ = self._example(batch, seed=1)
        with torch.no_grad():
            ref = kept_reference(keep, lambda: self.warm.run(self.policy.eps, prev, n, cond,
                                                             torch.Generator().manual_seed(7))[0])
            noise = draw_noise(self.graph.n_noise, tuple(prev.shape), torch.Generator().manual_seed(7), prev)
            return float((fn(cond, prev, n, noise) - ref).abs().max())

    def compiled(self, batch: int) -> torch.jit.ScriptModule:
        """The graph for `batch` environments: the first one traced (or loaded from the cache) if it also agrees with
        eager at another batch size (then it serves every size: one graph, one copy of the weights), else one per
        batch size; checked against eager either way."""
        if self.any_batch is not None:
            return self.any_batch
        if batch not in self.traced:
            t0 = time.perf_counter()
            self._weights = self._weights or weights_digest(self.policy)
            key = cache_key(self._weights, self.policy, {"graph": "warm", **warm_fields(self.warm), "batch": batch})
            path = cache_dir() / f"warm-{key}.pt" if self.cache else None
            fn = load_cached(path)
            if fn is None:
                fn = frozen_trace(self.graph, self._example(batch))
                save_cached(fn, path)
            diff = self._diff(fn, batch, path.with_suffix(".ref.npy") if path is not None else None)
            if not diff <= self.atol:
                raise BackendMismatch(f"the compiled warm step differs from eager by max abs {diff:.3g} > {self.atol:g}")
            self.traced[batch], self.max_abs_diff[batch] = fn, diff
            other = batch + 1
            if len(self.traced) == 1:  # the first graph: does it serve other batch sizes too?
                try:
                    wide = self._diff(fn, other, path.with_suffix(f".ref{other}.npy") if path is not None else None)
                except RuntimeError:  # a shape baked into the trace
                    wide = float("inf")
                if wide <= self.atol:
                    self.any_batch = fn
            self.build_s[batch] = time.perf_counter() - t0
        return self.traced[batch]

    @torch.no_grad()
    def run(self, eps: EpsFn, prev: torch.Tensor, n_executed: int | torch.Tensor, cond: torch.Tensor,
            generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """As WarmStart.run (`eps` is unused: the graph holds the network)."""
        B = prev.shape[0]
        n = n_executed if isinstance(n_executed, torch.Tensor) and n_executed.ndim else torch.full((B,), int(n_executed))
        noise = draw_noise(self.graph.n_noise, tuple(prev.shape), generator, prev)
        return self.compiled(B)(cond, prev, n.to(prev.device).long(), noise), torch.full((B,), float(self.nfe))

    def __call__(self, eps: EpsFn, prev: torch.Tensor, n_executed: int | torch.Tensor, cond: torch.Tensor,
                 generator: torch.Generator | None = None) -> torch.Tensor:
        return self.run(eps, prev, n_executed, cond, generator)[0]


class FastSamplers(NamedTuple):
    """What a backend runs: the network, the (first, warm) samplers, the backend actually used and, when that is not
    the one asked for, why."""

    eps: EpsFn
    first: Sampler
    warm: WarmSampler | None
    backend_used: str
    note: str | None = None
    threads: int | None = None  # torch's intra-op threads for a prediction (auto's choice; None: as torch is set)


_NOTED: set[str] = set()


def _fell_back(asked: str, used: str, why: str) -> str:
    note = f"backend {asked!r} runs as {used!r}: {why}"
    if note not in _NOTED:  # once per process and reason
        _NOTED.add(note)
        log.info(note)
    return note


_NETWORKS = LRU()
"""Compiled networks built in this process, by weights, architecture, backend and threads: every sampler of a policy
(compare's rows, auto's candidates) shares one instead of tracing or exporting it again."""


def _network(policy: DiffusionPolicy, backend: str, threads: int | None) -> EpsFn:
    from rtidp.model.runtime import make_eps

    net = "onnx" if backend.startswith("onnx") else "jit" if backend == "graph" else backend
    threads = (threads or torch.get_num_threads()) if net == "onnx" else None  # a session's threads are its own
    key = (weights_digest(policy), repr(policy.cfg.model), net, threads)
    if key not in _NETWORKS:
        if net == "onnx":  # the exported network is kept in the compile cache (checked when loaded)
            path = cache_dir() / f"eps-{cache_key(key[0], policy, {'graph': 'eps-onnx'})}.onnx"
            _NETWORKS[key] = make_eps(policy, "onnx", onnx_path=path, reuse=True, threads=threads)
        else:
            _NETWORKS[key] = make_eps(policy, net)
    return _NETWORKS[key]


def choose_backend(policy: DiffusionPolicy, spec: "SamplerSpec", batch: int = 1,
                   **kw: Any) -> tuple[Choice, FastSamplers | None]:
    """rtidp.deploy.auto.choose over the backends fast_samplers builds."""
    return choose(policy, spec, batch, builder=fast_samplers, **kw)


def fast_samplers(policy: DiffusionPolicy, spec: "SamplerSpec", backend: str = DEFAULT_BACKEND,
                  threads: int | None = None, batch: int = 1) -> FastSamplers:
    """The network and samplers of `spec` on `backend` (see CONTROLLER_BACKENDS), saying what actually runs: a
    backend that cannot serve this policy or sampler falls back (logged once, with the reason). threads: the intra-op
    threads of onnxruntime's sessions (None: torch's); for auto, the one count it may choose (None: it tries
    rtidp.deploy.auto.thread_options()); batch: the batch size auto measures at."""
    from rtidp.kinds import kind_of
    from rtidp.model.runtime import traced_times_eps

    if backend not in CONTROLLER_BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; expected one of: {', '.join(CONTROLLER_BACKENDS)}")
    if backend == AUTO:
        choice, fast = choose_backend(policy, spec, batch, threads=threads)
        fast = fast or fast_samplers(policy, spec, choice.backend, choice.threads)
        return fast._replace(backend_used=choice.backend, note=choice.note, threads=choice.threads)
    kind = kind_of(policy.cfg)
    first, warm = kind.make_samplers(spec, policy.cfg)
    w = next(policy.model.parameters())
    if backend == "eager":
        return FastSamplers(policy.eps, first, warm, "eager")
    if w.device.type != "cpu" or w.dtype != torch.float32:
        why = f"the traces are made and checked on CPU in float32; the weights are {w.dtype} on {w.device}"
        return FastSamplers(policy.eps, first, warm, "eager", _fell_back(backend, "eager", why))
    if kind.time_cond != "step":  # SDP's and CP's networks take other time inputs: their own trace
        if backend.startswith("onnx"):
            raise ValueError("the onnx backend exports DP networks only; run SDP and CP policies on graph, jit or eager")
        used = "jit" if backend == "graph" else backend
        note = None if backend != "graph" else _fell_back(backend, used, f"{kind.name} warm steps are not compiled")
        return FastSamplers(traced_times_eps(policy, optimize=backend == "jit-opt"), first, warm, used, note)
    if policy.inpaint:  # the network alone is not the whole eps
        why = "an obs-inpainting policy's eps is more than its network"
        return FastSamplers(policy.eps, first, warm, "eager", _fell_back(backend, "eager", why))
    eps = _network(policy, backend, threads)
    if backend not in ("graph", "onnx-graph") or not isinstance(warm, (WarmStart, FlowWarm)):  # cold: the network alone
        return FastSamplers(eps, first, warm, backend)
    loop = "onnx" if backend == "onnx-graph" else "jit"  # what runs when the warm step is not one graph
    if isinstance(warm, WarmStart) and (warm.fallback is not None or warm.step_kind != "ddpm"):
        why = "adaptive or DDIM warm steps run in a Python loop over the compiled network"
    else:
        try:
            one = CompiledWarm(policy, warm) if backend == "graph" else OnnxWarm(policy, warm, threads)
            return FastSamplers(eps, first, one, backend)
        except ValueError as e:  # a scheduler configuration the graph does not cover
            why = f"the warm step could not be compiled ({e})"
    return FastSamplers(eps, first, warm, loop, _fell_back(backend, loop, why))
