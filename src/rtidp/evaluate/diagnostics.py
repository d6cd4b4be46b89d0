"""Why do Can episodes fail? Roll out a sampler and sort every episode by how far it got.

Per episode: whether the gripper ever closed, how high the can was lifted, how often the executed
gripper command flipped, and the result. Categories, in order:
  success; no-close (the gripper never closed); missed (closed, can lifted < 2 cm);
  in-bin (the can ends in its bin but the gripper never leaves it, which robosuite's check requires);
  elsewhere (lifted >= 2 cm, ends outside its bin).
The rollouts are rtidp.evaluate.rollout.run_group's, watched by a CanTrace (an EpisodeObserver);
`summarise` tables the run JSONs scripts/can_failure_modes.py writes. Diagnostic only, not a score.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from rtidp.sampling.factory import SamplerSpec
from rtidp.validate import int_list, positive_int

LIFT_M = 0.02  # a lift below 2 cm counts as a missed grasp
CAN_Z, CAN_TO_EEF = 2, slice(7, 10)  # indices in the can_lowdim observation (Can_pos first, then Can_quat, ...)

CATEGORIES = ("success", "no-close", "missed", "in-bin", "elsewhere")
def parse_step_text(steps: str | Sequence[int]) -> tuple[int, ...]:
    """'2,1,0' (as the script's --rti-steps and its stored arguments hold it) or a list -> (2, 1, 0)."""
    return int_list(steps) if isinstance(steps, str) else tuple(int(k) for k in steps)


@dataclass(frozen=True)
class DiagnosticSettings:
    """One diagnostic run: the policy, its sampler, the seeds and how the episodes are spread over workers."""

    checkpoint: str
    sampler: str = "rti"
    num_inference_steps: int | None = None
    rti_steps: tuple[int, ...] = (2, 1, 0)
    guess: str = "raw"
    clip_factor: float | None = None
    n_action_steps: int = 1
    episodes: int = 20
    seed_start: int = 300000  # used by neither the step-list search (200000..) nor the results (100000..)
    max_steps: int = 400
    workers: int = 2

    def __post_init__(self) -> None:
        object.__setattr__(self, "rti_steps", parse_step_text(self.rti_steps))
        self.spec()  # validates the sampler fields
        for name in ("n_action_steps", "episodes", "max_steps", "workers"):
            positive_int(f"{name} (--{name.replace('_', '-')})", getattr(self, name))

    @classmethod
    def from_args(cls, args: Any) -> "DiagnosticSettings":
        """From the script's arguments (any object with the fields as attributes; extra ones are ignored)."""
        names = cls.__dataclass_fields__
        return cls(**{k: getattr(args, k) for k in names if hasattr(args, k)})

    def spec(self) -> SamplerSpec:
        return sampler_of(self.sampler, self.num_inference_steps, self.rti_steps, self.guess, self.clip_factor)

    def seeds(self) -> list[int]:
        return list(range(self.seed_start, self.seed_start + self.episodes))


def sampler_of(kind: str, num_inference_steps: int | None, rti_steps: Sequence[int], guess: str,
               clip_factor: float | None) -> SamplerSpec:
    """The script's sampler arguments as a spec (its RTI runs execute `n_action_steps` actions, one by default)."""
    if kind != "rti":
        return SamplerSpec(kind, num_inference_steps)
    return SamplerSpec(kind, num_inference_steps, tuple(rti_steps), guess=guess, clip_factor=clip_factor, execute="one")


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

    def step(self, i: int, action: np.ndarray, obs: np.ndarray, reward: float = 0.0) -> None:
        if np.isnan(self.close_dist[i]) and action[-1] > 0:
            self.close_dist[i] = np.linalg.norm(self.last[i][CAN_TO_EEF])
        self.grip[i].append(float(action[-1]))
        self.lift[i] = max(self.lift[i], obs[CAN_Z] - self.z0[i])
        self.last[i] = obs

    def finish(self, i: int, env: Any) -> None:
        self.in_bin[i] = not env.sim_env.not_in_bin(self.last[i][:3], env.sim_env.object_id)


def run(settings: "DiagnosticSettings | Any", seeds: list[int]) -> list[dict[str, Any]]:
    """Roll out one episode per seed side by side (one batched policy call per decision) and describe each.

    `settings` may also be the script's parsed arguments (read through DiagnosticSettings.from_args)."""
    from rtidp.control import RTIController
    from rtidp.evaluate.rollout import EvalConfig, run_group
    from rtidp.model.checkpoint import load_policy

    s = settings if isinstance(settings, DiagnosticSettings) else DiagnosticSettings.from_args(settings)
    torch.set_num_threads(1)
    policy = load_policy(s.checkpoint)
    spec = s.spec()
    controller = RTIController.from_policy(policy, spec, s.n_action_steps)
    cfg = EvalConfig(checkpoint=s.checkpoint, sampler=spec, n_episodes=len(seeds), seed_start=seeds[0],
                     max_steps=s.max_steps, n_action_steps=s.n_action_steps)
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


def _run_job(job: tuple[DiagnosticSettings, list[int]]) -> list[dict[str, Any]]:
    return run(*job)


def seed_groups(settings: DiagnosticSettings) -> list[list[int]]:
    """The seeds split into one group per worker (fewer when there are fewer episodes)."""
    seeds = settings.seeds()
    per = -(-len(seeds) // settings.workers)
    return [seeds[i : i + per] for i in range(0, len(seeds), per)]


def diagnose(settings: DiagnosticSettings) -> dict[str, Any]:
    """Every episode described, plus the counts per category, success rate, mean flips and wall time.

    One group runs in this process (its torch thread count is restored after); more go to a spawn pool."""
    groups = seed_groups(settings)
    t0 = time.perf_counter()
    if len(groups) == 1:
        threads = torch.get_num_threads()
        try:
            eps = run(settings, groups[0])
        finally:
            torch.set_num_threads(threads)
    else:
        with mp.get_context("spawn").Pool(len(groups)) as pool:
            eps = [e for part in pool.map(_run_job, [(settings, g) for g in groups]) for e in part]
    counts = {c: sum(e["category"] == c for e in eps) for c in CATEGORIES}
    return {"categories": counts, "success_rate": counts["success"] / len(eps),
            "mean_gripper_flips": float(np.mean([e["gripper_flips"] for e in eps])),
            "wall_s": round(time.perf_counter() - t0, 1), "episodes": eps}


def policy_name(checkpoint: str) -> str:
    """'can' for checkpoints/can.safetensors and for runs/can/policy.safetensors alike."""
    p = Path(checkpoint)
    return p.parent.name if p.stem == "policy" else p.stem


def row(summary: dict[str, Any]) -> str:
    """One markdown row: what ran and how its episodes ended."""
    a, eps = summary["args"], summary["episodes"]
    spec = sampler_of(a["sampler"], a["num_inference_steps"], parse_step_text(a["rti_steps"]), a.get("guess", "raw"),
                      a["clip_factor"])
    label = "DP (DDPM-100)" if a["sampler"] == "ddpm" and not a["num_inference_steps"] else spec.label
    k = spec.rti_steps[0] if spec.rti_steps else 0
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
    runs = [json.loads(f.read_text()) for f in sorted(Path(folder).glob("*.json"))]
    if not runs:
        raise FileNotFoundError(f"no run JSONs in {folder}")
    head = ("| policy | sampler | actions/pred | seeds | success | no-close | missed | lifted, failed (in-bin / elsewhere) | "
            "gripper flips/episode |\n|---|---|---:|---|---:|---:|---:|---|---|\n")
    runs.sort(key=lambda r: (policy_name(r["args"]["checkpoint"]), r["args"]["sampler"] != "ddpm", row(r)))
    return head + "\n".join(row(r) for r in runs) + "\n"
