"""The RTI warm step as one onnxruntime call per prediction (the `onnx-graph` backend).

rtidp.deploy.graph's WarmGraph (shift, guess, K' DDPM steps) exported once with a dynamic batch and kept in the
compile cache, so one session serves every batch size (no graph per size, memory flat under partial resets). The noise
is drawn from the caller's generator in the eager order and fed in, so chunks match the eager warm start's to float32
rounding (checked at batch 1 and 3 when built).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from rtidp.deploy.cache import cache_dir, cache_key, warm_fields, weights_digest
from rtidp.deploy.export import write_onnx
from rtidp.deploy.graph import draw_noise, warm_example, warm_graph
from rtidp.model.policy import DiffusionPolicy
from rtidp.model.runtime import BackendMismatch, kept_reference, ort_session
from rtidp.sampling.base import EpsFn
from rtidp.sampling.flow import FlowWarm
from rtidp.sampling.rti import WarmStart

ATOL = 1e-4
"""Max abs difference (normalised chunk units) from the eager warm start: ORT's kernels round differently from
PyTorch's, ~1e-6 per network call (tests/tolerances.py); more means the graph computes something else."""
_INPUTS = ["cond", "prev", "n_executed", "noise"]
_AXES = {"cond": {0: "batch"}, "prev": {0: "batch"}, "n_executed": {0: "batch"}, "noise": {1: "batch"},
         "chunk": {0: "batch"}}


class OnnxWarm:
    """A WarmStart (its `run` contract) run as one exported graph by onnxruntime with `threads` intra-op threads."""

    def __init__(self, policy: DiffusionPolicy, warm: WarmStart | FlowWarm, threads: int | None = None, atol: float = ATOL,
                 cache: bool = True) -> None:
        t0 = time.perf_counter()
        graph = warm_graph(policy, warm)
        self.warm, self.policy, self.n_noise = warm, policy, graph.n_noise
        with tempfile.TemporaryDirectory(prefix="rtidp-onnx-") as tmp:
            if cache:
                key = cache_key(weights_digest(policy), policy, {"graph": "warm-onnx", **warm_fields(warm)})
                path = cache_dir() / f"warm-{key}.onnx"
                path.parent.mkdir(parents=True, exist_ok=True)
            else:
                path = Path(tmp) / "warm.onnx"
            optimized = path.with_suffix(".opt.onnx") if cache else None
            if not path.is_file():
                write_onnx(graph, self._example(1), _INPUTS, path, _AXES, outputs=("chunk",))
                if optimized is not None:
                    optimized.unlink(missing_ok=True)
            self.session: Any = ort_session(path, threads, optimized)
            self.max_abs_diff = max(self._check(b, path.with_suffix(f".ref{b}.npy") if cache else None) for b in (1, 3))
        if not self.max_abs_diff <= atol:
            raise BackendMismatch(f"the ONNX warm step differs from eager by max abs {self.max_abs_diff:.3g} > {atol:g}")
        self.build_s = time.perf_counter() - t0

    @property
    def nfe(self) -> int:
        return self.warm.nfe

    def _example(self, batch: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
        return warm_example(self.policy, self.n_noise, batch, seed)

    def _check(self, batch: int, keep: Path | None) -> float:
        """Max abs difference from the eager warm start on fixed inputs and draws (eager's kept beside the graph)."""
        cond, prev, n, _ = self._example(batch, seed=1)
        with torch.no_grad():
            ref = kept_reference(keep, lambda: self.warm.run(self.policy.eps, prev, n, cond,
                                                             torch.Generator().manual_seed(7))[0])
            got = self.run(self.policy.eps, prev, n, cond, torch.Generator().manual_seed(7))[0]
        return float((got - ref).abs().max()) if got.shape == ref.shape else float("inf")

    @torch.no_grad()
    def run(self, eps: EpsFn, prev: torch.Tensor, n_executed: int | torch.Tensor, cond: torch.Tensor,
            generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """As WarmStart.run (`eps` is unused: the graph holds the network)."""
        B = prev.shape[0]
        n = n_executed if isinstance(n_executed, torch.Tensor) and n_executed.ndim else torch.full((B,), int(n_executed))
        noise = draw_noise(self.n_noise, tuple(prev.shape), generator, prev)
        feeds = {"cond": cond.detach().float().contiguous().numpy(), "prev": prev.detach().contiguous().numpy(),
                 "n_executed": n.long().contiguous().numpy(), "noise": noise.contiguous().numpy()}
        if not self.n_noise:  # a warm step that draws nothing (RTI-flow's raw guess): the export has no noise input
            del feeds["noise"]
        chunk = torch.from_numpy(self.session.run(None, feeds)[0])
        return chunk, torch.full((B,), float(self.nfe))

    def __call__(self, eps: EpsFn, prev: torch.Tensor, n_executed: int | torch.Tensor, cond: torch.Tensor,
                 generator: torch.Generator | None = None) -> torch.Tensor:
        return self.run(eps, prev, n_executed, cond, generator)[0]
