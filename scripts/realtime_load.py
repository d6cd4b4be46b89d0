"""Real-time execution under load: deadline misses and score of RTI at a fixed control rate, against DP.

Every condition runs `--episodes` Push-T episodes in groups of `--group` environments through
rtidp.control.realtime.RealTimeExecutor at `--rate` Hz (wall clock). Loads: none; "hog" (as many busy-loop
processes as cores, started before and stopped after the condition); "sleep" (every prediction made slower by
`--sleep-ms`). DP (DDPM-100) runs in the same executor (its 8-step plans cover several ticks while the next one
is computed); DP's synchronous score (8 actions, no clock) comes from `rtidp eval` on the same seeds.

  python scripts/realtime_load.py --out results/realtime
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from rtidp.checkout import set_checkout_defaults
from rtidp.control.controller import RTIController
from rtidp.control.realtime import RealTimeExecutor, RealTimeLog
from rtidp.envs.registry import default_max_steps, make_env
from rtidp.interop import load_policy_any
from rtidp.sampling.factory import SamplerSpec


def _hog(stop) -> None:  # type: ignore[no-untyped-def]
    x = 0
    while not stop.is_set():
        x = (x * 1103515245 + 12345) % 2**31


def run_condition(policy, spec: SamplerSpec, load: str, args: argparse.Namespace) -> dict:  # type: ignore[no-untyped-def]
    ctl = RTIController.from_policy(policy, spec, backend=args.backend, generator=torch.Generator().manual_seed(args.seed_start))
    ctl.select_action(torch.zeros(args.group, policy.cfg.model.obs_dim))  # jit traces and compiled graphs built off the clock
    ctl.select_action(torch.zeros(args.group, policy.cfg.model.obs_dim))
    ex = RealTimeExecutor(ctl, args.rate, extra_latency_s=args.sleep_ms / 1e3 if load == "sleep" else 0.0)
    stop = mp.Event()
    hogs = [mp.Process(target=_hog, args=(stop,), daemon=True) for _ in range(os.cpu_count() or 1)] if load == "hog" else []
    for h in hogs:
        h.start()
    seeds = list(range(args.seed_start, args.seed_start + args.episodes))
    total = RealTimeLog()
    max_steps = default_max_steps(policy.cfg.task)
    t0 = time.perf_counter()
    try:
        for i in tqdm(range(0, len(seeds), args.group), desc=f"{spec.label} / {load}", unit="group"):
            group = seeds[i : i + args.group]
            envs = [make_env(policy.cfg.task, start="dp", max_episode_steps=max_steps) for _ in group]
            log = ex.run(envs, group, max_steps)
            for e in envs:
                e.close()
            total.scores += log.scores
            total.successes += log.successes
            total.latencies_s += log.latencies_s
            for k in ("missed", "predictions", "ticks", "overruns", "stale_ticks"):
                setattr(total, k, getattr(total, k) + getattr(log, k))
    finally:
        stop.set()
        for h in hogs:
            h.join()
        ex.close()
    lat = np.asarray(total.latencies_s) * 1e3
    return {
        "sampler": spec.label, "load": load, "episodes": len(total.scores), "seed_start": args.seed_start,
        "score_mean": float(np.mean(total.scores)), "score_std": float(np.std(total.scores)),
        "success_rate": float(np.mean(total.successes)),
        "deadline_miss_rate": total.missed / max(1, total.predictions), "predictions": total.predictions,
        "stale_tick_rate": total.stale_ticks / max(1, total.ticks), "tick_overrun_rate": total.overruns / max(1, total.ticks),
        "pred_ms_median": float(np.median(lat)), "pred_ms_p90": float(np.percentile(lat, 90)),
        "pred_ms_p99": float(np.percentile(lat, 99)), "pred_ms_max": float(lat.max()),
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="checkpoints/pusht_state.safetensors")
    ap.add_argument("--rate", type=float, default=10.0, help="control rate in Hz (Push-T: 10)")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--group", type=int, default=25, help="environments run side by side per executor")
    ap.add_argument("--seed-start", type=int, default=100000)
    ap.add_argument("--loads", default="none,hog,sleep")
    ap.add_argument("--dp-loads", default="none", help="loads DP runs under (its predictions miss every deadline anyway)")
    ap.add_argument("--sleep-ms", type=float, default=80.0, help="the 'sleep' load: added to every prediction")
    ap.add_argument("--samplers", default="rti,closed,dp",
                    help="rti (rtidp's default: chunked warm start), closed (SamplerSpec.closed_loop(), one action per prediction), dp (DDPM-100)")
    ap.add_argument("--backend", default="graph")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="results/realtime")
    args = ap.parse_args()
    set_checkout_defaults()
    torch.set_num_threads(args.threads)
    policy = load_policy_any(args.checkpoint)
    specs = {"rti": SamplerSpec.default(), "closed": SamplerSpec.closed_loop(), "dp": SamplerSpec("ddpm")}
    rows = []
    for name in args.samplers.split(","):
        for load in (args.loads.split(",") if name != "dp" else args.dp_loads.split(",")):
            rows.append(run_condition(policy, specs[name], load, args))
            print(json.dumps(rows[-1]), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"args": vars(args), "machine": f"{platform.machine()}, {os.cpu_count()} cores", "torch": torch.__version__}
    (out / "realtime.json").write_text(json.dumps({**meta, "rows": rows}, indent=1) + "\n")
    lines = [f"Push-T, `{args.checkpoint}`, {args.episodes} episodes per row (seeds {args.seed_start}..), groups of "
             f"{args.group} environments, {args.rate:g} Hz wall clock, backend {args.backend}, {args.threads} torch threads, "
             f"{meta['machine']}. Loads: none; hog = {os.cpu_count()} busy-loop processes; sleep = +{args.sleep_ms:g} ms per "
             f"prediction. Command: `python scripts/realtime_load.py {' '.join(sys.argv[1:])}`", "",
             "| sampler | load | score | success | deadline misses | stale ticks | pred ms median | p90 | p99 | max |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['sampler']} | {r['load']} | {r['score_mean']:.3f} ± {r['score_std']:.3f} | {r['success_rate']:.2f} | "
                     f"{r['deadline_miss_rate']:.3f} | {r['stale_tick_rate']:.3f} | {r['pred_ms_median']:.1f} | "
                     f"{r['pred_ms_p90']:.1f} | {r['pred_ms_p99']:.1f} | {r['pred_ms_max']:.1f} |")
    (out / "README.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
