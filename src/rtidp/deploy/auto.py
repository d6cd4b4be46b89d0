"""The `auto` backend: the fastest backend that builds here and agrees with eager PyTorch, measured once per machine,
library versions, network, sampler, batch size and thread count, and cached beside the compile cache.

Each candidate (CANDIDATES; `graph`: traced network + one compiled warm step, `jit-opt`, `onnx`) is built; one that
fails to build is skipped with its reason (logged once); one whose prediction differs from eager's by more than
TOLERANCE on the same inputs and noise is refused. The rest are timed in alternating rounds (steady-state RTI warm
predictions, or network forwards for cold samplers) and the fastest median wins. `$RTIDP_BACKEND` names a backend
to use instead of `auto` wherever the default is asked for.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
import torch

from rtidp.deploy.cache import cache_dir, weights_digest

if TYPE_CHECKING:
    from rtidp.deploy.compiled import FastSamplers
    from rtidp.model.policy import DiffusionPolicy
    from rtidp.sampling.factory import SamplerSpec

log = logging.getLogger(__name__)
AUTO = "auto"
CANDIDATES = ("graph", "jit-opt", "onnx")
TOLERANCE = 1e-4
"""Max abs difference (normalised chunk units, [-1, 1]) of a candidate's prediction from eager's: float32 rounding
through a few network calls is ~1e-6 (tests/tolerances.py); more means the candidate computes something else."""
ROUNDS, CALLS, WARMUP = 3, 4, 5  # TorchScript optimises a graph over its first few runs: warm-up past them
Builder = Callable[["DiffusionPolicy", "SamplerSpec", str], "FastSamplers"]


@dataclass
class Choice:
    """What auto chose and why: the median ms of every candidate timed, and the reason each other one was left out."""

    backend: str
    timings_ms: dict[str, float] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)
    from_cache: bool = False

    @property
    def note(self) -> str:
        t = ", ".join(f"{b} {ms:.2f} ms" for b, ms in sorted(self.timings_ms.items(), key=lambda kv: kv[1]))
        s = "; ".join(f"{b}: {why}" for b, why in self.skipped.items())
        return f"auto chose {self.backend} ({t}{'; skipped ' + s if s else ''}{'; cached' if self.from_cache else ''})"


def cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else what platform says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def choice_key(policy: "DiffusionPolicy", spec: "SamplerSpec", batch: int) -> str:
    """What a choice depends on: CPU, library versions, threads, the network's weights, the sampler and the batch."""
    try:
        import onnxruntime

        ort = onnxruntime.__version__
    except ImportError:
        ort = None
    what = {"cpu": cpu_model(), "torch": torch.__version__, "onnxruntime": ort, "threads": torch.get_num_threads(),
            "weights": weights_digest(policy), "sampler": spec.to_dict(), "batch": int(batch)}
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:24]


def choices_file() -> Path:
    return cache_dir() / "auto_choices.json"


def _read(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def _record(path: Path, key: str, choice: Choice) -> None:
    data = _read(path)
    data[key] = {k: v for k, v in asdict(choice).items() if k != "from_cache"}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


def _inputs(policy: "DiffusionPolicy", batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A previous normalised chunk and a conditioning vector, fixed for every candidate."""
    g = torch.Generator().manual_seed(0)
    prev = torch.rand((batch, policy.horizon, policy.sample_dim), generator=g) * 2 - 1
    cond = torch.rand((batch, policy.global_cond_dim), generator=g) * 2 - 1
    return prev, cond


def _prediction(fast: "FastSamplers", policy: "DiffusionPolicy", spec: "SamplerSpec",
                batch: int) -> Callable[[], torch.Tensor]:
    """One steady-state prediction of the candidate with fixed inputs and fresh noise from seed 0 each time."""
    prev, cond = _inputs(policy, batch)
    executed = torch.ones(batch, dtype=torch.long)
    if fast.warm is not None and spec.kind == "rti":
        return lambda: fast.warm.run(fast.eps, prev, executed, cond, torch.Generator().manual_seed(0))[0]  # type: ignore[union-attr]
    t = torch.tensor(policy.cfg.noise.num_train_timesteps // 2)
    times = policy.kind.time_inputs(t, batch, policy.horizon)
    return lambda: fast.eps(prev, times[0], cond, *times[1:])


def choose(policy: "DiffusionPolicy", spec: "SamplerSpec", batch: int, builder: Builder,
           candidates: tuple[str, ...] = CANDIDATES, use_cache: bool = True) -> tuple[Choice, "FastSamplers | None"]:
    """The fastest agreeing candidate for `spec` at `batch`, each built by `builder(policy, spec, backend)` (and,
    when it was measured now, its built samplers; from the cache: None, the caller builds the named backend)."""
    key, path = choice_key(policy, spec, batch), choices_file()
    if use_cache and isinstance(hit := _read(path).get(key), dict) and hit.get("backend") in (*candidates, "eager"):
        return Choice(hit["backend"], hit.get("timings_ms", {}), hit.get("skipped", {}), from_cache=True), None
    reference = _prediction(builder(policy, spec, "eager"), policy, spec, batch)
    with torch.inference_mode():
        want = reference()
    built: dict[str, tuple[FastSamplers, Callable[[], torch.Tensor]]] = {}
    skipped: dict[str, str] = {}
    for name in candidates:
        try:
            fast = builder(policy, spec, name)
        except Exception as e:  # noqa: BLE001 - any failure to build leaves the candidate out, with its reason
            skipped[name] = f"did not build ({type(e).__name__}: {e})"
            continue
        if fast.backend_used != name:  # e.g. graph on an SDP network is jit: timed under what it is, once
            if fast.backend_used in built or fast.backend_used == "eager":
                skipped[name] = f"runs as {fast.backend_used}"
                continue
            name = fast.backend_used
        run = _prediction(fast, policy, spec, batch)
        with torch.inference_mode():
            diff = float((run() - want).abs().max())
        if not diff <= TOLERANCE:
            skipped[name] = f"differs from eager by {diff:.3g} > {TOLERANCE:g}"
            continue
        built[name] = (fast, run)
    for name, why in skipped.items():
        log.info("auto: %s %s", name, why)
    if not built:
        choice = Choice("eager", {}, skipped)
    else:
        times: dict[str, list[float]] = {n: [] for n in built}
        with torch.inference_mode():
            for _, run in built.values():
                for _ in range(WARMUP):
                    run()
            for _ in range(ROUNDS):  # alternating rounds: a slow stretch of a shared machine hits every candidate
                for name, (_, run) in built.items():
                    for _ in range(CALLS):
                        t0 = time.perf_counter()
                        run()
                        times[name].append((time.perf_counter() - t0) * 1e3)
        medians = {n: float(np.median(ms)) for n, ms in times.items()}
        choice = Choice(min(medians, key=medians.__getitem__), medians, skipped)
    if use_cache:
        _record(path, key, choice)
    log.info("%s", choice.note)
    return choice, built[choice.backend][0] if choice.backend in built else None
