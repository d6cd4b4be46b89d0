"""Score of a training run's EMA snapshots against training step (DDPM-100, 8 actions per prediction).

Usage: python scripts/score_vs_steps.py --run runs/pusht_state [--episodes 50] [--out results/pusht_score_vs_steps]
Scores come from batched rollouts (one group of episodes per worker), on Diffusion Policy's test seeds.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rtidp.evaluate.rollout import EvalConfig, group_per_worker
from rtidp.evaluate.sweep import evaluate
from rtidp.sampling.factory import SamplerSpec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--run", default="runs/pusht_state")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed-start", type=int, default=100000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="results/pusht_score_vs_steps")
    args = ap.parse_args()
    from rtidp.checkout import set_checkout_defaults

    set_checkout_defaults()
    run = Path(args.run)
    ckpts = sorted((run / "snapshots").glob("step_*.safetensors"))
    if (run / "policy.safetensors").is_file():
        ckpts.append(run / "policy.safetensors")
    if not ckpts:
        raise SystemExit(f"no snapshots under {run}/snapshots and no {run}/policy.safetensors")
    rows = []
    for ck in ckpts:
        from rtidp.model.checkpoint import load_policy

        step = int(load_policy(ck).info.get("step", -1))  # type: ignore[attr-defined]
        cfg = EvalConfig(checkpoint=str(ck), sampler=SamplerSpec("ddpm"), n_episodes=args.episodes,
                         seed_start=args.seed_start, workers=args.workers,
                         batch=group_per_worker(args.episodes, args.workers))
        s = evaluate(cfg, progress=True)
        rows.append({"step": step, "checkpoint": ck.name, "score_mean": s.score_mean, "score_std": s.score_std,
                     "success_rate": s.success_rate, "n_episodes": s.n_episodes})
        print(json.dumps(rows[-1]))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(rows, indent=2) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted({r["step"]: r for r in rows}.values(), key=lambda r: r["step"])
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([r["step"] for r in rows], [r["score_mean"] for r in rows], "o-", label="mean score")
    ax.plot([r["step"] for r in rows], [r["success_rate"] for r in rows], "s--", label="success rate")
    ax.set_xlabel("training step")
    ax.set_ylim(0, 1.02)
    ax.set_title(f"Push-T state, DDPM-100, 8 actions/prediction, {args.episodes} test seeds")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=110)
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
