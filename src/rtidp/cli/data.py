"""`rtidp data`: get Diffusion Policy's public Push-T demonstrations, or check a copy you have."""

from __future__ import annotations

import argparse
from typing import Any

from rtidp.cli.args import add_command


def add_parser(sub: Any) -> argparse.ArgumentParser:
    d = add_command(sub, "data", "download and verify the Push-T demonstrations (Diffusion Policy's pusht.zip), or "
                    "check a copy; only the training, tune-k and dataset-timed latency need them")
    d.add_argument("dataset", choices=["pusht"], help="which demonstrations")
    d.add_argument("--out", default="data", help="folder to unzip into (the replay buffer lands in "
                   "OUT/pusht/pusht_cchi_v7_replay.zarr)")
    d.add_argument("--check", metavar="PATH", help="only verify this replay buffer against the published data's "
                   "checksum (no download)")
    d.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the server")
    d.set_defaults(func=run)
    return d


def run(args: argparse.Namespace) -> int:
    from rtidp.config import PUSHT_ZARR_ENV
    from rtidp.data.pusht_download import PUSHT_URL, fetch, verify

    if args.check:
        path = verify(args.check)
        print(f"{path}: the published Push-T demonstrations (checksum verified)")
        return 0
    print(f"downloading {PUSHT_URL} into {args.out} ...", flush=True)
    path = fetch(args.out, timeout=args.timeout)
    print(f"{path}: verified. Use it with: export {PUSHT_ZARR_ENV}={path.resolve()} (or --dataset {path})")
    return 0
