"""Why do Can episodes fail? Roll out a sampler and sort every episode by how far it got.

Per episode: whether the gripper ever closed, how high the can was lifted, how often the executed
gripper command flipped, and the result. Categories, in order:
  success; no-close (the gripper never closed); missed (closed, can lifted < 2 cm);
  in-bin (the can ends in its bin but the gripper never leaves it, which robosuite's check requires);
  elsewhere (lifted >= 2 cm, ends outside its bin).
Diagnostic only (not part of the results table); e.g.
  python scripts/can_failure_modes.py --checkpoint checkpoints/can_scale.safetensors --sampler rti --rti-steps 2,1,0 \
      --json results/robomimic_can/failure_modes/rti_scale_2-1-0.json
  python scripts/can_failure_modes.py --summarise results/robomimic_can/failure_modes   # -> README.md there
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rtidp.evaluate.rollout import EvalConfig, run_group
from rtidp.model.checkpoint import load_policy
from rtidp.control import RTIController
from rtidp.sampling.factory import SamplerSpec

LIFT_M = 0.02
CAN_Z, CAN_TO_EEF = 2, slice(7, 10)  # indices in the can_lowdim observation (Can_pos first, then Can_quat, ...)


CATEGORIES = ("success", "no-close", "missed", "in-bin", "elsewhere")
HEADER = """# Can: how episodes fail

Written by `python scripts/can_failure_modes.py --summarise results/robomimic_can/failure_modes` from the run JSONs
beside this file (each made by the same script; its arguments are stored in the JSON). Machine: x86_64 CPU, 2 cores.
Seeds 300000.. are used by neither the step-list search (200000..) nor the results table (100000..).
Categories: see the script's docstring; "in-bin" episodes end with the can in its bin but the gripper still at it
(robosuite's success check needs it gone). "not split": runs made before in-bin and elsewhere were told apart.
A flip is a sign change of the executed gripper command. Runs that name runs/can{,_scale}/policy.safetensors used
files byte-identical to checkpoints/can{,_scale}.safetensors.

"""


def episode_category(success: bool, closed: bool, lift: float, in_bin: bool) -> str:
    """The first of CATEGORIES that describes the episode."""
    if success:
        return "success"
    if not closed:
        return "no-close"
    if lift < LIFT_M:
        return "missed"
    return "in-bin" if in_bin else "elsewhere"


class CanTrace:
    """An EpisodeObserver recording, per episode, the executed gripper commands, the can's lift and where it ends."""

    def __init__(self, n: int) -> None:
        self.last = [np.zeros(0)] * n
        self.z0, self.lift, self.close_dist = np.zeros(n), np.zeros(n), np.full(n, np.nan)
        self.grip: list[list[float]] = [[] for _ in range(n)]
        self.in_bin = [False] * n

    def start(self, i: int, obs: np.ndarray) -> None:
        self.last[i], self.z0[i] = obs, obs[CAN_Z]

    def step(self, i: int, action: np.ndarray, obs: np.ndarray) -> None:
        if np.isnan(self.close_dist[i]) and action[-1] > 0:
            self.close_dist[i] = np.linalg.norm(self.last[i][CAN_TO_EEF])
        self.grip[i].append(float(action[-1]))
        self.lift[i] = max(self.lift[i], obs[CAN_Z] - self.z0[i])
        self.last[i] = obs

    def finish(self, i: int, env: Any) -> None:
        self.in_bin[i] = not env.sim_env.not_in_bin(self.last[i][:3], env.sim_env.object_id)


def run(args: argparse.Namespace, seeds: list[int]) -> list[dict]:
    """Roll out one episode per seed side by side (one batched policy call per decision) and describe each."""
    torch.set_num_threads(1)
    policy = load_policy(args.checkpoint)
    spec = SamplerSpec(args.sampler, args.num_inference_steps, tuple(int(k) for k in args.rti_steps.split(",")),
                       guess=args.guess, clip_factor=args.clip_factor)
    controller = RTIController.from_policy(policy, spec, args.n_action_steps)
    cfg = EvalConfig(checkpoint=args.checkpoint, sampler=spec, n_episodes=len(seeds), seed_start=seeds[0],
                     max_steps=args.max_steps, n_action_steps=args.n_action_steps)
    trace = CanTrace(len(seeds))
    res = run_group(policy, controller, seeds, cfg, latency_warmed_up=True, observer=trace)
    out = []
    for i, e in enumerate(res.episodes):
        g = np.sign(np.asarray(trace.grip[i]))
        closed = bool((g > 0).any())
        d = trace.close_dist[i]
        out.append({"seed": e.seed, "success": e.success, "steps": e.steps, "closed": closed,
                    "lift_m": round(float(trace.lift[i]), 4), "gripper_flips": int((np.diff(g) != 0).sum()),
                    "first_close_dist_m": None if np.isnan(d) else round(float(d), 4),
                    "category": episode_category(e.success, closed, float(trace.lift[i]), trace.in_bin[i])})
    return out


def _run(job: tuple[argparse.Namespace, list[int]]) -> list[dict]:
    return run(*job)


def policy_name(checkpoint: str) -> str:
    """'can' for checkpoints/can.safetensors and for runs/can/policy.safetensors alike."""
    p = Path(checkpoint)
    return p.parent.name if p.stem == "policy" else p.stem


def row(summary: dict) -> str:
    """One markdown row: what ran and how its episodes ended."""
    a, eps = summary["args"], summary["episodes"]
    spec = SamplerSpec(a["sampler"], a["num_inference_steps"], tuple(int(k) for k in a["rti_steps"].split(",")),
                       guess=a.get("guess", "raw"), clip_factor=a["clip_factor"])
    label = "DP (DDPM-100)" if a["sampler"] == "ddpm" and not a["num_inference_steps"] else spec.label
    k = spec.rti_steps[0]
    if a["sampler"] == "rti" and len(spec.rti_steps) > 3 and list(spec.rti_steps) == list(range(k, -1, -1)):
        label = label.replace(",".join(map(str, spec.rti_steps)), f"{k}..0")
    counts = {c: sum(e["category"] == c for e in eps) for c in CATEGORIES}
    legacy = sum(e["category"] == "lifted" for e in eps)  # runs made before in-bin/elsewhere were told apart
    placed = f"{legacy} (not split)" if legacy else f"{counts['in-bin'] + counts['elsewhere']} ({counts['in-bin']} / {counts['elsewhere']})"
    flips = np.array([e["gripper_flips"] for e in eps])
    seeds = f"{a['seed_start']}..{a['seed_start'] + len(eps) - 1}"
    return (f"| {policy_name(a['checkpoint'])} | {label} | {a['n_action_steps']} | {seeds} | "
            f"{counts['success'] / len(eps):.2f} | {counts['no-close']} | {counts['missed']} | {placed} | "
            f"{flips.mean():.1f} (median {np.median(flips):.0f}) |")


def summarise(folder: Path) -> str:
    """A markdown table of every run saved in `folder`."""
    runs = [json.loads(f.read_text()) for f in sorted(folder.glob("*.json"))]
    if not runs:
        raise SystemExit(f"no run JSONs in {folder}")
    head = ("| policy | sampler | actions/pred | seeds | success | no-close | missed | lifted, failed (in-bin / elsewhere) | "
            "gripper flips/episode |\n|---|---|---:|---|---:|---:|---:|---|---|\n")
    runs.sort(key=lambda r: (policy_name(r["args"]["checkpoint"]), r["args"]["sampler"] != "ddpm", row(r)))
    return head + "\n".join(row(r) for r in runs) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint")
    ap.add_argument("--summarise", type=Path, metavar="FOLDER", help="write FOLDER/README.md from its run JSONs")
    ap.add_argument("--sampler", choices=("ddpm", "ddim", "rti"), default="rti")
    ap.add_argument("--num-inference-steps", type=int)
    ap.add_argument("--rti-steps", default="2,1,0")
    ap.add_argument("--guess", choices=("raw", "renoise"), default="raw")
    ap.add_argument("--clip-factor", type=float)
    ap.add_argument("--n-action-steps", type=int, default=1)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed-start", type=int, default=300000)
    ap.add_argument("--max-steps", type=int, default=400)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    from rtidp.cli import set_checkout_defaults

    set_checkout_defaults()
    if args.summarise:
        (args.summarise / "README.md").write_text(HEADER + summarise(args.summarise))
        print((args.summarise / "README.md").read_text())
        return
    if not args.checkpoint or not Path(args.checkpoint).is_file():
        raise SystemExit(f"checkpoint not found: {args.checkpoint}")
    seeds = list(range(args.seed_start, args.seed_start + args.episodes))
    per = -(-len(seeds) // args.workers)
    jobs = [(args, seeds[i : i + per]) for i in range(0, len(seeds), per)]
    print(f"{len(seeds)} episodes in {len(jobs)} worker(s); 20 episodes take 1.5-3 min with RTI, "
          "about 12 min with DP at 1 action", flush=True)
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(len(jobs)) as pool:
        eps = [e for part in pool.map(_run, jobs) for e in part]
    counts = {c: sum(e["category"] == c for e in eps) for c in CATEGORIES}
    summary = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
               "categories": counts, "success_rate": counts["success"] / len(eps),
               "mean_gripper_flips": float(np.mean([e["gripper_flips"] for e in eps])),
               "wall_s": round(time.perf_counter() - t0, 1), "episodes": eps}
    print(json.dumps({k: v for k, v in summary.items() if k != "episodes"}, indent=1))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=1) + "\n")


if __name__ == "__main__":
    main()
