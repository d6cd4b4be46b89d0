"""Issue 30 item 3: the spectral norms of a flow policy's velocity Jacobian and ODE step map along its path
(rtidp.theory.flow_steps), at dataset chunks, for a step list; printed as a table and written as JSON.

    python scripts/flow_step_norms.py --checkpoint checkpoints/pusht_state_flow.safetensors \
        --steps 100,90,80,70,60,50,40,30,20,10,0 --solver euler --windows 64 --out results/flow/step_norms.json
"""

from __future__ import annotations

import argparse
import json

import torch

from rtidp.checkout import set_checkout_defaults
from rtidp.data.dataset import build_dataset
from rtidp.model.checkpoint import load_policy
from rtidp.paths import save_result
from rtidp.sampling.names import FLOW_SOLVERS
from rtidp.theory.flow_steps import estimate_flow_steps
from rtidp.validate import int_list


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--steps", type=int_list, default=(100, 90, 80, 70, 60, 50, 40, 30, 20, 10, 0))
    ap.add_argument("--solver", choices=FLOW_SOLVERS, default="euler")
    ap.add_argument("--windows", type=int, default=64, help="dataset windows (validation windows first)")
    ap.add_argument("--iters", type=int, default=10, help="power iterations")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out")
    args = ap.parse_args()
    set_checkout_defaults()
    policy = load_policy(args.checkpoint)
    data = build_dataset(policy.cfg)
    windows = torch.cat([data.val_windows, data.train_windows])[: args.windows]
    obs, act = data.batch(windows, torch.arange(len(windows)))
    est = estimate_flow_steps(policy, obs, act, args.steps, args.solver, args.iters, torch.Generator().manual_seed(args.seed))
    n = policy.cfg.noise.num_train_timesteps
    rows = [{"t": k / n, "velocity_max": float(a), "velocity_mean": float(b), "step_max": float(c), "step_mean": float(d)}
            for k, a, b, c, d in zip(est.timesteps, est.eps_max, est.eps_mean, est.map_max, est.map_mean)]
    print(f"{'t':>6} {'|dv/dx| max':>12} {'mean':>8} {'|step| max':>11} {'mean':>8}")
    for r in rows:
        print(f"{r['t']:6.2f} {r['velocity_max']:12.3f} {r['velocity_mean']:8.3f} {r['step_max']:11.3f} {r['step_mean']:8.3f}")
    if args.out:
        payload = {"checkpoint": args.checkpoint, "solver": args.solver, "steps": list(args.steps),
                   "windows": len(windows), "rows": rows}
        save_result(args.out, json.dumps(payload, indent=2) + "\n", "--out")


if __name__ == "__main__":
    main()
