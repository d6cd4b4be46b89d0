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
import json
import platform
import time
from pathlib import Path

from rtidp.evaluate.cache import EvalCache, eval_key
from rtidp.evaluate.compare import Row, compare, format_markdown, write_outputs
from rtidp.evaluate.rollout import EvalConfig, evaluate, group_per_worker
from rtidp.sampling.factory import SamplerSpec
from rtidp.theory.tune import load_steps

CANDIDATE_KS = (0, 1, 2, 4, 6, 9, 12, 15, 18)
CLIP_FACTOR = 10.0


def success_key(checkpoint: str, spec: SamplerSpec, n_action: int, episodes: int, seed_start: int,
                max_steps: int | None) -> str:
    return eval_key(checkpoint, spec.to_dict(), n_action, episodes, seed_start, max_steps)


def success(checkpoint: str, spec: SamplerSpec, n_action: int, episodes: int, seed_start: int, workers: int,
            max_steps: int | None = None, cache: EvalCache | None = None) -> dict:
    key = success_key(checkpoint, spec, n_action, episodes, seed_start, max_steps)
    if cache is not None and (hit := cache.get(key)) is not None:
        return hit
    cfg = EvalConfig(checkpoint=checkpoint, sampler=spec, n_episodes=episodes, seed_start=seed_start,
                     n_action_steps=n_action, workers=workers, batch=group_per_worker(episodes, workers), max_steps=max_steps)
    s = evaluate(cfg, progress=False)
    r = {"sampler": spec.label, "spec": spec.to_dict(), "checkpoint": checkpoint, "n_action_steps": n_action,
         "success_rate": s.success_rate, "nfe": s.nfe_per_prediction, "wall_s": s.eval_wall_time_s,
         "mean_steps": sum(e["steps"] for e in s.episodes) / len(s.episodes)}
    if cache is not None:
        cache.put(key, r)
    return r


def cached(checkpoint: str, steps: tuple[int, ...], clip: float | None, args) -> dict | None:
    spec = SamplerSpec("rti", rti_steps=steps, clip_factor=clip)
    return args.cache.get(success_key(checkpoint, spec, 1, args.episodes, args.tune_seed_start, args.max_steps))


def search(name: str, checkpoint: str, clip: float | None, auto: list[int] | None, target: float, args,
           fixed: list[int] | None = None) -> dict:
    """Smallest step list (by NFE) whose success reaches `target`, by bisection over the candidates sorted by
    length (success is taken to grow with the list: each 50-episode robosuite evaluation costs minutes here);
    the auto K' list is one candidate. If none reaches the target, the best one tried is kept. `fixed` skips
    the search (keeps that list and reports only the candidates already in the cache)."""
    lists = [tuple(range(int(k), -1, -1)) for k in args.ks.split(",")]
    if auto and tuple(auto) not in lists:
        lists.append(tuple(auto))
    lists = sorted(set(lists), key=len)
    if fixed is not None:  # no search: report the candidates already evaluated, keep `fixed`
        tried = [r for steps in lists if (r := cached(checkpoint, steps, clip, args)) is not None]
        for r in tried:
            r["auto"] = bool(auto) and list(auto) == list(r["spec"]["rti_steps"])
        return {"strategy": name, "chosen": list(fixed), "met": None, "tried": tried, "fixed": True,
                "candidates": [list(x) for x in lists]}
    tried, lo, hi, first_met = [], 0, len(lists) - 1, None
    while lo <= hi:
        mid = (lo + hi) // 2
        steps = lists[mid]
        r = success(checkpoint, SamplerSpec("rti", rti_steps=steps, clip_factor=clip), 1, args.episodes,
                    args.tune_seed_start, args.workers, args.max_steps, args.cache)
        r["auto"] = bool(auto) and tuple(auto) == steps
        tried.append(r)
        met = r["success_rate"] >= target - 1e-9
        print(f"  {name} {list(steps)}: success {r['success_rate']:.2f} (target {target:.2f}){' [auto]' if r['auto'] else ''}",
              flush=True)
        if met:
            first_met, hi = mid, mid - 1
        else:
            lo = mid + 1
    tried.sort(key=lambda r: len(r["spec"]["rti_steps"]))
    if first_met is not None:
        chosen = list(lists[first_met])
    else:
        best = max(tried, key=lambda r: (r["success_rate"], -len(r["spec"]["rti_steps"])))
        chosen = list(best["spec"]["rti_steps"])
    return {"strategy": name, "chosen": chosen, "met": first_met is not None, "tried": tried,
            "candidates": [list(x) for x in lists]}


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
    ap.add_argument("--task", required=True, choices=["lift", "can"])
    ap.add_argument("--raw", help="policy trained on raw gripper actions (default checkpoints/<task>.safetensors)")
    ap.add_argument("--scaled", help="policy trained with gripper/10 (default checkpoints/<task>_scale.safetensors)")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--tune-seed-start", type=int, default=200000)
    ap.add_argument("--seed-start", type=int, default=100000)
    ap.add_argument("--tolerance", type=float, default=0.05)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--latency-calls", type=int, default=100)
    ap.add_argument("--ks", default=",".join(map(str, CANDIDATE_KS)), help="candidate K' (lists [K'..0])")
    ap.add_argument("--max-steps", type=int, help="episode cap (default: the task's, 400)")
    ap.add_argument("--out", help="default results/robomimic_<task>")
    ap.add_argument("--clip-k", type=int, help="skip RTI-clip's search and use [K..0] (cached evaluations still listed)")
    ap.add_argument("--scale-k", type=int, help="skip RTI-scale's search and use [K..0]")
    ap.add_argument("--skip-rows", default="", help="comma-separated row kinds to leave out: dp-scaled, ddim-scale")
    ap.add_argument("--search-only", action="store_true", help="stop after the search (search.{json,md}); no comparison")
    ap.add_argument("--no-cache", action="store_true", help="re-run search evaluations recorded in runs/eval_cache/<task>.jsonl")
    args = ap.parse_args()
    from rtidp.cli import set_checkout_defaults

    set_checkout_defaults()
    args.skip = {x.strip() for x in args.skip_rows.split(",") if x.strip()}
    if unknown := args.skip - {"dp-scaled", "ddim-scale"}:  # checked before minutes of search, not after
        ap.error(f"--skip-rows: unknown row kinds {sorted(unknown)}")
    args.cache = EvalCache(None if args.no_cache else Path(f"runs/eval_cache/{args.task}.jsonl"))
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

    print(f"search on seeds {args.tune_seed_start}..{args.tune_seed_start + args.episodes - 1}", flush=True)
    dp_tune = success(raw, SamplerSpec("ddpm"), 8, args.episodes, args.tune_seed_start, args.workers, args.max_steps,
                      args.cache)
    target = dp_tune["success_rate"] - args.tolerance
    print(f"  DP success {dp_tune['success_rate']:.2f} -> target {target:.2f}", flush=True)
    fixed = {k: None if v is None else list(range(v, -1, -1)) for k, v in (("clip", args.clip_k), ("scale", args.scale_k))}
    clip = search("RTI-clip", raw, CLIP_FACTOR, auto["clip"], target, args, fixed["clip"])
    scale = search("RTI-scale", scaled, None, auto["scale"], target, args, fixed["scale"])
    search_out = {"task": args.task, "tune_seed_start": args.tune_seed_start, "episodes": args.episodes,
                  "tolerance": args.tolerance, "dp": dp_tune, "target": target, "searches": [clip, scale],
                  "candidate_ks": args.ks}
    (out / "search.json").write_text(json.dumps(search_out, indent=2) + "\n")
    (out / "search.md").write_text(search_markdown(search_out))
    if args.search_only:
        print(f"wrote {out}/search.json, search.md ({time.perf_counter() - t0:.0f} s)")
        return

    c, s = clip["chosen"], scale["chosen"]
    rows = [Row("DP (DDPM-100, 8 actions)", SamplerSpec("ddpm"), 8, raw)]
    if "dp-scaled" not in args.skip:
        rows.append(Row("DP (DDPM-100, 8 actions), scaled policy", SamplerSpec("ddpm"), 8, scaled))
    # DDIM with each RTI step count; scale's may be left out when it differs from clip's
    ddim_lens = [len(s)] if len(c) == len(s) else ([] if "ddim-scale" in args.skip else [len(s)]) + [len(c)]
    rows += [Row(f"DDIM-{n} cold, 1 action", SamplerSpec("ddim", n), 1, raw) for n in ddim_lens]
    rows += [
        Row(f"RTI-clip {c}", SamplerSpec("rti", rti_steps=tuple(c), clip_factor=CLIP_FACTOR), 1, raw),
        Row(f"RTI-scale {s}", SamplerSpec("rti", rti_steps=tuple(s)), 1, scaled),
    ]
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
