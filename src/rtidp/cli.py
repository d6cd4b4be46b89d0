"""The `rtidp` command: parse arguments, call the library, print."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rtidp.sampling.factory import SamplerSpec


def cmd_train(args: argparse.Namespace) -> int:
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


def write_json(path: str | None, payload: object) -> None:
    """Write a command's --json result (nothing when no path was given; its writability was checked up front)."""
    import json

    if not path:
        return
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(payload, indent=2) + "\n")
    print(f"wrote {path}")


def check_positive(**values: int) -> None:
    """Each named CLI integer is >= 1 (named as its --flag in the error)."""
    for name, v in values.items():
        if v is None or v < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {v}")


def checkpoint_arg(args: argparse.Namespace) -> Path:
    """--checkpoint if given, else the bundled Push-T policy."""
    return Path(args.checkpoint) if args.checkpoint else bundled_checkpoint()


def missing(ckpt: Path) -> int:
    """The exit status of a command whose checkpoint is not there, after saying so."""
    print(f"error: checkpoint not found: {ckpt}", file=sys.stderr)
    return 2


def add_checkpoint_args(p: argparse.ArgumentParser, required: bool = False) -> None:
    """--checkpoint (any format rtidp loads) and --trust-pickle, alike for every command."""
    p.add_argument("--checkpoint", required=required, help="rtidp .safetensors, diffusion_policy .ckpt or LeRobot policy "
                   "folder" + ("" if required else " (default: the bundled Push-T policy)"))
    add_trust_pickle_arg(p)


def add_trust_pickle_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trust-pickle", action="store_true",
                   help="diffusion_policy .ckpt: also unpickle globals outside rtidp's allowlist (may run the file's code)")


def cmd_import(args: argparse.Namespace) -> int:
    from rtidp.interop import load_policy_any, policy_format
    from rtidp.model.checkpoint import save_policy
    from rtidp.paths import check_writable_file

    src, out = Path(args.source), Path(args.out)
    check_writable_file(out, "--out")
    if not src.exists():
        print(f"error: not found: {src}", file=sys.stderr)
        return 2
    if out.exists() and not args.overwrite:
        print(f"error: {out} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    policy = load_policy_any(src, args.trust_pickle)
    info = dict(getattr(policy, "info", {}))
    save_policy(out, policy, imported_from=str(src), source_format=policy_format(src), **{k: v for k, v in info.items() if k != "path"})
    m = policy.cfg.model
    print(f"imported {policy_format(src)} policy {src} -> {out}: task {policy.cfg.task}, obs {m.obs_dim} x {policy.n_obs_steps}, "
          f"action {m.action_dim}, horizon {policy.horizon}, down_dims {list(m.down_dims)}, "
          f"{policy.n_parameters() / 1e6:.2f} M parameters")
    return 0


CHECKOUT = Path(__file__).resolve().parents[2]  # the source checkout (with an editable install)


def bundled_checkpoint() -> Path:
    return CHECKOUT / "checkpoints" / "pusht_state.safetensors"


def set_checkout_defaults() -> None:
    """The command's defaults from the checkout: the shared Push-T zarr beside it, relative data paths from its root."""
    import os

    from rtidp.config import DATA_ROOT_ENV, PUSHT_ZARR_ENV

    os.environ.setdefault(PUSHT_ZARR_ENV, str(CHECKOUT.parent / "shared" / "data" / "pusht" / "pusht_cchi_v7_replay.zarr"))
    os.environ.setdefault(DATA_ROOT_ENV, str(CHECKOUT))


def parse_int_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers like 2,1,0, got {text!r}") from None


RTI_ONLY = {"rti_steps": "--rti-steps", "rti_steps_file": "--rti-steps-file", "guess": "--guess",
            "step_kind": "--step-kind", "first_kind": "--first-kind", "clip_factor": "--clip-factor",
            "tail": "--tail", "escalate": "--escalate", "escalate_steps": "--escalate-steps", "ensemble": "--ensemble",
            "refresh": "--refresh", "execute": "--execute"}


def sampler_spec(args: argparse.Namespace) -> "SamplerSpec":
    """The sampler the arguments name; RTI-only options with another sampler are an error, not ignored.

    `--sampler rti` alone runs RTI_DEFAULT. A step list (--rti-steps, or a --rti-steps-file and the method it stores)
    names a warm start of its own: the paper's (raw guess, one action per prediction) unless other options say
    otherwise, so `--rti-steps 2,1,0` is the paper's RTI. Options given on the command line always win."""
    from dataclasses import replace

    from rtidp.sampling.factory import RTI_DEFAULT, SamplerSpec

    given = [flag for name, flag in RTI_ONLY.items() if getattr(args, name) is not None]
    if args.sampler != "rti" and given:
        raise ValueError(f"{', '.join(given)} only apply to --sampler rti (got --sampler {args.sampler})")
    if args.sampler != "rti":
        return SamplerSpec(kind=args.sampler, num_inference_steps=args.num_inference_steps)
    base, args.file_n_action_steps = RTI_DEFAULT, None
    if args.rti_steps is not None:
        base = SamplerSpec("rti", rti_steps=args.rti_steps)
    if args.rti_steps_file:
        if args.rti_steps:
            raise ValueError("give --rti-steps or --rti-steps-file, not both")
        from rtidp.theory.tune import load_spec

        base, args.file_n_action_steps = load_spec(args.rti_steps_file)
    fields = ("num_inference_steps", "guess", "step_kind", "first_kind", "clip_factor", "tail", "escalate",
              "escalate_steps", "ensemble", "refresh", "execute")
    return replace(base, **{f: getattr(args, f) for f in fields if getattr(args, f, None) is not None})


def add_sampler_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sampler", choices=["ddpm", "ddim", "rti", "sdp", "cp"],
                   help="ddpm/ddim/rti for DP policies; sdp for a Streaming Diffusion Policy, cp for a Consistency Policy "
                        "(default: ddpm for a DP checkpoint, the policy's own for SDP and CP)")
    p.add_argument("--num-inference-steps", type=int,
                   help="denoising steps of ddpm/ddim, of RTI's first prediction, or CP's steps (1 or its chain's 3) "
                        "(default: the policy's own, else all train steps; CP: 1)")
    p.add_argument("--rti-steps", type=parse_int_list, help="RTI warm-start timesteps; giving them runs the paper's RTI over them (raw guess, one action) unless other "
                        "options say otherwise (default: RTI_DEFAULT, renoise 30,15,7,3,0 executing the policy's chunk)")
    p.add_argument("--rti-steps-file", help="JSON written by `rtidp tune-k` or `rtidp search-steps` (instead of --rti-steps)")
    p.add_argument("--guess", choices=["raw", "renoise"], help="RTI: re-noise the shifted chunk to K' (RTI_DEFAULT's) or use it as is (raw, the paper's; the default with --rti-steps)")
    p.add_argument("--step-kind", choices=["ddpm", "ddim"], help="RTI: scheduler of the warm steps (default ddpm)")
    p.add_argument("--first-kind", choices=["ddpm", "ddim"],
                   help="RTI: sampler of each episode's first prediction (steps: --num-inference-steps)")
    p.add_argument("--clip-factor", type=float, help="RTI 'clip': snap the guess's discrete dims to +-1/factor (e.g. 10)")
    p.add_argument("--tail", choices=["repeat", "extrapolate"],
                   help="RTI: fill the shifted chunk's end by repeating its last action (default) or extrapolating")
    p.add_argument("--escalate", type=float,
                   help="adaptive RTI: redo a prediction over --escalate-steps when its first warm step moves the plan by more than this (rms, normalised)")
    p.add_argument("--escalate-steps", type=parse_int_list, help="adaptive RTI: the longer list, e.g. 10,5,0")
    p.add_argument("--ensemble", type=float,
                   help="RTI: temporal ensembling of the executed action, weights exp(-ENSEMBLE * age in steps)")
    p.add_argument("--refresh", type=int, help="RTI: every REFRESH-th prediction is a full denoise (first kind/steps)")
    p.add_argument("--execute", choices=["one", "chunk"],
                   help="RTI: actions per prediction unless --n-action-steps says: one (closed loop) or the policy's chunk")


def checkpoint_method(ckpt: Path) -> str:
    """The method (dp, sdp, cp) an rtidp checkpoint's config names; 'dp' for imported formats."""
    if ckpt.suffix != ".safetensors":
        return "dp"
    from rtidp.model.checkpoint import read_file

    return str(read_file(ckpt)[1].get("config", {}).get("method", "dp"))


def cmd_eval(args: argparse.Namespace) -> int:

    from rtidp.evaluate.metrics import format_summary
    from rtidp.evaluate.rollout import EvalConfig, evaluate
    ckpt = checkpoint_arg(args)
    if args.sampler is None:
        method = checkpoint_method(ckpt) if ckpt.is_file() else "dp"
        args.sampler = "ddpm" if method == "dp" else method
    spec = sampler_spec(args)
    if not ckpt.exists():
        return missing(ckpt)
    cfg = EvalConfig(
        checkpoint=str(ckpt),
        sampler=spec,
        n_episodes=args.episodes,
        seed_start=args.seed_start,
        max_steps=args.max_steps,
        # None: the steps file's, else 1 for RTI, else the policy's own (8 for DP's Push-T)
        n_action_steps=args.n_action_steps if args.n_action_steps is not None else getattr(args, "file_n_action_steps", None),
        workers=args.workers,
        batch=args.batch,
        start=args.start,
        video_dir=args.video,
        video_episodes=args.video_episodes,
        trust_pickle=args.trust_pickle,
        threads_per_worker=args.threads,
        backend=args.backend,
    )
    from rtidp.paths import check_writable_dir, check_writable_file

    if args.json:
        check_writable_file(args.json, "--json")
    if args.video:
        check_writable_dir(args.video, "--video")
    summary = evaluate(cfg)
    print(format_summary(summary))
    write_json(args.json, summary.to_json())
    return 0


def cmd_demos(args: argparse.Namespace) -> int:

    from rtidp.envs.demos import collect_to_file

    from rtidp.paths import check_writable_file

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        print(f"error: {out} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    check_positive(episodes=args.episodes, workers=args.workers)
    if args.seed_start < 0:
        raise ValueError(f"--seed-start must be >= 0, got {args.seed_start}")
    check_writable_file(out, "--out")
    if args.json:
        check_writable_file(args.json, "--json")
    stats = collect_to_file(args.task, args.episodes, out, seed_start=args.seed_start, workers=args.workers)
    d = stats.as_dict()
    print(f"{args.task}: kept {d['succeeded']} of {d['attempted']} expert episodes (success rate {d['success_rate']:.3f}), "
          f"mean length {d['mean_length']} steps, {d['episodes_per_s']} episodes/s over {d['wall_s']} s; wrote {out}")
    write_json(args.json, {"task": args.task, "out": str(out), "workers": args.workers, "seed_start": args.seed_start, **d})
    return 0


def cmd_tune_k(args: argparse.Namespace) -> int:
    import torch

    from rtidp.data.dataset import build_dataset
    from rtidp.interop import load_policy_any
    from rtidp.theory.tune import format_table, save_steps, tune_k

    import math

    from rtidp.paths import check_writable_file

    check_positive(threads=args.threads, pairs=args.pairs)
    if not (math.isfinite(args.tolerance) and args.tolerance > 0):
        raise ValueError(f"--tolerance must be a positive number, got {args.tolerance}")
    if args.max_k < 0:
        raise ValueError(f"--max-k must be >= 0, got {args.max_k}")
    if args.clip_factor is not None and not (math.isfinite(args.clip_factor) and args.clip_factor > 0):
        raise ValueError(f"--clip-factor must be a positive number, got {args.clip_factor}")
    check_writable_file(args.out, "--out")
    ckpt = checkpoint_arg(args)
    torch.set_num_threads(args.threads)
    policy = load_policy_any(ckpt, args.trust_pickle)
    if args.dataset:
        policy.cfg.data.path = args.dataset
    result = tune_k(policy, build_dataset(policy.cfg), args.tolerance, candidates=range(0, args.max_k + 1),
                    n_pairs=args.pairs, seed=args.seed, criterion=args.criterion, split=args.split,
                    clip_factor=args.clip_factor, guess=args.guess, tail=args.tail)
    print(format_table(result))
    save_steps(result, args.out)
    print(f"wrote {args.out}: rti_steps {result.rti_steps} (use: rtidp eval --sampler rti --rti-steps-file {args.out})")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    import platform

    from rtidp.evaluate.compare import check_rows, compare, default_rows, format_markdown, load_rows, write_outputs
    from rtidp.interop import load_policy_any

    ckpt = checkpoint_arg(args)
    if not ckpt.exists():
        return missing(ckpt)
    policy = load_policy_any(ckpt, args.trust_pickle)
    policy_cfg = policy.cfg
    if args.rows:
        rows = load_rows(args.rows)
    else:
        auto = None
        steps_file = Path(args.rti_steps_file)
        if steps_file.is_file():
            from rtidp.theory.tune import load_spec

            auto = load_spec(steps_file)[0]
        else:
            print(f"note: {steps_file} not found; run `rtidp tune-k` to add the automatic-K' row", file=sys.stderr)
        rows = default_rows(auto, policy_cfg)
    unknown = set(args.skip) - {r.name for r in rows}
    if unknown:
        print(f"error: --skip {sorted(unknown)} names no row; rows: {[r.name for r in rows]}", file=sys.stderr)
        return 2
    rows = [r for r in rows if r.name not in args.skip]
    if not rows:
        raise ValueError("--skip left no row to compare")
    from rtidp.envs.registry import default_max_steps
    from rtidp.evaluate.rollout import EvalConfig
    from rtidp.paths import check_writable_dir

    EvalConfig(checkpoint=str(ckpt), n_episodes=args.episodes, seed_start=args.seed_start, workers=args.workers)  # validates
    if args.latency_calls < 1:
        raise ValueError(f"--latency-calls must be >= 1, got {args.latency_calls}")
    check_writable_dir(args.out, "--out")
    check_rows(rows, str(ckpt), args.trust_pickle, loaded={str(ckpt): policy})
    task = policy_cfg.task
    results = compare(str(ckpt), rows, args.episodes, args.seed_start, args.workers, args.latency_calls,
                      backend=args.backend, trust_pickle=args.trust_pickle)
    starts = ", Diffusion Policy's starts" if task == "pusht_state" else ""
    header = (
        f"Task {task}, policy `{ckpt.name}`, {args.episodes} episodes (seeds {args.seed_start}.."
        f"{args.seed_start + args.episodes - 1}{starts}), max {default_max_steps(task)} steps. Latency: batch 1, "
        f"{platform.machine()} CPU, 2 threads, backend {args.backend} (rollouts too), after warm-up. Command: `rtidp compare --episodes {args.episodes}"
        + (f" --rows {args.rows}" if args.rows else "") + "".join(f" --skip '{r}'" for r in args.skip) + "`\n"
    )
    write_outputs(results, Path(args.out), header)
    print(format_markdown(results))
    print(f"wrote {args.out}/compare.md, compare.json, compare.png")
    return 0


def parse_candidate_lists(text: str) -> tuple[tuple[int, ...], ...]:
    from rtidp.evaluate.search import parse_candidates

    try:
        return parse_candidates(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def cmd_search_steps(args: argparse.Namespace) -> int:
    import dataclasses

    from rtidp.evaluate.compare import default_clip_factor
    from rtidp.evaluate.search import (DEFAULT_CANDIDATES, SearchSettings, default_cache_path, format_search,
                                       save_search, search_steps)
    from rtidp.interop import load_policy_any
    from rtidp.paths import check_writable_file
    from rtidp.sampling.rti import parse_steps

    ckpt = Path(args.checkpoint)
    if not ckpt.exists():
        print(f"error: checkpoint not found: {ckpt}", file=sys.stderr)
        return 2
    settings = SearchSettings(str(ckpt), args.candidates or DEFAULT_CANDIDATES, seed_start=args.seed_start,
                              episodes=args.episodes, tolerance=args.tolerance, max_steps=args.max_steps,
                              clip_factor=args.clip_factor, n_action_steps=args.n_action_steps, workers=args.workers,
                              trust_pickle=args.trust_pickle, threads_per_worker=args.threads)  # validated before loading
    check_writable_file(args.out, "--out")
    if args.cache:
        check_writable_file(args.cache, "--cache")
    policy = load_policy_any(ckpt, args.trust_pickle)
    from rtidp.sampling.factory import SamplerSpec

    SamplerSpec("rti").check_method(policy.method)  # the search is over RTI step lists
    n_train = policy.cfg.noise.num_train_timesteps
    for c in settings.candidates:
        try:
            parse_steps(c, n_train)
        except ValueError as e:
            raise ValueError(f"--candidates {','.join(map(str, c))}: {e} (the policy has {n_train} train steps)") from None
    clip = args.clip_factor if args.clip_factor is not None else default_clip_factor(policy.cfg)
    cache = None if args.no_cache else Path(args.cache or default_cache_path(policy.cfg.task))
    settings = dataclasses.replace(settings, clip_factor=clip, cache=cache)
    print(f"DP (DDPM-100, 8 actions) on seeds {args.seed_start}..{args.seed_start + args.episodes - 1}; "
          f"{len(settings.ordered())} candidates, {f'clip factor {clip:g}' if clip else 'no clip'}; "
          f"cache {cache or 'in memory only'}", flush=True)
    result = search_steps(settings, on_result=lambda e: print(
        f"  {list(e.steps)}: success {e.success:.2f}{' (cached)' if e.from_cache else ''}", flush=True))
    print(format_search(result))
    save_search(result, args.out, n_train)
    clip_flag = f" --clip-factor {clip:g}" if clip else ""
    print(f"wrote {args.out}: rti_steps {list(result.chosen)}{'' if result.met else ' (target not met)'} "
          f"(use: rtidp eval --checkpoint {ckpt} --sampler rti --rti-steps-file {args.out}{clip_flag})")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    import torch

    from rtidp.deploy import CONTROLLER_BACKENDS
    from rtidp.evaluate.bench import PAPER_LOOP, bench, format_bench, interleaved, resized_policy, startup
    from rtidp.evaluate.compare import observation_sample
    from rtidp.interop import load_policy_any
    from rtidp.paths import check_writable_file
    from rtidp.sampling.factory import RTI_DEFAULT, SamplerSpec

    known = (*CONTROLLER_BACKENDS, PAPER_LOOP)
    unknown = [b for b in args.backend if b not in known]
    if unknown:
        raise ValueError(f"--backend {','.join(unknown)} unknown; expected a comma-separated subset of {','.join(known)}")
    check_positive(rounds=args.rounds)
    if not args.batch or min(args.batch) < 1:
        raise ValueError(f"--batch sizes must be >= 1, got {','.join(map(str, args.batch)) or 'none'}")
    check_positive(calls=args.calls, threads=args.threads)
    if args.warmup < 0:
        raise ValueError(f"--warmup must be >= 0, got {args.warmup}")
    if args.json:
        check_writable_file(args.json, "--json")
    ckpt = checkpoint_arg(args)
    torch.set_num_threads(args.threads)
    policy = load_policy_any(ckpt, args.trust_pickle)
    if policy.method != "dp":
        raise ValueError(f"bench times DP's samplers; time a {policy.method.upper()} policy with "
                         "rtidp compare --rows (see configs/compare/pusht_baselines.json)")
    paper_rti = SamplerSpec("rti", rti_steps=(2, 1, 0))  # the paper's method: raw guess
    specs = [SamplerSpec("ddpm"), SamplerSpec("ddim", 3), paper_rti, RTI_DEFAULT]
    obs = observation_sample(policy)
    if args.down_dims:
        policy = resized_policy(policy, args.down_dims)
    n_params = policy.n_parameters()
    rows = []
    for backend in args.backend:
        rows += bench(policy, specs, batches=args.batch, backend=backend, n_calls=args.calls, warmup=args.warmup, obs=obs)
    for r in rows:
        r.update(down_dims=list(policy.cfg.model.down_dims), parameters=n_params, random_weights=bool(args.down_dims))
    size = f"random weights, down_dims {list(policy.cfg.model.down_dims)}" if args.down_dims else "trained weights"
    print(f"{ckpt.name} ({size}, {n_params / 1e6:.1f} M parameters), {args.threads} threads, {args.calls} timed calls "
          f"after {args.warmup} warm-up; "
          "speed-up relative to the first sampler (DDPM-100) at the same batch and backend")
    print(format_bench(rows))
    contenders = [(PAPER_LOOP, paper_rti), ("eager", paper_rti), ("jit", paper_rti), ("graph", paper_rti), ("graph", RTI_DEFAULT)]
    side = interleaved(policy, contenders, obs, rounds=args.rounds, calls=max(1, args.calls // args.rounds) * 2,
                       warmup=args.warmup)
    fwd = {r["backend"]: r["forward_ms_median"] for r in rows if r["batch"] == 1}
    for r in side:
        f = fwd.get(r["backend"])
        r["overhead"] = r["pred_ms_median"] / (r["nfe"] * f) if f else None
    print(f"\nSide by side, batch 1, {args.rounds} alternating rounds (speed-up against the paper's loop; overhead: "
          "prediction / (NFE x forward of the same backend, from the table above)):")
    for r in side:
        over = f", overhead {r['overhead']:.2f}" if r.get("overhead") else ""
        print(f"  {r['sampler']:<22} {r['backend']:<10} median {r['pred_ms_median']:7.2f} ms  p90 {r['pred_ms_p90']:7.2f} ms  "
              f"{r['speedup_vs_first']:.2f}x{over}")
    start = startup(policy, RTI_DEFAULT) if "graph" in args.backend else {}
    if start:
        print(f"\nStart-up of the default controller (graph backend, batch 1): build {start['cold_build_s']:.2f} s, first call "
              f"(full denoise) {start['cold_first_call_s']:.2f} s, first warm call {start['cold_first_warm_call_s']:.2f} s with an "
              f"empty compile cache; {start['warm_build_s']:.2f} / {start['warm_first_call_s']:.2f} / "
              f"{start['warm_first_warm_call_s']:.2f} s with it filled")
    write_json(args.json, {"rows": rows, "side_by_side": side, "startup": start, "threads": args.threads,
                           "down_dims": list(policy.cfg.model.down_dims), "parameters": n_params})
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    import torch

    from rtidp.deploy.export import export_policy
    from rtidp.interop import load_policy_any
    from rtidp.paths import check_writable_dir

    spec = sampler_spec(args)
    ckpt = checkpoint_arg(args)
    if not ckpt.exists():
        return missing(ckpt)
    check_writable_dir(args.out, "--out")
    torch.set_num_threads(args.threads)
    policy = load_policy_any(ckpt, args.trust_pickle)
    print(f"exporting {ckpt} ({spec.label}) to {args.out}: the first prediction unrolls every DDPM step, "
          "which takes a few minutes for a full-size network", flush=True)
    meta = export_policy(policy, args.out, spec, source=ckpt)
    print(f"wrote {args.out}/{{first.onnx,warm.onnx,policy.json,runner.py}} in {meta['export_s']} s; run it with "
          f"onnxruntime alone: `from runner import OnnxRTIPolicy` (in {args.out})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from rtidp.deploy import CONTROLLER_BACKENDS, DEFAULT_BACKEND
    from rtidp.tasks import TASKS as ROBOSUITE_TASKS

    p = argparse.ArgumentParser(prog="rtidp", description="Real-Time Iteration for Diffusion Policy")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train a diffusion policy from a config file")
    t.add_argument("--config", required=True, help="JSON config (see configs/)")
    t.add_argument("--out", help="output directory (default runs/<config name>)")
    t.add_argument("--resume", help="training checkpoint to resume from (e.g. runs/x/latest.safetensors)")
    t.add_argument("--max-steps", type=int, help="stop after this many steps (the LR schedule keeps the config's)")
    t.add_argument("--dataset", help="override the dataset path")
    t.add_argument("--threads", type=int, help="torch threads (default: the config's)")
    t.add_argument("--overwrite", action="store_true", help="replace a run already in --out (default: refuse)")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("eval", help="evaluate a policy in the simulator")
    add_checkpoint_args(e)
    add_sampler_args(e)
    e.add_argument("--n-action-steps", type=int, help="actions executed per prediction (default: RTI 1, else the policy's own, e.g. 8)")
    e.add_argument("--episodes", type=int, default=50)
    e.add_argument("--seed-start", type=int, default=100000)
    e.add_argument("--max-steps", type=int, help="episode cap in env steps (default: the task's, Push-T 300, Lift/Can 400)")
    e.add_argument("--workers", type=int, default=2, help="worker processes")
    e.add_argument("--batch", type=int, default=1, help="episodes per policy call inside a worker")
    e.add_argument("--start", default="dp", choices=["dp", "gym"], help="Diffusion Policy's start states or gym-pusht's")
    e.add_argument("--json", help="write the full result (with per-episode scores) here")
    e.add_argument("--video", help="write GIFs of the first --video-episodes episodes into this folder")
    e.add_argument("--video-episodes", type=int, default=2)
    e.add_argument("--threads", type=int, help="torch threads per worker (default: cores / workers)")
    e.add_argument("--backend", default=DEFAULT_BACKEND, choices=CONTROLLER_BACKENDS,
                   help="how the network and warm steps run (default graph: traced network and one compiled graph per "
                        "warm step, checked against eager when built; eager: plain PyTorch)")
    e.set_defaults(func=cmd_eval)

    i = sub.add_parser("import", help="convert a diffusion_policy .ckpt or a LeRobot policy folder into an rtidp checkpoint")
    i.add_argument("source", help="diffusion_policy .ckpt file or LeRobot DiffusionPolicy folder")
    i.add_argument("--out", required=True, help="output .safetensors file")
    add_trust_pickle_arg(i)
    i.add_argument("--overwrite", action="store_true")
    i.set_defaults(func=cmd_import)

    d = sub.add_parser("demos", help="scripted-expert demonstrations in robosuite, written as robomimic hdf5")
    d.add_argument("task", choices=sorted(ROBOSUITE_TASKS))
    d.add_argument("--episodes", type=int, default=200, help="successful demonstrations to keep")
    d.add_argument("--out", required=True, help="output .hdf5 file")
    d.add_argument("--workers", type=int, default=2)
    d.add_argument("--seed-start", type=int, default=0, help="first reset seed (evaluation uses 100000..)")
    d.add_argument("--overwrite", action="store_true")
    d.add_argument("--json", help="write the collection figures here")
    d.set_defaults(func=cmd_demos)

    k = sub.add_parser("tune-k", help="choose RTI's start step K' offline (contraction analysis + empirical error)")
    add_checkpoint_args(k)
    k.add_argument("--tolerance", type=float, default=1.0,
                   help="max score of the criterion (default 1: RTI no farther from A_0 than a fresh resample)")
    k.add_argument("--criterion", default="empirical", choices=["empirical", "deviation", "bound", "local"])
    k.add_argument("--max-k", type=int, default=20, help="largest candidate K'")
    k.add_argument("--pairs", type=int, default=64, help="consecutive observation pairs from the dataset")
    k.add_argument("--split", default="val", choices=["val", "train"], help="episodes the pairs come from")
    k.add_argument("--seed", type=int, default=0)
    k.add_argument("--threads", type=int, default=2)
    k.add_argument("--dataset", help="override the dataset path")
    k.add_argument("--clip-factor", type=float, help="snap the guess's discrete dims to +-1/factor, as RTI-clip does")
    k.add_argument("--guess", choices=["raw", "renoise"], default="renoise",
                   help="the warm start to choose K' for (default renoise, as `rtidp eval --sampler rti`); stored in --out")
    k.add_argument("--tail", choices=["repeat", "extrapolate"], default="repeat", help="how the shifted guess's end is filled")
    k.add_argument("--out", default="results/rti_steps.json", help="where to write the chosen step list")
    k.set_defaults(func=cmd_tune_k)

    c = sub.add_parser("compare", help="DP vs DDIM vs RTI on the same seeds: score, NFE, latency, speed-up")
    add_checkpoint_args(c)
    c.add_argument("--episodes", type=int, default=50)
    c.add_argument("--seed-start", type=int, default=100000)
    c.add_argument("--workers", type=int, default=2)
    c.add_argument("--latency-calls", type=int, default=100, help="timed predictions per sampler at batch 1")
    c.add_argument("--rti-steps-file", default="results/rti_steps.json", help="automatic K' from `rtidp tune-k`")
    c.add_argument("--rows", metavar="FILE.json",
                   help='rows to compare instead of the defaults: a JSON list of {"name", "sampler": {SamplerSpec '
                        'fields}, "n_action_steps", optional "checkpoint" (relative to the working folder)}, e.g. '
                        'configs/compare/pusht_rti_sweep.json')
    c.add_argument("--out", default="results/pusht_compare")
    c.add_argument("--skip", action="append", default=[], metavar="ROW",
                   help="leave out a row by its name, e.g. 'DDPM-100, 1 action' (the slowest: 300 x 100 NFE per episode)")
    c.add_argument("--backend", default=DEFAULT_BACKEND, choices=CONTROLLER_BACKENDS,
                   help="how the network and warm steps run, for the rollouts and the latency columns (default graph)")
    c.set_defaults(func=cmd_compare)

    x = sub.add_parser("export", help="write the first prediction and the RTI warm step as ONNX, with an onnxruntime-only runner")
    add_checkpoint_args(x)
    add_sampler_args(x)
    x.set_defaults(sampler="rti")
    x.add_argument("--out", default="runs/export", help="folder for first.onnx, warm.onnx, policy.json, runner.py")
    x.add_argument("--threads", type=int, default=2)
    x.set_defaults(func=cmd_export)

    ss = sub.add_parser("search-steps", help="smallest RTI step list whose success is within --tolerance of DP's "
                                              "(bisection over candidates sorted by NFE; evaluations cached)")
    add_checkpoint_args(ss, required=True)
    ss.add_argument("--candidates", type=parse_candidate_lists, metavar="LISTS",
                    help="semicolon-separated step lists, e.g. '0;1,0;2,1,0' (default: [K'..0] for K' in 0,1,2,4,6,9,12,15,18)")
    ss.add_argument("--tolerance", type=float, default=0.05, help="a list meets the target at success >= DP's - tolerance")
    ss.add_argument("--episodes", type=int, default=50)
    ss.add_argument("--seed-start", type=int, default=200000, help="tuning seeds (keep them apart from the results' 100000..)")
    ss.add_argument("--clip-factor", type=float,
                    help="RTI-clip factor (default: 10 when the policy has discrete dims and no scale_factor, else none)")
    ss.add_argument("--n-action-steps", type=int, default=1, help="actions executed per RTI prediction")
    ss.add_argument("--max-steps", type=int, help="episode cap (default: the task's)")
    ss.add_argument("--workers", type=int, default=2)
    ss.add_argument("--threads", type=int, help="torch threads per worker (default: cores / workers)")
    ss.add_argument("--cache", help="record of finished evaluations (default runs/eval_cache/<task>.jsonl)")
    ss.add_argument("--no-cache", action="store_true", help="run every evaluation again, record nothing")
    ss.add_argument("--out", default="results/rti_steps_search.json",
                    help="the chosen list, readable by `rtidp eval --rti-steps-file`, with every evaluation")
    ss.set_defaults(func=cmd_search_steps)

    b = sub.add_parser("bench", help="per-prediction latency of each sampler beside the bare network forward")
    add_checkpoint_args(b)
    b.add_argument("--batch", type=parse_int_list, default=(1, 10), help="batch sizes, e.g. 1,10")
    b.add_argument("--rounds", type=int, default=10, help="alternating rounds of the side-by-side timing")
    b.add_argument("--backend", type=lambda s: s.split(","), default=[DEFAULT_BACKEND, "eager", "paper-loop"],
                   help="comma-separated: graph (default: traced network + one compiled graph per warm step), jit, jit-opt, "
                        "onnx, eager (each checked against eager), paper-loop (RTI as the paper's code runs it)")
    b.add_argument("--calls", type=int, default=200, help="timed calls per measurement")
    b.add_argument("--warmup", type=int, default=20)
    b.add_argument("--threads", type=int, default=2)
    b.add_argument("--down-dims", type=parse_int_list, metavar="D1,D2,...",
                   help="time a randomly initialised network of this size instead (e.g. 256,512,1024: diffusion_policy's "
                        "default, the size most users' checkpoints have), with the checkpoint's other settings")
    b.add_argument("--json", help="write the rows here")
    b.set_defaults(func=cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    from rtidp.config import ConfigError
    from rtidp.data.replay import DatasetError
    from rtidp.model.checkpoint import CheckpointError
    from rtidp.theory.tune import StepsFileError

    import logging

    args = build_parser().parse_args(argv)
    lib = logging.getLogger("rtidp")  # the library's notes on stderr; other libraries' loggers untouched
    if not lib.handlers:
        lib.addHandler(logging.StreamHandler())
        lib.setLevel(logging.INFO)
    set_checkout_defaults()  # inherited by worker processes
    try:
        return int(args.func(args) or 0)
    except (CheckpointError, DatasetError, ConfigError, StepsFileError, FileNotFoundError, FileExistsError, ValueError,
            FloatingPointError, NotImplementedError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
