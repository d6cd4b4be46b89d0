"""`rtidp compare` rows: rows files (round trip, errors), default rows per task, and --rows through the command."""

from __future__ import annotations

from dataclasses import replace

import json
from pathlib import Path

import pytest
import torch

from conftest import lift_config, tiny_config, tiny_policy
from rtidp.evaluate.compare import (RowsFileError, Row, default_rows, load_rows, row_to_json, rows_from_json,
                                    save_rows)
from rtidp.sampling.factory import SamplerSpec

SWEEP = Path(__file__).parents[1] / "configs" / "compare" / "pusht_rti_sweep.json"
ROWS = [
    Row("DP", SamplerSpec("ddpm"), 8),
    Row("RTI-clip [3,1,0] renoise", replace(SamplerSpec.paper(), rti_steps=(3, 1, 0), guess="renoise", clip_factor=10.0), 1),
    Row("DDIM-10 first", replace(SamplerSpec.paper(), num_inference_steps=10, first_kind="ddim", step_kind="ddim"), 2, "other.safetensors"),
    Row("DDIM-3", SamplerSpec("ddim", 3), 1),
]


def test_rows_file_round_trip(tmp_path):
    path = tmp_path / "rows.json"
    save_rows(ROWS, path)
    assert load_rows(path) == ROWS
    data = json.loads(path.read_text())
    assert data[0] == {"name": "DP", "sampler": {"kind": "ddpm"}, "n_action_steps": 8}  # defaults left out
    assert data[2]["checkpoint"] == "other.safetensors" and "checkpoint" not in data[1]
    assert data[1]["sampler"]["rti_steps"] == [3, 1, 0]
    # every SamplerSpec field spelled out reads the same
    full = [{**row_to_json(r), "sampler": {k: list(v) if isinstance(v, tuple) else v for k, v in r.spec.to_dict().items()}}
            for r in ROWS]
    assert rows_from_json(full) == ROWS


@pytest.mark.parametrize("path", sorted(SWEEP.parent.glob("*.json")), ids=lambda p: p.name)
def test_bundled_rows_files_load_and_name_bundled_checkpoints(path):
    rows = load_rows(path)
    assert rows and len({r.name for r in rows}) == len(rows)
    root = Path(__file__).parents[1]
    for r in rows:
        assert r.checkpoint is None or (root / r.checkpoint).is_file(), (r.name, r.checkpoint)


def test_sweep_config_holds_the_rti_sweep_variants():
    rows = load_rows(SWEEP)
    assert len(rows) == 13 and len({r.name for r in rows}) == 13
    assert rows[0] == Row("DP: DDPM-100, 8 actions", SamplerSpec("ddpm"), 8, reference=True)
    assert rows[-1] == Row("DDIM-3 cold, 1 action", SamplerSpec("ddim", 3), 1)
    by_name = {r.name: r for r in rows}
    assert by_name["RTI [20,10,0] renoise"].spec == replace(SamplerSpec.paper(), rti_steps=(20, 10, 0), guess="renoise")
    assert by_name["RTI [2,1,0] raw, 4 actions"].n_action_steps == 4
    assert by_name["RTI [2,1,0] raw, DDIM-10 first"].spec == replace(SamplerSpec.paper(), num_inference_steps=10, first_kind="ddim")


GOOD = {"name": "r", "sampler": {"kind": "rti", "rti_steps": [2, 1, 0]}, "n_action_steps": 1}


@pytest.mark.parametrize("data, message", [
    ({"rows": []}, "expected a non-empty JSON list of rows"),
    ([], "expected a non-empty JSON list of rows"),
    (["DP"], "row 0: expected an object"),
    ([{**GOOD, "name": ""}], "row 0: field 'name' must be a non-empty string"),
    ([GOOD, {**GOOD, "name": "x", "actions": 1}], "row 1 ('x'): unknown field(s) ['actions']"),
    ([{**GOOD, "sampler": "rti"}], "row 0 ('r'): field 'sampler' must be an object"),
    ([{**GOOD, "sampler": {"kind": "rti", "steps": [1, 0]}}], "unknown field(s) ['sampler.steps']"),
    ([{**GOOD, "sampler": {"rti_steps": [1, 0]}}], "field 'sampler.kind' is missing"),
    ([{**GOOD, "sampler": {"kind": "dpm"}}], "row 0 ('r'): field 'sampler': unknown sampler 'dpm'"),
    ([{**GOOD, "sampler": {"kind": "rti", "rti_steps": "2,1,0"}}], "field 'sampler.rti_steps' must be a list"),
    ([{**GOOD, "sampler": {"kind": "rti", "rti_steps": [0, 1]}}], "field 'sampler.rti_steps' is invalid"),
    ([{**GOOD, "sampler": {"kind": "rti", "clip_factor": -1}}], "field 'sampler': clip_factor must be a positive"),
    ([{**GOOD, "sampler": {"kind": "rti", "guess": 1}}], "field 'sampler.guess' must be a string"),
    ([{k: v for k, v in GOOD.items() if k != "n_action_steps"}], "field 'n_action_steps' must be an integer >= 1"),
    ([{**GOOD, "n_action_steps": True}], "field 'n_action_steps' must be an integer >= 1"),
    ([{**GOOD, "n_action_steps": 0}], "field 'n_action_steps' must be an integer >= 1"),
    ([{**GOOD, "checkpoint": ""}], "field 'checkpoint' must be a non-empty path"),
    ([GOOD, GOOD], "row 1 ('r'): field 'name' repeats"),
])
def test_rows_file_errors_name_the_row_and_field(tmp_path, data, message):
    path = tmp_path / "rows.json"
    path.write_text(json.dumps(data))
    with pytest.raises(RowsFileError) as e:
        load_rows(path)
    assert message in str(e.value) and str(path) in str(e.value)


def test_rows_file_missing_or_not_json(tmp_path):
    with pytest.raises(RowsFileError, match="rows file not found"):
        load_rows(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("[{")
    with pytest.raises(RowsFileError, match="not valid JSON"):
        load_rows(tmp_path / "bad.json")


def test_default_rows_follow_the_task_and_discrete_strategy(tmp_path):
    pusht = default_rows(None, tiny_config())
    assert len(pusht) == 9 and [r.reference for r in pusht] == [True] + [False] * 8
    assert pusht[-1].spec == SamplerSpec.default() and pusht[-1].n_action_steps == 8 and pusht[4].spec == SamplerSpec.paper()
    lift = default_rows(None, lift_config(tmp_path / "x.hdf5"))  # raw gripper: RTI-clip
    assert lift[:2] == [Row("DP (DDPM-100, 8 actions)", SamplerSpec("ddpm"), 8, reference=True),
                        Row("RTI-clip [2,1,0]", replace(SamplerSpec.paper(), rti_steps=(2, 1, 0), clip_factor=10.0), 1)]
    assert lift[2].spec.clip_factor == 10.0 and lift[2].spec.rti_steps == SamplerSpec.default().rti_steps
    scaled = default_rows([4, 3, 2, 1, 0], lift_config(tmp_path / "x.hdf5", scale=10.0))  # trained on gripper/10
    assert [r.name for r in scaled][-1] == "RTI auto K'=4 (raw)"
    assert all(r.spec.clip_factor is None for r in scaled) and scaled[-1].spec.rti_steps == (4, 3, 2, 1, 0)
    tuned = default_rows(replace(SamplerSpec.paper(), rti_steps=(3, 2, 1, 0), guess="renoise"), tiny_config())
    assert tuned[-1].name == "RTI auto K'=3 (renoise)" and tuned[-1].spec.guess == "renoise"


def fake_compare(calls: list):
    """Stands in for rtidp.evaluate.compare.compare: records the rows, returns results of the right shape."""

    def run(checkpoint, rows, n_episodes=50, seed_start=100000, workers=2, latency_calls=100, **kw):
        calls.append(rows)
        score = {"n_action_steps": 1, "score_mean": 0.5, "score_std": 0.1, "success_rate": 0.0, "n_episodes": n_episodes}
        latency = {"nfe": 3.0, "pred_ms_median": 1.0, "pred_ms_p90": 2.0}
        return [{"name": r.name, "checkpoint": r.checkpoint or checkpoint, "score": score, "latency": latency,
                 "speedup_vs_dp": None} for r in rows]

    return run


@pytest.fixture
def lift_policy(tmp_path):
    from rtidp.model.checkpoint import save_policy

    path = tmp_path / "lift.safetensors"
    save_policy(path, tiny_policy(lift_config(tmp_path / "unused.hdf5"), torch.randn(50, 19), torch.rand(50, 7) * 2 - 1))
    return path


def test_cli_compare_rows_and_task_defaults(tmp_path, monkeypatch, capsys, lift_policy):
    import rtidp.evaluate.compare as cmp
    from rtidp.cli import main

    monkeypatch.chdir(tmp_path)  # no results/rti_steps.json here
    calls: list = []
    monkeypatch.setattr(cmp, "compare", fake_compare(calls))
    assert main(["compare", "--checkpoint", str(lift_policy), "--episodes", "2", "--out", "defaults"]) == 0
    assert [r.name for r in calls[-1]] == ["DP (DDPM-100, 8 actions)", "RTI-clip [2,1,0]",
                                           "RTI-clip [30,15,7,3,0] renoise, 8 actions (default)"]
    assert (tmp_path / "defaults" / "compare.md").read_text().startswith("Task lift_lowdim")
    rows = tmp_path / "rows.json"
    save_rows([ROWS[0], ROWS[1], ROWS[3]], rows)
    assert main(["compare", "--checkpoint", str(lift_policy), "--rows", str(rows), "--skip", "DDIM-3", "--out", "o"]) == 0
    assert calls[-1] == [ROWS[0], ROWS[1]]
    assert f"--rows {rows} --skip 'DDIM-3'" in (tmp_path / "o" / "compare.md").read_text()
    capsys.readouterr()


@pytest.mark.parametrize("rows, message", [
    ([Row("far", replace(SamplerSpec.paper(), rti_steps=(200, 0)), 1)], "row 'far' does not suit its policy"),
    ([Row("mine", SamplerSpec("ddpm"), 8, "missing.safetensors")], "row 'mine': checkpoint not found: missing"),
    ([Row("long", SamplerSpec("ddpm"), 99)], "row 'long' does not suit its policy"),
])
def test_cli_compare_rows_checked_before_any_rollout(tmp_path, monkeypatch, capsys, lift_policy, rows, message):
    import rtidp.evaluate.compare as cmp
    from rtidp.cli import main

    monkeypatch.chdir(tmp_path)
    calls: list = []
    monkeypatch.setattr(cmp, "compare", fake_compare(calls))
    save_rows(rows, tmp_path / "rows.json")
    assert main(["compare", "--checkpoint", str(lift_policy), "--rows", "rows.json", "--out", "o"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and calls == []
    (tmp_path / "bad.json").write_text('[{"name": "x"}]')
    assert main(["compare", "--checkpoint", str(lift_policy), "--rows", "bad.json", "--out", "o"]) == 2
    assert "bad.json: row 0 ('x'): field 'sampler'" in capsys.readouterr().err
