"""`rtidp search-steps`: the smallest RTI step list whose success is within a tolerance of DP's."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from rtidp.cli.args import add_checkpoint_args, add_clip_arg, add_command, add_executor_args, checkpoint_arg, executor


def parse_candidate_lists(text: str) -> tuple[tuple[int, ...], ...]:
    from rtidp.evaluate.search import parse_candidates  # only when --candidates is given

    try:
        return parse_candidates(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_parser(sub: Any) -> argparse.ArgumentParser:
    ss = add_command(sub, "search-steps", "smallest RTI step list whose success is within --tolerance of DP's "
                                          "(bisection over candidates sorted by NFE; evaluations cached)")
    add_checkpoint_args(ss, required=True)
    ss.add_argument("--candidates", type=parse_candidate_lists, metavar="LISTS",
                    help="semicolon-separated step lists, e.g. '0;1,0;2,1,0' (default: [K'..0] for K' in 0,1,2,4,6,9,12,15,18)")
    ss.add_argument("--tolerance", type=float, default=0.05, help="a list meets the target at success >= DP's - tolerance")
    ss.add_argument("--episodes", type=int, default=50, help="episodes per evaluation")
    ss.add_argument("--seed-start", type=int, default=200000, help="tuning seeds (keep them apart from the results' 100000..)")
    add_clip_arg(ss)
    ss.add_argument("--n-action-steps", type=int,
                    help="actions executed per RTI prediction (default: the warm start's, SamplerSpec.default() "
                         "executing the policy's own chunk, e.g. 8)")
    ss.add_argument("--max-steps", type=int, help="episode cap (default: the task's)")
    ss.add_argument("--workers", type=int, default=2, help="worker processes")
    ss.add_argument("--threads", type=int, help="torch threads per worker (default: cores / workers)")
    ss.add_argument("--cache", help="record of finished evaluations (default: runs/eval_cache/<task>.jsonl)")
    ss.add_argument("--no-cache", action="store_true", help="run every evaluation again, record nothing")
    add_executor_args(ss)
    ss.add_argument("--look-ahead", action="store_true",
                    help="each round's candidate goes out with the two the next round may need (DP with the first), "
                         "as one sweep: up to 3 evaluations at a time for a cluster with CPUs to spare, the same "
                         "choice in about half the rounds")
    ss.add_argument("--out", default="runs/rti_steps_search.json",
                    help="the chosen list, readable by `rtidp eval --rti-steps-file`, with every evaluation")
    ss.set_defaults(func=run)
    return ss


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from rtidp.evaluate.search import (DEFAULT_CANDIDATES, SearchSettings, default_cache_path, format_search,
                                       save_search, search_steps)
    from rtidp.interop import load_policy_any
    from rtidp.kinds import kind_of
    from rtidp.paths import check_paths
    from rtidp.sampling.factory import SamplerSpec
    from rtidp.sampling.rti import parse_steps

    ckpt = checkpoint_arg(args)
    runner = executor(args)
    if not ckpt.exists():
        print(f"error: checkpoint not found: {ckpt}", file=sys.stderr)
        return 2
    settings = SearchSettings(str(ckpt), args.candidates or DEFAULT_CANDIDATES, seed_start=args.seed_start,
                              episodes=args.episodes, tolerance=args.tolerance, max_steps=args.max_steps,
                              clip_factor=args.clip_factor, n_action_steps=args.n_action_steps, workers=args.workers,
                              trust_pickle=args.trust_pickle, threads_per_worker=args.threads)  # validated before loading
    check_paths({"--checkpoint": ckpt}, {"--out": args.out, "--cache": args.cache})
    policy = load_policy_any(ckpt, args.trust_pickle)
    rti = SamplerSpec("rti", clip_factor=args.clip_factor)
    kind_of(policy.cfg).check_spec(rti)  # the search is over RTI step lists
    n_train = policy.cfg.noise.num_train_timesteps
    for c in settings.candidates:
        try:
            parse_steps(c, n_train)
        except ValueError as e:
            raise ValueError(f"--candidates {','.join(map(str, c))}: {e} (the policy has {n_train} train steps)") from None
    clip = rti.for_policy(policy.cfg).clip_factor
    cache = None if args.no_cache else Path(args.cache or default_cache_path(policy.cfg.task))
    settings = dataclasses.replace(settings, clip_factor=clip, cache=cache)
    k, n = policy.cfg.noise.num_inference_steps or n_train, policy.cfg.data.n_action_steps
    print(f"DP (DDPM-{k}, {n} actions) on seeds {args.seed_start}..{args.seed_start + args.episodes - 1}; "
          f"{len(settings.ordered())} candidates, {f'clip factor {clip:g}' if clip else 'no clip'}; "
          f"cache {cache or 'in memory only'}", flush=True)
    try:
        from rtidp.evaluate.sweep import evaluate, run_sweep

        sweep = (lambda cfgs: run_sweep(cfgs, runner, progress=False)) if args.look_ahead else None
        result = search_steps(settings, lambda cfg: evaluate(cfg, progress=False, executor=runner), on_result=lambda e: print(
            f"  {list(e.steps)}: success {e.success:.2f}{' (cached)' if e.from_cache else ''}", flush=True), sweep=sweep)
    except KeyboardInterrupt:
        raise KeyboardInterrupt(f"resume with the same command: finished evaluations are kept in {cache}" if cache
                                else "nothing was kept (--no-cache): run the command again") from None
    print(format_search(result))
    save_search(result, args.out, n_train)
    clip_flag = f" --clip-factor {clip:g}" if clip else ""
    print(f"wrote {args.out}: rti_steps {list(result.chosen)}{'' if result.met else ' (target not met)'} "
          f"(use: rtidp eval --checkpoint {ckpt} --sampler rti --rti-steps-file {args.out}{clip_flag})")
    return 0
