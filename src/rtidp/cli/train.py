"""`rtidp train`: train a policy from a config file."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from rtidp.cli.args import add_command, check_positive


def add_parser(sub: Any) -> argparse.ArgumentParser:
    t = add_command(sub, "train", "train a diffusion policy from a config file")
    t.add_argument("--config", required=True, help="JSON config (see configs/)")
    t.add_argument("--out", help="output directory (default: runs/<config name>)")
    t.add_argument("--resume", help="training checkpoint to resume from (e.g. runs/x/latest.safetensors)")
    t.add_argument("--max-steps", type=int, help="stop after this many steps (the LR schedule keeps the config's)")
    t.add_argument("--dataset", help="override the dataset path (default: the config's data.path)")
    t.add_argument("--threads", type=int, help="torch threads (default: the config's)")
    t.add_argument("--overwrite", action="store_true", help="replace a run already in --out (default: refuse)")
    t.set_defaults(func=run)
    return t


def run(args: argparse.Namespace) -> int:
    from rtidp.config import PolicyConfig
    from rtidp.paths import check_writable_dir
    from rtidp.train.loop import Trainer, existing_run_files

    cfg = PolicyConfig.load(args.config)
    if args.dataset:
        cfg.data.path = args.dataset
    if args.threads is not None:
        check_positive(threads=args.threads)
        cfg.train.num_threads = args.threads
    if args.max_steps is not None:
        check_positive(max_steps=args.max_steps)
    from rtidp.data.dataset import check_dataset

    check_dataset(cfg)  # before anything in --out is touched: a missing dataset loses no earlier run
    out = Path(args.out or Path("runs") / Path(args.config).stem)
    check_writable_dir(out, "--out")
    found = existing_run_files(out)
    resuming_here = bool(args.resume) and Path(args.resume).resolve().parent == out.resolve()
    if found and not resuming_here and not args.overwrite:
        raise FileExistsError(f"{out} already holds a run ({', '.join(found)}); pass --resume {out}/latest.safetensors "
                              "to continue it, --out a new folder, or --overwrite to replace it")
    if found and args.overwrite and not resuming_here:
        from rtidp.train.loop import clear_run

        clear_run(out)  # the old run's files and snapshots go, so none is mistaken for the new run's
    if args.resume and not Path(args.resume).is_file():
        raise FileNotFoundError(f"--resume: training checkpoint not found: {args.resume}")
    trainer = Trainer(cfg, out)
    if args.resume:
        trainer.load(args.resume)
        print(f"resumed from {args.resume} at step {trainer.step}")
    print(
        f"training on {trainer.data.n_train_episodes} episodes ({len(trainer.data.train_windows)} windows), "
        f"validating on {trainer.data.n_val_episodes}; {trainer.policy.n_parameters() / 1e6:.2f} M parameters"
    )
    path = trainer.run(args.max_steps)
    print(f"step {trainer.step}, wall time {trainer.wall_time:.0f} s; policy written to {path}")
    return 0
