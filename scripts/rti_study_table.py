"""Tabulate results/rti_study/runs/*.json (written by scripts/rti_study.sh) into results/rti_study/README.md."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

RUNS = Path("results/rti_study/runs")
SEARCH, CONFIRM = ("200000", "300000"), ("600000", "700000")


def label(d: dict) -> str:
    return f"{d['sampler'].replace(',chunk', '')}, {d['n_action_steps']} action{'s' if d['n_action_steps'] > 1 else ''}"


def hist_text(h: dict) -> str:
    total = sum(h.values())
    return ", ".join(f"{k}: {100 * v / total:.1f}%" for k, v in sorted(h.items(), key=lambda kv: int(kv[0]))) if total else "-"


def table(runs: dict, seeds: tuple[str, ...], title: str) -> list[str]:
    lines = [f"### {title}", "", "| name | sampler | " + " | ".join(f"seeds {s}.. score / success" for s in seeds)
             + " | mean score | mean success | NFE/pred (all) | NFE/action | NFE distribution |",
             "|---|---|" + "---:|" * len(seeds) + "---:|---:|---:|---:|---|"]
    rows = [(n, r) for n, r in runs.items() if all(s in r for s in seeds)]
    for name, r in sorted(rows, key=lambda nr: -sum(nr[1][s]["success_rate"] for s in seeds)):
        d = [r[s] for s in seeds]
        cells = " | ".join(f"{x['score_mean']:.3f} / {x['success_rate']:.2f}" for x in d)
        hist: dict = defaultdict(int)
        for x in d:
            for k, v in (x.get("nfe_histogram") or {}).items():
                hist[k] += v
        nfe = sum(x["nfe_per_prediction"] for x in d) / len(d)
        spread = hist_text(hist) if len(hist) > 1 else "-"
        lines.append(f"| {name} | `{label(d[0])}` | {cells} | {sum(x['score_mean'] for x in d) / len(d):.3f} | "
                     f"{sum(x['success_rate'] for x in d) / len(d):.3f} | {nfe:.2f} | {nfe / d[0]['n_action_steps']:.2f} | {spread} |")
    return lines + [""]


def main() -> None:
    runs: dict = defaultdict(dict)
    robo: dict = defaultdict(dict)
    for f in sorted(RUNS.glob("*_*.json")):
        name, seed = f.stem.rsplit("_", 1)
        task = name.split("_", 1)[0]
        (robo if task in ("can", "lift") else runs)[name][seed] = json.loads(f.read_text())
    text = [
        "# Push-T warm-start study (issue 16)",
        "",
        "Every row: `rtidp eval` of `checkpoints/pusht_state.safetensors`, 50 episodes per seed range (Diffusion Policy's",
        "start states), batch 25, 2 workers, this machine (x86_64, 2 cores). Made by `bash scripts/rti_study.sh` (the",
        "exact arguments of every row are there); table by `python scripts/rti_study_table.py`. NFE/pred is the mean over",
        "every prediction of the run including each episode's first (DDPM-100, or DDIM-k for rows with --first-kind ddim); the",
        "distribution is the share of predictions at each NFE. Success = coverage > 0.95 within 300 steps; score = max coverage / 0.95, capped at 1.",
        "",
    ]
    text += table(runs, SEARCH, "Search seeds (every variant; the choice was made here)")
    text += table(runs, CONFIRM, "Confirmation seeds (used by nothing else)")
    text += ["### robosuite Can and Lift (RTI-clip, factor 10; raw-gripper policies checkpoints/{can,lift}.safetensors)", "",
             "Chosen on Push-T; on Can only seeds 200000 were looked at before the other ranges ran. Score = success here.", "",
             "| name | sampler | seeds: success | NFE/pred (all) | NFE/action |", "|---|---|---|---:|---:|"]
    for name, r in sorted(robo.items()):
        d = next(iter(r.values()))
        cells = ", ".join(f"{s}..: {x['success_rate']:.2f}" for s, x in sorted(r.items()))
        nfe = sum(x["nfe_per_prediction"] for x in r.values()) / len(r)
        text.append(f"| {name} | `{label(d)}` | {cells} | {nfe:.2f} | {nfe / d['n_action_steps']:.2f} |")
    text.append("")
    Path("results/rti_study/README.md").write_text("\n".join(text))
    print("\n".join(text))


if __name__ == "__main__":
    main()
