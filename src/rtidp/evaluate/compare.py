"""Side-by-side comparison of samplers on one policy: score on the same seeds, latency at batch 1.

Scores come from batched closed-loop rollouts (rtidp.evaluate.rollout); prediction times from
rtidp.evaluate.bench at batch 1 on real dataset observations, so both are the public pieces users run.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from rtidp.evaluate.rollout import EvalConfig, evaluate, group_per_worker
from rtidp.sampling.factory import SamplerSpec


@dataclass(frozen=True)
class Row:
    """One compared configuration: a sampler, how many actions run per prediction, and (optionally) its own policy."""

    name: str
    spec: SamplerSpec
    n_action_steps: int
    checkpoint: str | None = None  # None: the comparison's checkpoint


def default_rows(auto_steps: list[int] | None) -> list[Row]:
    rows = [
        Row("DP (DDPM-100, 8 actions)", SamplerSpec("ddpm"), 8),
        Row("DDPM-100, 1 action", SamplerSpec("ddpm"), 1),
        Row("DDIM-3 cold, 1 action", SamplerSpec("ddim", 3), 1),
        Row("DDIM-10 cold, 1 action", SamplerSpec("ddim", 10), 1),
        Row("RTI [2,1,0]", SamplerSpec("rti", rti_steps=(2, 1, 0)), 1),
        Row("RTI [3,1,0]", SamplerSpec("rti", rti_steps=(3, 1, 0)), 1),
    ]
    if auto_steps is not None:
        rows.append(Row(f"RTI auto K'={auto_steps[0]}", SamplerSpec("rti", rti_steps=tuple(auto_steps)), 1))
    return rows


def observation_sample(checkpoint: str, n: int = 256, seed: int = 0) -> torch.Tensor:
    """Real (n, To, obs_dim) observation histories from the policy's dataset, for latency timing."""
    from rtidp.data.dataset import build_dataset
    from rtidp.interop import load_policy_any

    policy = load_policy_any(checkpoint)
    data = build_dataset(policy.cfg)
    idx = torch.randint(len(data.train_windows), (n,), generator=torch.Generator().manual_seed(seed))
    obs, _ = data.batch(data.train_windows, idx)
    return obs[:, : policy.n_obs_steps]


def compare(
    checkpoint: str,
    rows: list[Row],
    n_episodes: int = 50,
    seed_start: int = 100000,
    workers: int = 2,
    latency_calls: int = 100,
    threads: int = 2,
    max_steps: int | None = None,
    progress: bool = True,
    backend: str = "eager",
) -> list[dict[str, Any]]:
    """Evaluate every row on the same seeds, then time each at batch 1; returns one result dict per row."""
    from rtidp.evaluate.bench import bench
    from rtidp.interop import load_policy_any

    batch = group_per_worker(n_episodes, workers)
    results = []
    bar = tqdm(total=len(rows) * (n_episodes + 1), desc="compare", unit="ep", dynamic_ncols=True, disable=not progress)
    for row in rows:
        bar.set_postfix_str(row.name)
        cfg = EvalConfig(checkpoint=row.checkpoint or checkpoint, sampler=row.spec, n_episodes=n_episodes,
                         seed_start=seed_start, n_action_steps=row.n_action_steps, workers=workers, batch=batch,
                         max_steps=max_steps)
        summary = evaluate(cfg, progress=False)
        bar.update(n_episodes)
        results.append({"name": row.name, "checkpoint": cfg.checkpoint, "score": summary.to_json()})
    torch.set_num_threads(threads)
    loaded: dict[str, tuple[Any, torch.Tensor]] = {}
    for res, row in zip(results, rows):
        bar.set_postfix_str(f"latency {row.name}")
        ckpt = res["checkpoint"]
        if ckpt not in loaded:
            loaded[ckpt] = (load_policy_any(ckpt), observation_sample(ckpt))
        policy, obs = loaded[ckpt]
        calls = latency_calls if row.spec.kind == "rti" or (row.spec.num_inference_steps or 100) < 50 else max(20, latency_calls // 5)
        res["latency"] = bench(policy, [row.spec], batches=(1,), backend=backend, n_calls=calls, warmup=5, obs=obs)[0]
        bar.update(1)
    bar.close()
    dp = next((r["latency"]["pred_ms_median"] for r, row in zip(results, rows) if row.name.startswith("DP")), None)
    for res in results:  # no speed-up column without a DP row to measure it against
        res["speedup_vs_dp"] = None if dp is None else dp / res["latency"]["pred_ms_median"]
    return results


def format_markdown(results: list[dict[str, Any]], header: str = "") -> str:
    """The comparison table; a policy column appears when rows use different checkpoints."""
    with_policy = len({r.get("checkpoint") for r in results}) > 1
    lines = [header] if header else []
    lines += [
        "| sampler |" + (" policy |" if with_policy else "")
        + " actions/pred | score (mean ± std) | success | NFE/pred (steady) | pred ms median | pred ms p90 | speed-up vs DP |",
        "|---|" + ("---|" if with_policy else "") + "---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        s, lat = r["score"], r["latency"]
        policy = f" {Path(r['checkpoint']).stem} |" if with_policy else ""
        lines.append(
            f"| {r['name']} |{policy} {s['n_action_steps']} | {s['score_mean']:.3f} ± {s['score_std']:.3f} | "
            f"{s['success_rate']:.2f} | {lat['nfe']:.0f} | {lat['pred_ms_median']:.2f} | "
            f"{lat['pred_ms_p90']:.2f} | {'-' if r['speedup_vs_dp'] is None else format(r['speedup_vs_dp'], '.1f') + 'x'} |"
        )
    return "\n".join(lines) + "\n"


def plot(results: list[dict[str, Any]], path: Path) -> None:
    """Score against prediction latency (log scale), one labelled point per sampler."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for r in results:
        x, y = r["latency"]["pred_ms_median"], r["score"]["score_mean"]
        ax.errorbar(x, y, yerr=r["score"]["score_std"] / max(1, r["score"]["n_episodes"]) ** 0.5, fmt="o", capsize=3)
        ax.annotate(r["name"], (x, y), textcoords="offset points", xytext=(5, 4), fontsize=8)
    ax.set_xscale("log")
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.set_xlabel("prediction time, median ms (batch 1)")
    ax.set_ylabel("mean score (± s.e.m.)")
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_outputs(results: list[dict[str, Any]], out: Path, header: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "compare.md").write_text(format_markdown(results, header))
    (out / "compare.json").write_text(json.dumps(results, indent=2) + "\n")
    plot(results, out / "compare.png")
