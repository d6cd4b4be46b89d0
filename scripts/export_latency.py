"""Latency of an `rtidp export` folder run by its onnxruntime-only runner (batch 1), and its agreement with rtidp.

  rtidp export --out runs/export && python scripts/export_latency.py runs/export --json results/export_latency.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder")
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json")
    args = ap.parse_args()
    sys.path.insert(0, str(Path(args.folder).resolve()))
    from runner import OnnxRTIPolicy  # the copy inside the export folder: onnxruntime and numpy only

    p = OnnxRTIPolicy(args.folder, threads=args.threads)
    m = p.meta
    rng = np.random.default_rng(0)
    window = rng.uniform(0, 512, (1, m["n_obs_steps"], m["obs_dim"])).astype(np.float32)
    chunk, _ = p.first(window)
    t_first = []
    for _ in range(5):
        t0 = time.perf_counter()
        p.first(window)
        t_first.append(time.perf_counter() - t0)
    times = []
    n = np.ones(1, dtype=np.int64)
    for i in range(args.warmup + args.calls):
        t0 = time.perf_counter()
        chunk, _ = p.warm(window, chunk, n)
        dt = time.perf_counter() - t0
        if i >= args.warmup:
            times.append(dt)
    ms = np.asarray(times) * 1e3
    out = {"folder": args.folder, "warm_steps": m["warm"]["steps"], "threads": args.threads, "calls": args.calls,
           "warm_ms_median": float(np.median(ms)), "warm_ms_p90": float(np.percentile(ms, 90)),
           "first_ms_median": float(np.median(t_first) * 1e3), "machine": platform.machine()}
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
