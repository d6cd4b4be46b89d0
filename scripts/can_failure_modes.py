"""Why do Can episodes fail? Roll out a sampler and sort every episode by how far it got.

The categories (success / no-close / missed / in-bin / elsewhere), the observer and the table live in
rtidp.evaluate.diagnostics (see its docstring); this script runs them and writes the JSON / README. E.g.
  python scripts/can_failure_modes.py --checkpoint checkpoints/can_scale.safetensors --sampler rti --rti-steps 2,1,0 \
      --json results/robomimic_can/failure_modes/rti_scale_2-1-0.json
  python scripts/can_failure_modes.py --summarise results/robomimic_can/failure_modes   # -> README.md there
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rtidp.evaluate.diagnostics import DiagnosticSettings, diagnose, seed_groups, summarise

HEADER = """# Can: how episodes fail

Written by `python scripts/can_failure_modes.py --summarise results/robomimic_can/failure_modes` from the run JSONs
beside this file (each made by the same script; its arguments are stored in the JSON). Machine: x86_64 CPU, 2 cores.
Seeds 300000.. are used by neither the step-list search (200000..) nor the results table (100000..).
Categories: see the script's docstring; "in-bin" episodes end with the can in its bin but the gripper still at it
(robosuite's success check needs it gone). "not split": runs made before in-bin and elsewhere were told apart.
A flip is a sign change of the executed gripper command. Runs that name runs/can{,_scale}/policy.safetensors used
files byte-identical to checkpoints/can{,_scale}.safetensors.

"""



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
    from rtidp.checkout import set_checkout_defaults

    set_checkout_defaults()
    if args.summarise:
        try:
            table = summarise(args.summarise)
        except FileNotFoundError as e:
            raise SystemExit(str(e)) from None
        (args.summarise / "README.md").write_text(HEADER + table)
        print((args.summarise / "README.md").read_text())
        return
    if not args.checkpoint or not Path(args.checkpoint).is_file():
        raise SystemExit(f"checkpoint not found: {args.checkpoint}")
    settings = DiagnosticSettings.from_args(args)
    print(f"{settings.episodes} episodes in {len(seed_groups(settings))} worker(s); 20 episodes take 1.5-3 min with RTI, "
          "about 12 min with DP at 1 action", flush=True)
    summary = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}, **diagnose(settings)}
    print(json.dumps({k: v for k, v in summary.items() if k != "episodes"}, indent=1))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=1) + "\n")


if __name__ == "__main__":
    main()
