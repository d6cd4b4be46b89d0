"""`rtidp demos`: scripted-expert demonstrations, robosuite's written as robomimic hdf5, BlockPush's as a zarr
replay buffer."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from rtidp.cli.args import add_command, check_positive, write_json


def add_parser(sub: Any) -> argparse.ArgumentParser:
    from rtidp.tasks import BLOCKPUSH, TASKS as ROBOSUITE_TASKS  # plain data

    tasks = [*sorted(ROBOSUITE_TASKS), BLOCKPUSH]
    d = add_command(sub, "demos", "scripted-expert demonstrations: robosuite tasks as robomimic hdf5, blockpush as zarr")
    d.add_argument("task", nargs="?", choices=tasks, help="the task (or give --task)")
    d.add_argument("--task", dest="task_flag", choices=tasks, metavar="TASK", help="the task, as the positional does")
    d.add_argument("--episodes", type=int, default=None,
                   help="successful demonstrations to keep (default: 200 robosuite, 1000 blockpush: DP's dataset size)")
    d.add_argument("--out", help="output .hdf5 file (robosuite) or .zarr folder (blockpush; default "
                   "data/blockpush_demos.zarr in the checkout, what configs/blockpush.json reads)")
    d.add_argument("--workers", type=int, default=2, help="worker processes")
    d.add_argument("--seed-start", type=int, default=0, help="first reset seed (evaluation uses 100000..)")
    d.add_argument("--overwrite", action="store_true", help="replace --out if it exists (default: refuse)")
    d.add_argument("--stats", metavar="FILE.json", help="write the collection figures here")
    d.set_defaults(func=run)
    return d


def resolve_task(args: argparse.Namespace) -> str:
    """The task from the positional or --task (one of them, or both the same)."""
    if args.task and args.task_flag and args.task != args.task_flag:
        raise ValueError(f"two tasks given: {args.task} and --task {args.task_flag}; give one")
    task = args.task or args.task_flag
    if not task:
        raise ValueError("name the task: rtidp demos TASK (or --task TASK)")
    return task


def run(args: argparse.Namespace) -> int:
    from rtidp.envs.registry import check_simulator
    from rtidp.paths import check_paths
    from rtidp.tasks import BLOCKPUSH
    from rtidp.validate import limited_int

    task = resolve_task(args)
    if args.out is None and task != BLOCKPUSH:
        raise ValueError(f"--out is required for {task} (the .hdf5 file to write)")
    if args.episodes is None:
        args.episodes = 1000 if task == BLOCKPUSH else 200
    if args.out is None:
        from rtidp.checkout import BLOCKPUSH_DEMOS

        args.out = str(BLOCKPUSH_DEMOS)
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        print(f"error: {out} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    check_positive(episodes=args.episodes, workers=args.workers)
    limited_int("--episodes", args.episodes, "demos")  # every kept demo is held in memory until the file is written
    if args.seed_start < 0:
        raise ValueError(f"--seed-start must be >= 0, got {args.seed_start}")
    if task == BLOCKPUSH:  # a zarr store is a folder
        resolved = check_paths(files={"--stats": args.stats}, folders={"--out": (out, [])})
    else:
        resolved = check_paths(files={"--out": out, "--stats": args.stats})
    check_simulator(task)
    modes = None
    if task == BLOCKPUSH:
        from rtidp.envs.blockpush_demos import collect_to_file as collect_blockpush

        stats, modes = collect_blockpush(args.episodes, resolved["--out"], seed_start=args.seed_start, workers=args.workers)
    else:
        from rtidp.envs.demos import collect_to_file

        stats = collect_to_file(task, args.episodes, resolved["--out"], seed_start=args.seed_start, workers=args.workers)
    d = stats.as_dict()
    if modes is not None:
        d["modes"] = modes
        print("modes kept: " + ", ".join(f"{k}: {v}" for k, v in modes.items()))
    print(f"{task}: kept {d['succeeded']} of {d['attempted']} expert episodes (success rate {d['success_rate']:.3f}), "
          f"mean length {d['mean_length']} steps, {d['episodes_per_s']} episodes/s over {d['wall_s']} s; wrote {out}")
    write_json(args.stats, {"task": task, "out": str(out), "workers": args.workers, "seed_start": args.seed_start, **d})
    return 0
