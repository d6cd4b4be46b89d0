"""Faster epsilon networks for CPU inference: the policy's network traced by TorchScript or run by ONNX Runtime.

Every backend takes what `DiffusionPolicy.eps` takes (sample (B, T, A) float32; timestep an int, a 0-d
tensor, or a (1,) or (B,) tensor; global_cond (B, C)) and returns the predicted noise (B, T, A).
The timestep enters the compiled graphs as float32 (B,), exactly as the network's sinusoidal embedding
sees it, so one graph serves every step. Non-eager backends snapshot the weights when built and are
checked against eager on random inputs before they are returned.
"""

from __future__ import annotations

import os
import tempfile
from collections import OrderedDict
import warnings
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from rtidp.model.policy import DiffusionPolicy
from rtidp.sampling.base import EpsFn

BACKENDS = ("eager", "jit", "jit-opt", "onnx")
"""jit: trace + freeze; jit-opt: the same plus torch.jit.optimize_for_inference; onnx: ONNX Runtime."""


class BackendMismatch(RuntimeError):
    """A backend's output differs from the eager network's by more than the tolerance."""


def make_eps(
    policy: DiffusionPolicy,
    backend: str = "eager",
    batch_sizes: Sequence[int] = (1,),
    atol: float = 1e-5,
    onnx_path: str | Path | None = None,
    reuse: bool = False,
    threads: int | None = None,
) -> EpsFn:
    """An eps function for `policy` run by `backend`, verified against eager at every batch in `batch_sizes`.

    onnx_path: where to keep the exported ONNX model (None: a temporary file, removed once loaded); reuse: load an
    export already there (a cache; checked like a new one). threads: onnxruntime's intra-op threads (None: torch's).
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; expected one of: {', '.join(BACKENDS)}")
    if not batch_sizes or min(batch_sizes) < 1:
        raise ValueError(f"batch_sizes must be positive, got {tuple(batch_sizes)}")
    if backend == "eager":
        return torch.inference_mode()(policy.eps)
    if policy.inpaint:
        raise ValueError(f"backend {backend!r} compiles the network alone; obs-inpainting policies run on 'eager' only")
    if backend == "onnx":
        fn: EpsFn = OnnxEps(policy, onnx_path, reuse, threads)
    else:
        fn = _traced_eps(policy, backend == "jit-opt", batch_sizes[0], atol)
    keep = Path(onnx_path).with_suffix(".ref.npy") if reuse and onnx_path is not None and backend == "onnx" else None
    diff = max_abs_diff(fn, policy, batch_sizes, keep=keep)
    if not diff <= atol:
        raise BackendMismatch(
            f"backend {backend!r} differs from eager by max abs {diff:.3g} > atol {atol:g} "
            f"on random inputs at batch sizes {tuple(batch_sizes)}"
        )
    return fn


def max_abs_diff(fn: EpsFn, policy: DiffusionPolicy, batch_sizes: Sequence[int], seed: int = 0,
                 keep: Path | None = None) -> float:
    """Largest |fn - eager| over random inputs at each batch size, with a 0-d and a per-sample (B,) timestep.
    keep: where eager's outputs for these inputs are kept (kept_reference), for a graph kept in a cache."""
    g = torch.Generator().manual_seed(seed)
    shape, c = sample_shape(policy), policy.global_cond_dim
    k = policy.cfg.noise.num_train_timesteps
    cases = []
    for b in batch_sizes:
        x = torch.randn((b, *shape), generator=g)
        cond = torch.rand((b, c), generator=g) * 2 - 1
        cases += [(x, t, cond) for t in (torch.tensor(k - 1), torch.randint(0, k, (b,), generator=g))]
    with torch.inference_mode():
        got = torch.cat([fn(*case).flatten() for case in cases])
        want = kept_reference(keep, lambda: torch.cat([policy.eps(*case).flatten() for case in cases]))
    return float((got - want).abs().max()) if want.shape == got.shape else float("inf")


def kept_reference(file: Path | None, compute: Callable[[], torch.Tensor]) -> torch.Tensor:
    """Eager's output for a fixed check: read from `file` (a .npy beside a cached graph, keyed by the same weights)
    or computed now and kept there, so a start-up from a filled cache runs no eager network."""
    if file is not None and file.is_file():
        try:
            return torch.from_numpy(np.load(file, allow_pickle=False))
        except (OSError, ValueError):
            pass
    ref = compute()
    if file is not None:
        try:
            tmp = file.with_name(f".{file.name}.{os.getpid()}.tmp.npy")
            np.save(tmp, ref.detach().cpu().numpy(), allow_pickle=False)
            os.replace(tmp, file)
        except OSError:
            pass  # a cache that cannot be written only costs the next start-up an eager run
    return ref


def sample_shape(policy: DiffusionPolicy) -> tuple[int, int]:
    """(T, A) of one sample."""
    return policy.horizon, policy.sample_dim


def graph_timestep(timestep: torch.Tensor | int, batch: int) -> torch.Tensor:
    """The timestep as the compiled graphs take it: float32 (B,), broadcast from a scalar as eager does."""
    t = torch.as_tensor(timestep).to(torch.float32)
    return (t[None] if t.ndim == 0 else t).expand(batch)


def _example(policy: DiffusionPolicy, batch: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Zero inputs of batch `batch` to trace or export with."""
    c = policy.global_cond_dim
    return torch.zeros((batch, *sample_shape(policy))), torch.zeros(batch), torch.zeros(batch, c)


def frozen_trace(module: torch.nn.Module, example: tuple[torch.Tensor, ...], optimize: bool = False) -> torch.jit.ScriptModule:
    """A frozen TorchScript trace of an inference module (plus optimize_for_inference if `optimize`)."""
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", DeprecationWarning)  # TorchScript is deprecated in 2.13 but works
        frozen = torch.jit.freeze(torch.jit.trace(module, example, check_trace=False).eval())
        return torch.jit.optimize_for_inference(frozen) if optimize else frozen


MAX_GRAPHS = 8
"""Compiled graphs kept per shape (batch size) at most, least recently used dropped first: a frozen graph holds its
own copy of the weights, so a batch whose size keeps changing (partial resets, a server's sessions) would otherwise
grow without bound (onnxruntime's sessions serve every batch size with one graph)."""


class LRU(OrderedDict):  # type: ignore[type-arg]
    """A dict that keeps the `limit` most recently used entries."""

    def __init__(self, limit: int = MAX_GRAPHS) -> None:
        super().__init__()
        self.limit = limit

    def __getitem__(self, key: Any) -> Any:
        self.move_to_end(key)
        return super().__getitem__(key)

    def __setitem__(self, key: Any, value: Any) -> None:
        super().__setitem__(key, value)
        self.move_to_end(key)
        while len(self) > self.limit:
            self.popitem(last=False)


class TracedEps:
    """Frozen TorchScript traces of the network: one for all input shapes if `dynamic`, else one per shape (the
    MAX_GRAPHS most recent)."""

    def __init__(self, model: torch.nn.Module, optimize: bool, example: tuple[torch.Tensor, ...]) -> None:
        self.model = model
        self.optimize = optimize
        self.dynamic = True
        self.first = self._trace(*example)
        self.traces: LRU = LRU()  # per (sample, cond) shape when not dynamic
        self.traces[self._key(example[0], example[2])] = self.first

    @staticmethod
    def _key(sample: torch.Tensor, global_cond: torch.Tensor) -> tuple[torch.Size, torch.Size]:
        return sample.shape, global_cond.shape

    def _trace(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.jit.ScriptModule:
        return frozen_trace(self.model, (sample, timestep, global_cond), self.optimize)

    def __call__(self, sample: torch.Tensor, timestep: torch.Tensor | int, global_cond: torch.Tensor) -> torch.Tensor:
        t = graph_timestep(timestep, sample.shape[0])
        with torch.inference_mode():
            if self.dynamic:
                return self.first(sample, t, global_cond)
            key = self._key(sample, global_cond)
            if key not in self.traces:
                self.traces[key] = self._trace(sample, t, global_cond)
            return self.traces[key](sample, t, global_cond)


def _traced_eps(policy: DiffusionPolicy, optimize: bool, batch: int, atol: float) -> TracedEps:
    """Trace at `batch`; if the trace fails or disagrees with eager at batch + 1, trace per shape instead."""
    fn = TracedEps(policy.model, optimize, _example(policy, batch))
    try:
        fn.dynamic = max_abs_diff(fn, policy, (batch + 1,)) <= atol
    except RuntimeError:
        fn.dynamic = False
    return fn


def ort_session(path: str | Path, threads: int | None = None, optimized: str | Path | None = None) -> Any:
    """An onnxruntime CPU InferenceSession for `path` with `threads` intra-op threads (None: torch.get_num_threads()),
    one inter-op thread, sequential execution and every graph optimisation; with $OMP_WAIT_POLICY=PASSIVE (as `rtidp
    serve` sets it) its idle threads sleep instead of spinning.

    optimized: a file for the graph after onnxruntime's portable optimisations, written on first use and loaded
    instead of `path` after that (a start-up saving: optimising an unrolled warm step takes most of a second)."""
    try:
        import onnxruntime as ort
    except ImportError as e:
        raise ImportError(
            "the 'onnx' backends need onnxruntime and onnx: pip install 'rtidp[fast]' (or onnx onnxruntime)"
        ) from e

    def options(level: Any) -> Any:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads or torch.get_num_threads())
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = level
        if os.environ.get("OMP_WAIT_POLICY", "").upper() == "PASSIVE":  # idle threads sleep, as OpenMP's then do
            opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        return opts

    level = ort.GraphOptimizationLevel
    if optimized is not None and not Path(optimized).is_file():
        opts = options(level.ORT_ENABLE_EXTENDED)  # the last level whose result is not specific to this CPU
        tmp = Path(optimized).with_name(f".{Path(optimized).name}.{os.getpid()}.tmp")
        opts.optimized_model_filepath = str(tmp)
        ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        os.replace(tmp, optimized)
    source = optimized if optimized is not None else path
    return ort.InferenceSession(str(source), options(level.ORT_ENABLE_ALL), providers=["CPUExecutionProvider"])


class OnnxEps:
    """The network exported to ONNX (dynamic batch and horizon), run by an onnxruntime InferenceSession.

    path: where the export is kept (None: a temporary file); with reuse, an existing file there is loaded instead of
    exporting again (make_eps checks it against eager either way). threads: intra-op threads (None: torch's).
    Inputs and outputs cross as zero-copy numpy views.
    """

    def __init__(self, policy: DiffusionPolicy, path: str | Path | None = None, reuse: bool = False,
                 threads: int | None = None) -> None:
        with tempfile.TemporaryDirectory(prefix="rtidp-onnx-") as tmp:
            file = Path(path) if path is not None else Path(tmp) / "eps.onnx"
            optimized = file.with_suffix(".opt.onnx") if reuse else None
            if not (reuse and file.is_file()):
                export_onnx(policy, file)
                if optimized is not None:
                    optimized.unlink(missing_ok=True)
            self.session: Any = ort_session(file, threads, optimized)

    def __call__(self, sample: torch.Tensor, timestep: torch.Tensor | int, global_cond: torch.Tensor) -> torch.Tensor:
        feeds = {
            "sample": sample.detach().contiguous().numpy(),
            "timestep": graph_timestep(timestep, sample.shape[0]).contiguous().numpy(),
            "global_cond": global_cond.detach().contiguous().numpy(),
        }
        return torch.from_numpy(self.session.run(None, feeds)[0])


def export_onnx(policy: DiffusionPolicy, path: str | Path, opset: int = 17) -> None:
    """Write the network as ONNX with inputs sample, timestep (float32), global_cond and output eps."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")  # written whole, then renamed: a cache is never half a file
    dyn = {"sample": {0: "batch", 1: "horizon"}, "timestep": {0: "batch"}, "global_cond": {0: "batch"},
           "eps": {0: "batch", 1: "horizon"}}
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        torch.onnx.export(
            policy.model, _example(policy, 1), str(tmp), dynamo=False, opset_version=opset,
            input_names=["sample", "timestep", "global_cond"], output_names=["eps"], dynamic_axes=dyn,
        )
    os.replace(tmp, path)


class TimesTraced:
    """A frozen trace of an SDP or CP network (time inputs as float32: SDP's (B, T) levels, CP's (B,) t and stop),
    dynamic in the batch; checked against eager at batch 1 and 3 when built."""

    def __init__(self, policy: DiffusionPolicy, optimize: bool = False, atol: float = 1e-5) -> None:
        self.policy = policy
        self.stop = policy.kind.time_cond == "step_stop"  # a stop-time input beside the time
        self.fn = frozen_trace(policy.model, self._example(1), optimize)
        g = torch.Generator().manual_seed(0)
        with torch.inference_mode():
            for b in (1, 3):
                ex = self._example(b, g)
                ref = policy.model(*ex)
                diff = (self.fn(*ex) - ref).abs().max().item()
                if not diff <= atol:
                    raise BackendMismatch(f"traced {policy.method} network differs from eager by {diff:.3g} > {atol:g}")

    def _example(self, batch: int, g: torch.Generator | None = None) -> tuple[torch.Tensor, ...]:
        T, A = sample_shape(self.policy)
        c = self.policy.global_cond_dim
        k = self.policy.cfg.noise.num_train_timesteps
        x = torch.randn((batch, T, A), generator=g)
        cond = torch.rand((batch, c), generator=g) * 2 - 1
        if self.stop:
            t = torch.randint(0, k, (batch,), generator=g).float()
            return x, t, cond, (t * torch.rand(batch, generator=g)).floor() - 1
        return x, torch.randint(0, k, (batch, T), generator=g).float(), cond

    def __call__(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor,
                 stop: torch.Tensor | None = None) -> torch.Tensor:
        shape = (sample.shape[0], sample.shape[1]) if not self.stop else (sample.shape[0],)
        t = torch.as_tensor(timestep).to(torch.float32)
        if not self.stop and t.ndim == 1:  # one level per sample: every position at it (as eager)
            t = t[:, None]
        t = t.expand(shape)
        with torch.inference_mode():
            if self.stop:
                return self.fn(sample, t, global_cond, torch.as_tensor(stop).to(torch.float32).expand(shape))
            return self.fn(sample, t, global_cond)


def traced_times_eps(policy: DiffusionPolicy, optimize: bool = False) -> TimesTraced:
    """The traced network of an SDP or CP policy (what the graph and jit backends run for them)."""
    return TimesTraced(policy, optimize)
