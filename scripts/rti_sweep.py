"""Where does warm-started RTI lose score, and what closes the gap? A sweep of RTI variants on one policy.

The variants live in configs/compare/pusht_rti_sweep.json; this is
  rtidp compare --rows configs/compare/pusht_rti_sweep.json --seed-start S --out OUT_S [--skip ROW ...]
with --only picking variants by their index in that file (the others are skipped). Every variant runs on
the same seeds as DP (DDPM-100, 8 actions per prediction); run it on two disjoint seed ranges to see which
differences generalise. Writes OUT_S/compare.{md,json,png} (score, success, NFE and batch-1 latency).
Usage: python scripts/rti_sweep.py [--checkpoint CKPT] [--episodes 50] [--seed-start 100000] [--only 0,1,5]
       [--out results/rti_sweep]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from rtidp.cli import main as rtidp_main
from rtidp.evaluate.compare import load_rows

ROWS = Path(__file__).resolve().parents[1] / "configs" / "compare" / "pusht_rti_sweep.json"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="checkpoints/pusht_state.safetensors")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed-start", type=int, default=100000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--only", help="comma-separated variant indices (rows of the config file, from 0) to run")
    ap.add_argument("--out", default="results/rti_sweep")
    ap.add_argument("--executor", default="local", choices=("local", "ray"), help="as `rtidp compare --executor`")
    ap.add_argument("--ray-address", help="as `rtidp compare --ray-address`")
    args = ap.parse_args()
    names = [r.name for r in load_rows(ROWS)]
    skip: list[str] = []
    if args.only:
        try:
            keep = {int(i) for i in args.only.split(",") if i.strip()}
        except ValueError:
            ap.error(f"--only: expected comma-separated integers, got {args.only!r}")
        if bad := sorted(i for i in keep if not 0 <= i < len(names)):
            ap.error(f"--only: no variant {bad}; indices 0..{len(names) - 1}")
        skip = [n for i, n in enumerate(names) if i not in keep]
    rows = os.path.relpath(ROWS) if not os.path.relpath(ROWS).startswith("..") else str(ROWS)
    argv = ["compare", "--checkpoint", args.checkpoint, "--rows", rows, "--episodes", str(args.episodes),
            "--seed-start", str(args.seed_start), "--workers", str(args.workers),
            "--out", f"{args.out}_{args.seed_start}", "--executor", args.executor]
    if args.ray_address:
        argv += ["--ray-address", args.ray_address]
    for n in skip:
        argv += ["--skip", n]
    return rtidp_main(argv)


if __name__ == "__main__":
    sys.exit(main())
