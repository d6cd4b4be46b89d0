"""Where does warm-started RTI lose score, and what closes the gap? A sweep of RTI variants on one policy.

Every variant is evaluated on the same seeds as DP (DDPM-100, 8 actions per prediction) with batched
rollouts; run it on two disjoint seed ranges to see which differences generalise.
Usage: python scripts/rti_sweep.py [--checkpoint CKPT] [--episodes 50] [--seed-start 100000] [--out results/rti_sweep]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tqdm import tqdm

from rtidp.evaluate.rollout import EvalConfig, evaluate, group_per_worker
from rtidp.sampling.factory import SamplerSpec

VARIANTS: list[tuple[str, SamplerSpec, int]] = [
    ("DP: DDPM-100, 8 actions", SamplerSpec("ddpm"), 8),
    ("RTI [2,1,0] raw", SamplerSpec("rti", rti_steps=(2, 1, 0)), 1),
    ("RTI [2,1,0] renoise", SamplerSpec("rti", rti_steps=(2, 1, 0), guess="renoise"), 1),
    ("RTI [2,1,0] raw, DDIM steps (no noise)", SamplerSpec("rti", rti_steps=(2, 1, 0), step_kind="ddim"), 1),
    ("RTI [3,1,0] raw", SamplerSpec("rti", rti_steps=(3, 1, 0)), 1),
    ("RTI [5..0] raw", SamplerSpec("rti", rti_steps=(5, 4, 3, 2, 1, 0)), 1),
    ("RTI [10,5,0] raw", SamplerSpec("rti", rti_steps=(10, 5, 0)), 1),
    ("RTI [10,5,0] renoise", SamplerSpec("rti", rti_steps=(10, 5, 0), guess="renoise"), 1),
    ("RTI [20,10,0] renoise", SamplerSpec("rti", rti_steps=(20, 10, 0), guess="renoise"), 1),
    ("RTI [2,1,0] raw, 2 actions", SamplerSpec("rti", rti_steps=(2, 1, 0)), 2),
    ("RTI [2,1,0] raw, 4 actions", SamplerSpec("rti", rti_steps=(2, 1, 0)), 4),
    ("RTI [2,1,0] raw, DDIM-10 first", SamplerSpec("rti", rti_steps=(2, 1, 0), first_kind="ddim", num_inference_steps=10), 1),
    ("DDIM-3 cold, 1 action", SamplerSpec("ddim", 3), 1),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--checkpoint", default="checkpoints/pusht_state.safetensors")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed-start", type=int, default=100000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--only", help="comma-separated variant indices to run")
    ap.add_argument("--out", default="results/rti_sweep")
    args = ap.parse_args()
    from rtidp.cli import set_checkout_defaults

    set_checkout_defaults()
    chosen = VARIANTS if not args.only else [VARIANTS[int(i)] for i in args.only.split(",")]
    rows = []
    for name, spec, n_act in tqdm(chosen, desc="sweep", unit="variant"):
        cfg = EvalConfig(checkpoint=args.checkpoint, sampler=spec, n_episodes=args.episodes, seed_start=args.seed_start,
                         n_action_steps=n_act, workers=args.workers, batch=group_per_worker(args.episodes, args.workers))
        s = evaluate(cfg, progress=False)
        rows.append({"name": name, "n_action_steps": n_act, "spec": spec.to_dict(), "score_mean": s.score_mean,
                     "score_std": s.score_std, "success_rate": s.success_rate,
                     "scores": [e["score"] for e in s.episodes], "wall_s": s.eval_wall_time_s})
        tqdm.write(f"{name:45s} score {s['score_mean']:.3f} +- {s['score_std']:.3f}  success {s['success_rate']:.2f}")
    out = Path(f"{args.out}_{args.seed_start}")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(rows, indent=2) + "\n")
    lines = [f"Seeds {args.seed_start}..{args.seed_start + args.episodes - 1} ({args.episodes} episodes), "
             f"`{args.checkpoint}`; command: `python scripts/rti_sweep.py --seed-start {args.seed_start}"
             + (f" --only {args.only}" if args.only else "") + "`", "",
             "| variant | actions/pred | score mean ± std | success |", "|---|---:|---:|---:|"]
    lines += [f"| {r['name']} | {r['n_action_steps']} | {r['score_mean']:.3f} ± {r['score_std']:.3f} | "
              f"{r['success_rate']:.2f} |" for r in rows]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out}.md/.json")


if __name__ == "__main__":
    main()
