"""Discrete gripper actions on a robosuite task: DP vs DDIM vs RTI-clip vs RTI-scale, with the step lists chosen.

1. Search (tuning seeds, default 200000..): DP's success on those seeds, then RTI-clip (factor 10, raw-gripper
   policy) and RTI-scale (policy trained on gripper/10) over step lists [K'..0] of growing length, plus the
   automatic K' of `rtidp tune-k` for each policy; each strategy keeps the smallest list whose success is within
   `--tolerance` (0.05) of DP's, found by bisection over the candidates (success assumed to grow with K').
   Finished evaluations are recorded in runs/eval_cache/<task>.jsonl, so an interrupted search resumes.
2. Report (held-out seeds, default 100000..): one `compare` run of DP, DDIM with each chosen step count, and the
   chosen RTI-clip / RTI-scale lists, with success, NFE and batch-1 prediction times.

Usage: python scripts/robomimic_compare.py --task lift [--episodes 50] [--out results/robomimic_lift]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path

from rtidp.evaluate.compare import Row, compare, format_markdown, write_outputs
from rtidp.evaluate.search import (DEFAULT_KS, Evaluation, SearchSettings, cached_candidates, dp_reference,
                                   lists_from_ks, search_steps)
from rtidp.sampling.factory import STUDY_CLIP_FACTOR, SamplerSpec
from rtidp.tasks import TASKS
from rtidp.sampling.specfile import load_steps

CLIP_FACTOR = STUDY_CLIP_FACTOR  # 10


def tried_row(ev: Evaluation, auto: list[int] | None) -> dict:
    """One search.json row: the cached record, marked when it is the automatic K' list."""
    return {**ev.record(), "auto": bool(auto) and list(auto) == list(ev.steps)}


def search(name: str, checkpoint: str, clip: float | None, auto: list[int] | None, dp: Evaluation, args,
           fixed: list[int] | None = None) -> dict:
    """rtidp.evaluate.search over [K'..0] for --ks plus the automatic K' list, as a search.json entry.
    `fixed` skips the search (keeps that list and reports only the candidates already in the cache)."""
    lists = list(lists_from_ks([int(k) for k in args.ks.split(",")]))
    if auto and tuple(auto) not in lists:
        lists.append(tuple(auto))
    settings = SearchSettings(checkpoint, tuple(lists), seed_start=args.tune_seed_start, episodes=args.search_episodes,
                              tolerance=args.tolerance, max_steps=args.max_steps, clip_factor=clip, n_action_steps=1,
                              workers=args.workers, cache=args.cache)
    candidates = [list(x) for x in settings.ordered()]
    if fixed is not None:
        tried = [tried_row(e, auto) for e in cached_candidates(settings)]
        return {"strategy": name, "chosen": list(fixed), "met": None, "tried": tried, "fixed": True,
                "candidates": candidates}
    target = dp.success - args.tolerance

    def show(ev: Evaluation) -> None:
        mark = " [auto]" if auto and list(auto) == list(ev.steps) else ""
        print(f"  {name} {list(ev.steps)}: success {ev.success:.2f} (target {target:.2f}){mark}", flush=True)

    res = search_steps(settings, dp=dp, on_result=show)
    return {"strategy": name, "chosen": list(res.chosen), "met": res.met,
            "tried": [tried_row(e, auto) for e in res.evaluated], "candidates": candidates}


def search_markdown(search_out: dict) -> str:
    """The search table: every step list tried per strategy, its success and mean episode length."""
    lines = [f"Step-list search, {search_out['task']}, seeds {search_out['tune_seed_start']}.."
             f"{search_out['tune_seed_start'] + search_out['episodes'] - 1} ({search_out['episodes']} episodes): "
             f"DP (DDPM-100, 8 actions) success {search_out['dp']['success_rate']:.2f} "
             f"(mean {search_out['dp']['mean_steps']:.1f} steps/episode), target >= {search_out['target']:.2f}", "",
             "| strategy | steps | NFE | success | steps/episode | auto K' | chosen |", "|---|---|---:|---:|---:|---|---|"]
    for srch in search_out["searches"]:
        for r in srch["tried"]:
            st = list(r["spec"]["rti_steps"])
            lines.append(f"| {srch['strategy']} | {st} | {len(st)} | {r['success_rate']:.2f} | {r['mean_steps']:.1f} | "
                         f"{'yes' if r['auto'] else ''} | {'**yes**' if st == list(srch['chosen']) else ''} |")
    for srch in search_out["searches"]:
        if srch.get("fixed"):
            lines.append(f"\n{srch['strategy']}: search skipped (--clip-k/--scale-k); {srch['chosen']} used; "
                         "the rows above are its earlier evaluations from the cache.")
        elif not srch["met"]:
            lines.append(f"\n{srch['strategy']}: no candidate reached the target; the best one tried is kept.")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", required=True, choices=[t.removesuffix("_lowdim") for t in TASKS])
    ap.add_argument("--raw", help="policy trained on raw gripper actions (default checkpoints/<task>.safetensors)")
    ap.add_argument("--scaled", help="policy trained with gripper/10 (default checkpoints/<task>_scale.safetensors)")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--tune-seed-start", type=int, default=200000)
    ap.add_argument("--seed-start", type=int, default=100000)
    ap.add_argument("--tolerance", type=float, default=0.05)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--latency-calls", type=int, default=100)
    ap.add_argument("--ks", default=",".join(map(str, DEFAULT_KS)), help="candidate K' (lists [K'..0])")
    ap.add_argument("--max-steps", type=int, help="episode cap (default: the task's, 400)")
    ap.add_argument("--out", help="default results/robomimic_<task>")
    ap.add_argument("--clip-k", type=int, help="skip RTI-clip's search and use [K..0] (cached evaluations still listed)")
    ap.add_argument("--scale-k", type=int, help="skip RTI-scale's search and use [K..0]")
    ap.add_argument("--skip-rows", default="", help="comma-separated row kinds to leave out: dp-scaled, ddim-scale, ddim (every DDIM row)")
    ap.add_argument("--search-episodes", type=int, help="episodes per search evaluation (default: --episodes)")
    ap.add_argument("--default-row", action="store_true",
                    help="also compare rtidp's default warm start (SamplerSpec.default() with the clip guess) on the raw policy")
    ap.add_argument("--search-only", action="store_true", help="stop after the search (search.{json,md}); no comparison")
    ap.add_argument("--no-cache", action="store_true", help="re-run search evaluations recorded in runs/eval_cache/<task>.jsonl")
    args = ap.parse_args()
    from rtidp.checkout import set_checkout_defaults

    set_checkout_defaults()
    args.search_episodes = args.search_episodes or args.episodes
    args.skip = {x.strip() for x in args.skip_rows.split(",") if x.strip()}
    if unknown := args.skip - {"dp-scaled", "ddim-scale", "ddim"}:  # checked before minutes of search, not after
        ap.error(f"--skip-rows: unknown row kinds {sorted(unknown)}")
    args.cache = None if args.no_cache else Path(f"runs/eval_cache/{args.task}.jsonl")
    raw = args.raw or f"checkpoints/{args.task}.safetensors"
    scaled = args.scaled or f"checkpoints/{args.task}_scale.safetensors"
    out = Path(args.out or f"results/robomimic_{args.task}")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    auto = {}
    for key in ("clip", "scale"):
        f = out / f"rti_steps_{key}.json"
        auto[key] = load_steps(f) if f.is_file() else None
        if auto[key] is None:
            print(f"note: {f} not found (run rtidp tune-k); searching without the automatic K' candidate")

    print(f"search on seeds {args.tune_seed_start}..{args.tune_seed_start + args.search_episodes - 1}", flush=True)
    dp = dp_reference(SearchSettings(raw, seed_start=args.tune_seed_start, episodes=args.search_episodes,
                                     tolerance=args.tolerance, max_steps=args.max_steps, workers=args.workers,
                                     cache=args.cache))
    dp_tune = dp.record()
    target = dp.success - args.tolerance
    print(f"  DP success {dp.success:.2f} -> target {target:.2f}", flush=True)
    fixed = {k: None if v is None else list(range(v, -1, -1)) for k, v in (("clip", args.clip_k), ("scale", args.scale_k))}
    clip = search("RTI-clip", raw, CLIP_FACTOR, auto["clip"], dp, args, fixed["clip"])
    scale = search("RTI-scale", scaled, None, auto["scale"], dp, args, fixed["scale"])
    search_out = {"task": args.task, "tune_seed_start": args.tune_seed_start, "episodes": args.search_episodes,
                  "tolerance": args.tolerance, "dp": dp_tune, "target": target, "searches": [clip, scale],
                  "candidate_ks": args.ks}
    (out / "search.json").write_text(json.dumps(search_out, indent=2) + "\n")
    (out / "search.md").write_text(search_markdown(search_out))
    if args.search_only:
        print(f"wrote {out}/search.json, search.md ({time.perf_counter() - t0:.0f} s)")
        return

    c, s = clip["chosen"], scale["chosen"]
    rows = [Row("DP (DDPM-100, 8 actions)", SamplerSpec("ddpm"), 8, raw, reference=True)]
    if "dp-scaled" not in args.skip:
        rows.append(Row("DP (DDPM-100, 8 actions), scaled policy", SamplerSpec("ddpm"), 8, scaled))
    # DDIM with each RTI step count; scale's may be left out when it differs from clip's
    ddim_lens = [len(s)] if len(c) == len(s) else ([] if "ddim-scale" in args.skip else [len(s)]) + [len(c)]
    ddim_lens = [] if "ddim" in args.skip else ddim_lens
    rows += [Row(f"DDIM-{n} cold, 1 action", SamplerSpec("ddim", n), 1, raw) for n in ddim_lens]
    rows += [
        Row(f"RTI-clip {c}", dataclasses.replace(SamplerSpec.paper(), rti_steps=tuple(c), clip_factor=CLIP_FACTOR), 1, raw),
        Row(f"RTI-scale {s}", dataclasses.replace(SamplerSpec.paper(), rti_steps=tuple(s)), 1, scaled),
    ]
    if args.default_row:
        d = dataclasses.replace(SamplerSpec.default(), clip_factor=CLIP_FACTOR)
        rows.append(Row(f"RTI-clip default {list(d.rti_steps)} renoise, 8 actions", d, 8, raw))
    results = compare(raw, rows, args.episodes, args.seed_start, args.workers, args.latency_calls,
                      max_steps=args.max_steps)
    header = (
        f"robosuite {args.task} (Panda, OSC_POSE delta, 20 Hz), scripted demonstrations; {args.episodes} episodes "
        f"(seeds {args.seed_start}..{args.seed_start + args.episodes - 1}), cap {results[0]['score']['max_steps']} steps; "
        f"score = success. RTI step lists chosen on seeds {args.tune_seed_start}.. (search.md): smallest within "
        f"{args.tolerance} of DP's success. Latency: batch 1, {platform.machine()} CPU, 2 threads, eager, after warm-up. "
        f"Command: `python scripts/robomimic_compare.py --task {args.task}`; demonstrations: "
        f"results/robomimic_{args.task}/demos.json\n"
    )
    write_outputs(results, out, header)
    print(format_markdown(results))
    print(f"wrote {out}/compare.md, search.md ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
