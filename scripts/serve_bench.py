"""Serve benchmark: N concurrent Push-T sessions against `rtidp serve` on loopback, each at a fixed control rate.

For each configuration a fresh `rtidp serve` process is started (its own port), the sessions connect and run their
episodes in threads of this process (one Push-T env each, `--rate-hz` wall clock), then the server gets SIGTERM.
Configurations: `sync` (openpi's unmodified WebsocketClientPolicy, asking for the next chunk only when the current one
has run out; the server's defaults: requests queued while it is busy denoised as one batch), `sync-alone` (the same
with --max-batch 1: every request alone), `sync-batch` (with --batch-window-ms), `async`, `async-alone`, `async-batch`
(rtidp's PolicyClient in async mode, Real-Time Chunking's inference-delay handling); and `overhead` (one session,
back-to-back requests, no env: round trip minus the server's infer_ms at batch 1). Reported per configuration: each session's
score (max reward per episode), client round trip p50 / p99 and server infer_ms p50 / p99 of the warm requests (an
episode's first, a full denoise the robot awaits at rest, is reported apart), deadline misses (control ticks after
an episode's first that ended after the next was due), dropped actions and stalls (async), server memory before /
after the timed traffic.

  python scripts/serve_bench.py --sessions 16 --configs sync,sync-alone,sync-batch,async,overhead \
      --out results/serve/bench.json
  python scripts/serve_bench.py --sessions 2 --max-steps 40 --warmup-steps 8 --configs sync,async,overhead \
      --overhead-calls 30 --server-arg=--backend --server-arg=eager --out results/serve/tiny_eager.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from collections import deque
from pathlib import Path

import numpy as np
from tqdm import tqdm

CONFIGS = ("sync", "sync-alone", "sync-batch", "async", "async-alone", "async-batch", "overhead")


def cpu_name() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
        return re.search(r"model name\s*:\s*(.+)", text).group(1).strip()  # type: ignore[union-attr]
    except (OSError, AttributeError):
        return platform.processor() or "unknown"


def rss_mb(pid: int) -> float:
    text = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"VmRSS:\s+(\d+)", text).group(1)) / 1024  # type: ignore[union-attr]


def pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


class Server:
    """`rtidp serve` in a child process on a free loopback port."""

    def __init__(self, args: argparse.Namespace, window_ms: float, max_batch: int) -> None:
        cmd = [sys.executable, "-m", "rtidp.cli", "serve", *([args.checkpoint] if args.checkpoint else []),
               "--port", "0", "--seed", str(args.seed), "--batch-window-ms", str(window_ms),
               "--max-batch", str(max_batch), *args.server_arg]
        self.cmd = cmd
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()  # type: ignore[union-attr]
        found = re.search(r"ws://[\d.]+:(\d+)", line)
        if not found:
            self.proc.kill()
            raise RuntimeError(f"rtidp serve did not start: {line!r}")
        self.banner = line.strip()
        self.url = f"ws://127.0.0.1:{found.group(1)}"
        with urllib.request.urlopen(f"http://127.0.0.1:{found.group(1)}/healthz", timeout=10) as r:
            assert r.status == 200

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(60)


class OpenpiChunks:
    """openpi's synchronous use: infer() only when the chunk has run out, with the observations since the previous
    request (up to n_obs_steps), `reset` on an episode's first."""

    def __init__(self, url: str) -> None:
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        from rtidp.serve.client import RequestLog

        self.log_type = RequestLog
        self.client = WebsocketClientPolicy(url)
        self.n_obs = int(self.client.get_server_metadata()["n_obs_steps"])
        self.requests: list = []
        self.dropped = self.stalls = 0
        self.reset()

    def reset(self) -> None:
        self.history: deque = deque(maxlen=self.n_obs)
        self.queue: list = []
        self.first = True

    def select_action(self, obs: np.ndarray) -> np.ndarray:
        self.history.append(np.asarray(obs, dtype=np.float32))
        if not self.queue:
            first, msg = self.first, {"obs": np.stack(self.history), **({"reset": True} if self.first else {})}
            self.first = False
            t0 = time.perf_counter()
            reply = self.client.infer(msg)
            timing = reply["server_timing"]
            self.requests.append(self.log_type(time.perf_counter() - t0, float(timing["infer_ms"]),
                                               int(timing["batch"]), first))
            self.queue = list(reply["actions"])
        return self.queue.pop(0)

    def close(self) -> None:
        self.client._ws.close()


def make_client(kind: str, url: str, rate_hz: float):
    if kind.startswith("sync"):
        return OpenpiChunks(url)
    from rtidp.serve import PolicyClient

    return PolicyClient(url, mode="async", rate_hz=rate_hz)


def run_session(kind: str, url: str, seeds: list[int], args: argparse.Namespace, out: dict, bar: tqdm | None,
                warmup: bool) -> None:
    """One session's episodes at the control rate; its figures into `out`."""
    from rtidp.envs.registry import make_env

    client = make_client(kind, url, args.rate_hz)
    period, scores, misses, all_ticks = 1.0 / args.rate_hz, [], 0, 0
    try:
        for seed in seeds:
            env = make_env("pusht_state", start="dp", max_episode_steps=args.warmup_steps if warmup else args.max_steps)
            obs, _ = env.reset(seed=seed)
            client.reset()
            best, done, t_next, ticks = 0.0, False, time.perf_counter(), 0
            while not done:
                action = client.select_action(obs)
                obs, reward, terminated, truncated, _ = env.step(action)
                best, done = max(best, float(reward)), terminated or truncated
                t_next += period
                late = time.perf_counter() - t_next
                if late > 0:
                    misses += int(ticks > 0)  # the robot starts at rest, awaiting the episode's full denoise
                    t_next = time.perf_counter()  # the robot acts late, then keeps its period from there
                else:
                    time.sleep(-late)
                ticks += 1
                if bar is not None:
                    bar.update(1)
            scores.append(best)
            all_ticks += ticks
            env.close()
    finally:
        client.close()
    warm = [r for r in client.requests if not r.first]
    out.update(scores=scores, misses=misses, ticks=all_ticks, round_trips_ms=[1000 * r.round_trip_s for r in warm],
               server_ms=[r.infer_ms for r in warm], batches=[r.batch for r in warm],
               first_ms=[1000 * r.round_trip_s for r in client.requests if r.first], dropped=client.dropped,
               stalls=client.stalls)


def run_sessions(kind: str, url: str, args: argparse.Namespace, warmup: bool) -> list[dict]:
    results: list[dict] = [{} for _ in range(args.sessions)]
    steps = args.sessions * (1 if warmup else args.episodes) * (args.warmup_steps if warmup else args.max_steps)
    bar = None if warmup else tqdm(total=steps, desc=kind, unit="step", file=sys.stderr)
    threads = []
    for i in range(args.sessions):
        seeds = [args.seed_start + i * args.episodes + e for e in range(1 if warmup else args.episodes)]
        threads.append(threading.Thread(target=run_session, args=(kind, url, seeds, args, results[i], bar, warmup)))
        threads[-1].start()
        time.sleep(1.0 / args.rate_hz / max(1, args.sessions))  # spread the sessions over one control period
    for t in threads:
        t.join()
    if bar is not None:
        bar.close()
    missing = [i for i, r in enumerate(results) if "scores" not in r]
    if missing:
        raise RuntimeError(f"sessions {missing} failed (see the traceback above)")
    return results


def overhead(url: str, calls: int) -> dict:
    """Back-to-back requests of one session at batch 1: round trip minus the server's own infer_ms."""
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    client = WebsocketClientPolicy(url)
    rng = np.random.default_rng(0)
    n = int(client.get_server_metadata()["n_obs_steps"])
    client.infer({"obs": rng.uniform(0, 500, (1, 20)).astype(np.float32), "reset": True})
    diffs, rtts, server = [], [], []
    for _ in tqdm(range(calls), desc="overhead", unit="call", file=sys.stderr):
        t0 = time.perf_counter()
        reply = client.infer({"obs": rng.uniform(0, 500, (n, 20)).astype(np.float32)})
        rtt = 1000 * (time.perf_counter() - t0)
        rtts.append(rtt)
        diffs.append(rtt - float(reply["server_timing"]["infer_ms"]))
        server.append(float(reply["server_timing"]["total_ms"]) - float(reply["server_timing"]["infer_ms"]))
    client._ws.close()
    return {"calls": calls, "overhead_ms_p50": pct(diffs, 50), "overhead_ms_p99": pct(diffs, 99),
            "server_overhead_ms_p50": pct(server, 50), "server_overhead_ms_p99": pct(server, 99),
            "round_trip_ms_p50": pct(rtts, 50)}


def summary(kind: str, sessions: list[dict]) -> dict:
    scores = [s for r in sessions for s in r["scores"]]
    rtts = [x for r in sessions for x in r["round_trips_ms"]]
    infer = [x for r in sessions for x in r["server_ms"]]
    batches = [x for r in sessions for x in r["batches"]]
    first = [x for r in sessions for x in r["first_ms"]]
    return {"config": kind, "sessions": len(sessions), "episodes": len(scores), "score_mean": float(np.mean(scores)),
            "score_sem": float(np.std(scores) / np.sqrt(len(scores))), "success_rate": float(np.mean(np.array(scores) >= 1.0)),
            "round_trip_ms_p50": pct(rtts, 50), "round_trip_ms_p99": pct(rtts, 99), "infer_ms_p50": pct(infer, 50),
            "infer_ms_p99": pct(infer, 99), "requests": len(rtts), "batch_mean": float(np.mean(batches)) if batches else None,
            "first_request_ms_p50": pct(first, 50), "deadline_misses": sum(r["misses"] for r in sessions),
            "ticks": sum(r["ticks"] for r in sessions), "dropped": sum(r["dropped"] for r in sessions),
            "stalls": sum(r["stalls"] for r in sessions), "per_session_scores": [r["scores"] for r in sessions]}


def table(rows: list[dict]) -> str:
    def f(v: float | None, fmt: str = "{:.1f}") -> str:
        return "-" if v is None else fmt.format(v)

    lines = ["| config | sessions | score | round trip p50 / p99 ms | server infer_ms p50 / p99 | mean batch | "
             "deadline misses / ticks | dropped / stalls (async) | server MB before / after |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["config"] == "overhead":
            continue
        lines.append(f"| {r['config']} | {r['sessions']} | {r['score_mean']:.3f} ± {r['score_sem']:.3f} | "
                     f"{f(r['round_trip_ms_p50'])} / {f(r['round_trip_ms_p99'])} | {f(r['infer_ms_p50'])} / "
                     f"{f(r['infer_ms_p99'])} | {f(r['batch_mean'], '{:.2f}')} | {r['deadline_misses']} / {r['ticks']} | {r['dropped']} / {r['stalls']} | "
                     f"{r['rss_mb_before']:.0f} / {r['rss_mb_after']:.0f} |")
    for r in rows:
        if r["config"] == "overhead":
            lines.append(f"\nround-trip overhead at batch 1 (round trip - infer_ms, {r['calls']} calls): p50 "
                         f"{r['overhead_ms_p50']:.2f} ms, p99 {r['overhead_ms_p99']:.2f} ms")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--checkpoint", help="policy to serve (default: the bundled Push-T policy)")
    p.add_argument("--sessions", type=int, default=16, help="concurrent sessions")
    p.add_argument("--episodes", type=int, default=1, help="episodes per session")
    p.add_argument("--seed-start", type=int, default=100000, help="session i's episodes take seeds from seed_start + i * episodes")
    p.add_argument("--max-steps", type=int, default=300, help="Push-T episode cap")
    p.add_argument("--rate-hz", type=float, default=10.0, help="control rate of every session")
    p.add_argument("--seed", type=int, default=0, help="the server's --seed")
    p.add_argument("--batch-window-ms", type=float, default=10.0, help="the -batch configurations' window")
    p.add_argument("--warmup-steps", type=int, default=24,
                   help="untimed steps of every session before the timed episodes (compiles each batch size once)")
    p.add_argument("--overhead-calls", type=int, default=200, help="requests of the overhead configuration")
    p.add_argument("--configs", default="sync,sync-batch,async,overhead", help=f"comma-separated, of {', '.join(CONFIGS)}")
    p.add_argument("--server-arg", action="append", default=[],
                   help="an extra argument for `rtidp serve` (repeat), e.g. --server-arg=--backend --server-arg=graph")
    p.add_argument("--out", default="results/serve/bench.json", help="JSON of every figure")
    args = p.parse_args(argv)
    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    unknown = sorted(set(configs) - set(CONFIGS))
    if unknown or not configs:
        p.error(f"--configs: unknown {unknown}; expected some of {', '.join(CONFIGS)}")
    for name in ("sessions", "episodes", "max_steps", "warmup_steps", "overhead_calls"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if not (args.rate_hz > 0 and args.batch_window_ms >= 0):
        p.error("--rate-hz must be > 0 and --batch-window-ms >= 0")
    rows = []
    for kind in configs:
        server = Server(args, args.batch_window_ms if kind.endswith("-batch") else 0.0,
                        1 if kind.endswith("-alone") else max(1, args.sessions))
        print(server.banner, file=sys.stderr)
        try:
            if kind == "overhead":
                row = {"config": kind, **overhead(server.url, args.overhead_calls)}
            else:
                run_sessions(kind, server.url, args, warmup=True)
                before = rss_mb(server.proc.pid)
                row = summary(kind, run_sessions(kind, server.url, args, warmup=False))
                row.update(rss_mb_before=before, rss_mb_after=rss_mb(server.proc.pid))
        except BaseException:
            server.stop()
            raise
        row["server_exit"] = server.stop()
        row["server_command"] = " ".join(server.cmd[1:])
        rows.append(row)
    text = table(rows)
    print(text)
    out = {"machine": {"cpu": cpu_name(), "cores": os.cpu_count()}, "command": " ".join(sys.argv), "seeds": [
        args.seed_start, args.seed_start + args.sessions * args.episodes - 1], "rate_hz": args.rate_hz,
           "max_steps": args.max_steps, "batch_window_ms": args.batch_window_ms, "rows": rows,
           "local_eval": f"rtidp eval --sampler rti --episodes {args.sessions * args.episodes} --seed-start "
                         f"{args.seed_start} --max-steps {args.max_steps}", "table": text}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
