"""Issue 16's study figures beside the scores: observation sensitivity and executed-action motion per row.

For every row of a rows file (the same file `rtidp compare --rows` scores): the observation-sensitivity
ratio of its warm start (rtidp.evaluate.sensitivity; RTI rows only) and, with --motion-episodes N, the
per-step change and jerk of the executed actions over N episodes, overall and near the goal
(rtidp.evaluate.motion). Scores come from `rtidp compare`, not from here.

  python scripts/rti_motion.py --rows configs/compare/pusht_rti_study.json --motion-episodes 25 --out results/rti_study/motion.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from rtidp.checkout import set_checkout_defaults
from rtidp.control.controller import RTIController
from rtidp.envs.registry import default_max_steps
from rtidp.evaluate.compare import load_rows
from rtidp.evaluate.motion import MotionTrace, summarise_motion
from rtidp.evaluate.rollout import EvalConfig, run_group
from rtidp.evaluate.sensitivity import observation_sensitivity
from rtidp.interop import load_policy_any


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", required=True)
    ap.add_argument("--checkpoint", default="checkpoints/pusht_state.safetensors")
    ap.add_argument("--pairs", type=int, default=32, help="observation pairs for the sensitivity ratio")
    ap.add_argument("--motion-episodes", type=int, default=0)
    ap.add_argument("--seed-start", type=int, default=300000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", required=True, help="markdown table; the JSON goes beside it")
    args = ap.parse_args()
    set_checkout_defaults()
    torch.set_num_threads(args.threads)
    policies: dict[str, object] = {}
    out = []
    for row in load_rows(args.rows):
        ckpt = row.checkpoint or args.checkpoint
        policy = policies.setdefault(ckpt, load_policy_any(ckpt))
        rec: dict = {"name": row.name, "n_action_steps": row.n_action_steps, "sampler": row.spec.to_dict()}
        if row.spec.kind == "rti":
            rec["sensitivity"] = observation_sensitivity(policy, row.spec, args.pairs, n_executed=row.n_action_steps)
        if args.motion_episodes:
            cfg = EvalConfig(ckpt, row.spec, n_episodes=args.motion_episodes, seed_start=args.seed_start,
                             n_action_steps=row.n_action_steps, workers=1, batch=args.motion_episodes,
                             max_steps=default_max_steps(policy.cfg.task))  # type: ignore[attr-defined]
            trace = MotionTrace(args.motion_episodes)
            ctl = RTIController.from_policy(policy, row.spec, row.n_action_steps)  # type: ignore[arg-type]
            group = run_group(policy, ctl, cfg.seeds(), cfg, True, observer=trace)  # type: ignore[arg-type]
            rec["motion"] = summarise_motion([trace.episode(i) for i in range(args.motion_episodes)])
            rec["score"] = sum(e.score for e in group.episodes) / len(group.episodes)
            rec["success"] = sum(e.success for e in group.episodes) / len(group.episodes)
        out.append(rec)
        print(json.dumps(rec), flush=True)
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.with_suffix(".json").write_text(json.dumps({"args": vars(args), "rows": out}, indent=1))
    lines = [f"Rows `{args.rows}`, policy `{args.checkpoint}`; sensitivity over {args.pairs} observation pairs from the "
             f"demonstrations; motion over {args.motion_episodes} episodes from seed {args.seed_start} (one batch). "
             f"Command: `python scripts/rti_motion.py --rows {args.rows} --motion-episodes {args.motion_episodes} "
             f"--seed-start {args.seed_start} --out {args.out}`", "",
             "| row | actions/pred | sensitivity ratio | NFE (sens.) | action change/step | jerk | near-goal change | near-goal jerk | score | success |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    f = lambda v, p=2: "-" if v is None else f"{v:.{p}f}"  # noqa: E731
    for r in out:
        s, m = r.get("sensitivity", {}), r.get("motion", {})
        lines.append(f"| {r['name']} | {r['n_action_steps']} | {f(s.get('ratio'))} | {f(s.get('nfe'), 1)} | {f(m.get('change'))} | "
                     f"{f(m.get('jerk'))} | {f(m.get('near_change'))} | {f(m.get('near_jerk'))} | {f(r.get('score'), 3)} | {f(r.get('success'))} |")
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
