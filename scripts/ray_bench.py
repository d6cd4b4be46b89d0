"""Local pool vs Ray on the same sweep (issue 32): wall time, overhead per task, and a two-node cluster on loopback.

The sweep is the quick start's comparison (scripts/main.sh: the bundled Push-T policy, the default rows but
'DDPM-100, 1 action', 20 seeds), its rollouts only (the latency columns are timed in the driver either way). It runs
on the local pool of --workers processes, then on a local Ray instance of --workers CPUs, then (--two-node) on a
cluster of two Ray nodes started on this machine (`ray start --head` and `ray start --address`, --workers / 2 CPUs
each); every run's per-episode results must equal the local pool's. Figures: each sweep's wall time (the pool's and
Ray's first include starting their worker processes, which import torch and load the policy; Ray's second runs on
warm workers), Ray's start, the overhead Ray adds per task on warm workers (an empty task's round trip: submit,
schedule, return), and (Ray's first wall time - the pool's) / tasks, the start-up difference spread over the tasks.

  python scripts/ray_bench.py --two-node --out results/ray_bench.json          # the full run (quiet machine)
  python scripts/ray_bench.py --episodes 2 --max-steps 20 --only 'DDIM-3 cold, 1 action' --two-node   # a check
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rtidp.checkout import bundled_checkpoint
from rtidp.evaluate.compare import default_rows, row_cells
from rtidp.evaluate.executors import LocalExecutor, RayExecutor, import_ray
from rtidp.evaluate.sweep import run_sweep
from rtidp.interop import load_policy_any
from rtidp.paths import write_atomic

PORT = 6391  # the loopback head's GCS port (not Ray's default, so a cluster already running here is left alone)


def per_episode(summaries) -> list:
    return [[(e["seed"], e["score"], e["success"], e["steps"]) for e in s.episodes] for s in summaries]


def timed_sweep(cells, executor) -> tuple[float, list]:
    t0 = time.perf_counter()
    out = run_sweep(cells, executor, desc=executor.name)
    return time.perf_counter() - t0, out


def empty_round_trip_ms(ray, n: int = 200) -> float:
    """Median round trip of an empty task (submit, schedule on a warm worker, return), one at a time."""
    noop = ray.remote(lambda: None)
    ray.get(noop.remote())
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        ray.get(noop.remote())
        times.append(time.perf_counter() - t0)
    return sorted(times)[n // 2] * 1e3


def start_node(*args: str) -> subprocess.Popen:
    """`ray start --block ...` as a child process: its node lives while it runs and ends with it."""
    exe = shutil.which("ray", path=str(Path(sys.executable).parent)) or "ray"
    return subprocess.Popen([exe, "start", "--block", "--disable-usage-stats", "--node-ip-address=127.0.0.1", *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def wait_for(check, what: str, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while not check():
        if time.monotonic() - t0 > timeout:
            raise SystemExit(f"error: {what} not up after {timeout:.0f} s")
        time.sleep(0.5)


def port_open(port: int) -> bool:
    import socket

    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def two_node_run(ray, cells, each: int) -> tuple[int, float, list]:
    """The sweep on a head and a second node, both on loopback, `each` CPUs apiece; the nodes end after it."""
    nodes = [start_node("--head", f"--port={PORT}", f"--num-cpus={each}", "--include-dashboard=false")]
    try:
        wait_for(lambda: port_open(PORT), "the head node")
        nodes.append(start_node(f"--address=127.0.0.1:{PORT}", f"--num-cpus={each}"))
        ex = RayExecutor(address=f"127.0.0.1:{PORT}")
        ex.connect()
        wait_for(lambda: sum(n["Alive"] for n in ray.nodes()) == 2, "the second node")
        wall, out = timed_sweep(cells, ex)
        alive = sum(n["Alive"] for n in ray.nodes())
        ray.shutdown()
        return alive, wall, out
    finally:
        for node in reversed(nodes):  # ours, by process: `ray stop` would end every Ray on this machine
            node.terminate()
            try:
                node.wait(timeout=60)
            except subprocess.TimeoutExpired:
                node.kill()
        current = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"  # left by a terminated head
        if current.is_file() and current.read_text().strip().endswith(f":{PORT}"):
            current.unlink()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=str(bundled_checkpoint()))
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed-start", type=int, default=100000)
    ap.add_argument("--max-steps", type=int, help="episode cap (default: the task's)")
    ap.add_argument("--workers", type=int, default=2, help="pool processes; Ray CPUs (split over two nodes)")
    ap.add_argument("--skip", action="append", default=["DDPM-100, 1 action"], help="rows left out (repeatable)")
    ap.add_argument("--only", action="append", default=[], help="run only these rows (repeatable)")
    ap.add_argument("--two-node", action="store_true", help="also a two-node Ray cluster on loopback")
    ap.add_argument("--out", help="JSON file of the figures")
    args = ap.parse_args()
    ray = import_ray()
    policy = load_policy_any(args.checkpoint)
    rows = [r for r in default_rows(None, policy.cfg) if r.name not in args.skip and (not args.only or r.name in args.only)]
    if not rows:
        raise SystemExit("error: no row left to run")
    cells = row_cells(args.checkpoint, rows, args.episodes, args.seed_start, args.workers, args.max_steps)
    tasks = sum(-(-c.n_episodes // c.batch) for c in cells)
    res = {"machine": f"{platform.machine()} {platform.processor()}".strip(), "cpus": os.cpu_count(),
           "load_average_at_start": os.getloadavg(), "ray": ray.__version__, "rows": [r.name for r in rows],
           "episodes": args.episodes, "max_steps": args.max_steps, "workers": args.workers, "tasks": tasks,
           "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])}
    print(f"{len(rows)} rows x {args.episodes} episodes = {tasks} tasks of {cells[0].batch} episodes", flush=True)

    res["local_s"], reference = timed_sweep(cells, LocalExecutor(args.workers))
    reference = per_episode(reference)

    t0 = time.perf_counter()
    ray.init(address="local", num_cpus=args.workers, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
    res["ray_init_s"] = time.perf_counter() - t0
    res["ray_s"], out = timed_sweep(cells, RayExecutor())
    res["ray_equal"] = per_episode(out) == reference
    res["ray_s_again"], out = timed_sweep(cells, RayExecutor())  # warm workers: their torch and policies loaded
    res["ray_equal_again"] = per_episode(out) == reference
    res["empty_task_ms"] = empty_round_trip_ms(ray)
    ray.shutdown()
    res["ray_minus_local_per_task_s"] = (res["ray_s"] - res["local_s"]) / tasks

    if args.two_node:
        res["two_node_nodes"], res["two_node_s"], out = two_node_run(ray, cells, max(1, args.workers // 2))
        res["two_node_equal"] = per_episode(out) == reference
    print(json.dumps(res, indent=2))
    if args.out:
        write_atomic(args.out, json.dumps(res, indent=2) + "\n")
    equal = [res[k] for k in ("ray_equal", "ray_equal_again", "two_node_equal") if k in res]
    return 0 if all(equal) else 1


if __name__ == "__main__":
    sys.exit(main())
