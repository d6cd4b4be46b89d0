"""Bad input gets a clear one-line error before any work, nothing on disk changes, and nothing hangs.

Each case is one a careful new user hit (issue 11's probe table) or one like it; CLI cases assert the exit
status and the message, API cases the exception and its text.
"""

from __future__ import annotations

from dataclasses import replace

import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import kill_and_resume, synthetic_dataset, tiny_config, tiny_policy
from rtidp.cli import main
from rtidp.config import ConfigError, PolicyConfig
from rtidp.data.replay import DatasetError, ReplayBuffer
from rtidp.evaluate.compare import format_markdown
from rtidp.evaluate.executors import LocalExecutor, Task
from rtidp.evaluate.rollout import EvalConfig
from rtidp.model.checkpoint import CheckpointError, atomic_save, load_policy, read_file, save_policy
from rtidp.sampling.factory import SamplerSpec
from rtidp.train.loop import Trainer

ROOT = Path(__file__).resolve().parents[1]
LIFT = ROOT / "checkpoints" / "lift.safetensors"


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "tiny.safetensors"
    save_policy(path, tiny_policy())
    return path


def _run(capsys, *argv) -> tuple[int, str]:
    t0 = time.perf_counter()
    rc = main(list(map(str, argv)))
    assert time.perf_counter() - t0 < 30, f"probe {argv} took over 30 s"
    return rc, capsys.readouterr().err


def _tree(path: Path) -> dict[str, str]:
    """Every file under `path` with its content hash, to show nothing changed."""
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("args, message", [
    (["--sampler", "rti", "--rti-steps", "1,2,0"], "strictly descending"),
    (["--sampler", "rti", "--rti-steps", ","], "RTI step list is empty"),
    (["--sampler", "rti", "--n-action-steps", "-1"], "n_action_steps"),
    (["--n-action-steps", "0"], "n_action_steps"),
    (["--sampler", "ddim", "--num-inference-steps", "0"], "num_inference_steps must be a positive integer"),
    (["--sampler", "ddpm", "--rti-steps", "2,1,0"], "--rti-steps only apply to --sampler rti"),
    (["--sampler", "ddim", "--clip-factor", "10"], "--clip-factor only apply to --sampler rti"),
    (["--sampler", "rti", "--clip-factor", "-1"], "clip_factor must be a positive number"),
    (["--sampler", "rti", "--rti-steps", "2,1,0", "--rti-steps-file", "x.json"], "not both"),
    (["--episodes", "0"], "n_episodes"),
    (["--batch", "0"], "batch"),
    (["--workers", "0"], "workers"),
    (["--max-steps", "0"], "max_steps"),
    (["--threads", "0"], "threads"),
    (["--sampler", "rti", "--n-action-steps", "16"], "does not fit in the horizon"),
    (["--json", "/dev/null/out.json"], "--out /dev/null/out.json: /dev/null is not a directory"),
    (["--video", "/dev/null"], "--video /dev/null exists and is not a directory"),
])
def test_eval_arguments_fail_before_work(capsys, tiny_ckpt, tmp_path, args, message):
    rc, err = _run(capsys, "eval", "--checkpoint", tiny_ckpt, *args)
    assert rc == 2 and message in err and "Traceback" not in err
    assert err.count("\n") == 1


def test_hangs_are_gone(tiny_ckpt):
    """Both once looped for ever: a failing worker initialiser respawned, and n_action_steps -1 spun."""
    for extra in (["--sampler", "rti", "--rti-steps", "1,2,0", "--workers", "2"], ["--n-action-steps", "-1"]):
        p = subprocess.run([sys.executable, "-m", "rtidp.cli", "eval", "--checkpoint", str(tiny_ckpt), *extra],
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and "error:" in p.stderr and "Traceback" not in p.stderr, p.stderr[-500:]


def test_worker_pool_ends_with_the_load_error(tmp_path):
    """A policy that fails to load in a worker ends the run with its error (in this process and in a pool)."""
    cfg = EvalConfig(checkpoint=str(tmp_path / "gone.safetensors"), n_episodes=2, workers=2, batch=1)
    tasks = [Task(0, (1,)), Task(0, (2,))]
    with pytest.raises(CheckpointError, match="not found"):
        list(LocalExecutor(1).run([cfg], tasks))
    t0 = time.perf_counter()
    with pytest.raises(CheckpointError, match="not found"):
        list(LocalExecutor(2).run([cfg], tasks))
    assert time.perf_counter() - t0 < 60


@pytest.mark.skipif(not LIFT.is_file(), reason="bundled Lift checkpoint missing")
def test_push_t_only_options_refused_for_lift(capsys):
    rc, err = _run(capsys, "eval", "--checkpoint", LIFT, "--start", "gym", "--episodes", "1")
    assert rc == 2 and "--start gym applies to Push-T only" in err


def _config_file(tmp_path, edit) -> Path:
    d = tiny_config().to_dict()
    edit(d)
    p = tmp_path / "cfg.json"
    p.write_text(json.dumps(d))
    return p


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["train"].update(max_steps=0), "train.max_steps must be an integer >= 1"),
    (lambda d: d["train"].update(max_steps=-5), "train.max_steps"),
    (lambda d: d["train"].update(batch_size=0), "train.batch_size"),
    (lambda d: d["train"].update(checkpoint_every=0), "train.checkpoint_every"),
    (lambda d: d["train"].update(lr=float("nan")), "train.lr must be a positive finite number"),
    (lambda d: d["data"].update(n_obs_steps=0), "data.n_obs_steps"),
    (lambda d: d["data"].update(val_ratio=1.0), "data.val_ratio must be in [0, 1)"),
    (lambda d: d["data"].update(val_ratio=-0.1), "data.val_ratio"),
    (lambda d: d["data"].update(horizon=9), "data.horizon must be divisible by 2"),
    (lambda d: d["model"].update(n_groups=7), "divisible by model.n_groups (7)"),
    (lambda d: d["noise"].update(prediction_type="v"), "noise.prediction_type must be 'epsilon'"),
    (lambda d: d["noise"].update(beta_schedule="cosine-ish"), "noise.beta_schedule"),
    (lambda d: d["data"].update(max_train_episodes="all"), "data.max_train_episodes"),
    (lambda d: d["discrete"].update(dims=[5]), "discrete.dims must index the 2 action dims"),
])
def test_train_configs_are_checked_when_loaded(capsys, tmp_path, edit, message):
    cfg = _config_file(tmp_path, edit)
    with pytest.raises(ConfigError, match=message.replace("(", "\\(").replace(")", "\\)").replace("[", "\\[")):
        PolicyConfig.load(cfg)
    rc, err = _run(capsys, "train", "--config", cfg, "--out", tmp_path / "run")
    assert rc == 2 and message in err
    assert not (tmp_path / "run").exists()


def test_train_refuses_to_overwrite_a_run(capsys, tmp_path, pusht_zarr):  # the dataset is checked first
    run = tmp_path / "run"
    tr = Trainer(tiny_config(max_steps=10, checkpoint_every=5), run, data=synthetic_dataset(n_episodes=2))
    tr.run(progress=False)
    before = _tree(run)
    cfg = _config_file(tmp_path, lambda d: None)
    rc, err = _run(capsys, "train", "--config", cfg, "--out", run)
    assert rc == 2 and "already holds a run" in err and "--overwrite" in err
    assert _tree(run) == before
    rc, err = _run(capsys, "train", "--config", cfg, "--out", run, "--resume", run / "nope.safetensors")
    assert rc == 2 and "not found" in err and _tree(run) == before
    rc, err = _run(capsys, "train", "--config", cfg, "--out", run, "--max-steps", "0")
    assert rc == 2 and "--max-steps must be >= 1" in err
    other = tmp_path / "other"
    Trainer(tiny_config(max_steps=5, checkpoint_every=5), other, data=synthetic_dataset(n_episodes=2)).run(progress=False)
    rc, err = _run(capsys, "train", "--config", cfg, "--out", run, "--resume", other / "latest.safetensors")
    assert rc == 2 and "already holds a run" in err and _tree(run) == before  # resuming another run into this one


def test_overwrite_clears_the_old_runs_files(tmp_path):
    from rtidp.train.loop import clear_run, existing_run_files

    run = tmp_path / "run"
    Trainer(tiny_config(max_steps=10, checkpoint_every=5, snapshot_every=5), run,
            data=synthetic_dataset(n_episodes=2)).run(progress=False)
    assert existing_run_files(run) and list((run / "snapshots").glob("*.safetensors"))
    clear_run(run)
    assert not existing_run_files(run) and not list((run / "snapshots").glob("*.safetensors"))


def test_interrupted_saves_are_cleaned_and_the_snapshot_remade(tmp_path):
    data = synthetic_dataset(n_episodes=2)
    cfg = tiny_config(max_steps=20, checkpoint_every=10, snapshot_every=10)
    tr = Trainer(cfg, tmp_path, data=data)
    tr.run(max_steps=10, progress=False)
    snap = tmp_path / "snapshots" / "step_000010.safetensors"
    snap.unlink()  # as if killed while writing it: only a temporary file is left
    dead = 2 ** 22 + 12345
    stale = [tmp_path / f".latest.safetensors.{dead}.tmp", tmp_path / "snapshots" / f".step_000010.safetensors.{dead}.tmp"]
    for s in stale:
        s.write_bytes(b"partial")
    again = Trainer(cfg, tmp_path, data=data)
    again.load(tmp_path / "latest.safetensors")
    again.run(progress=False)
    assert snap.is_file() and load_policy(snap).info["step"] == 10
    assert not any(s.exists() for s in stale)


def test_kill_minus_9_during_training_then_resume_is_exact(tmp_path, pusht_zarr):
    """A real `rtidp train` process killed with SIGKILL, resumed, ends bit-identical to an uninterrupted run."""
    cfg = _config_file(tmp_path, lambda d: d["train"].update(max_steps=400, checkpoint_every=5, snapshot_every=0,
                                                               val_every=5, batch_size=8))
    ta, _, tb = kill_and_resume(cfg, tmp_path)
    assert ta.keys() == tb.keys() and all(torch.equal(ta[k], tb[k]) for k in ta)


def _bad_meta_checkpoint(tmp_path, tiny_ckpt, edit):
    tensors, meta = read_file(tiny_ckpt)
    edit(meta, tensors)
    out = tmp_path / "bad.safetensors"
    atomic_save(tensors, meta, out)
    return out


def test_checkpoints_with_bad_contents_are_named(tmp_path, tiny_ckpt):
    bogus = _bad_meta_checkpoint(tmp_path, tiny_ckpt, lambda m, t: m["config"]["noise"].update(beta_schedule="bogus"))
    with pytest.raises(CheckpointError, match="noise.beta_schedule"):
        load_policy(bogus)
    zero = _bad_meta_checkpoint(tmp_path, tiny_ckpt, lambda m, t: t["action_normalizer/scale"].zero_())
    with pytest.raises(CheckpointError, match="action_normalizer.scale is 0 in dims \\[0, 1\\]"):
        load_policy(zero)


def _tiny_zarr(path: Path) -> Path:
    import zarr

    root = zarr.open(str(path), mode="w")
    root.create_dataset("data/action", data=np.arange(40, dtype=np.float32).reshape(20, 2), chunks=(5, 2))
    root.create_dataset("meta/episode_ends", data=np.array([10, 20]))
    return path


def test_missing_or_corrupt_zarr_chunks_are_errors_not_zeros(tmp_path):
    z = _tiny_zarr(tmp_path / "buf.zarr")
    assert ReplayBuffer(z).get("action")[7, 1] == 15
    (z / "data" / "action" / "1.0").unlink()
    with pytest.raises(DatasetError, match="1 of its 4 chunks missing"):
        ReplayBuffer(z).get("action")
    z2 = _tiny_zarr(tmp_path / "buf2.zarr")
    (z2 / "data" / "action" / "2.0").write_bytes(b"\x00garbage")
    with pytest.raises(DatasetError, match="cannot decode 'data/action'"):
        ReplayBuffer(z2).get("action")


@pytest.mark.parametrize("argv, message", [
    (["bench", "--backends", "foo"], "--backends foo unknown"),
    (["bench", "--batches", "0"], "--batches sizes must be >= 1"),
    (["bench", "--calls", "0"], "--calls must be >= 1"),
    (["tune-k", "--tolerance", "0"], "--tolerance must be a positive number"),
    (["tune-k", "--pairs", "0"], "--pairs must be >= 1"),
    (["tune-k", "--out", "/dev/null/steps.json"], "/dev/null is not a directory"),
    (["compare", "--episodes", "0"], "n_episodes"),
    (["demos", "lift_lowdim", "--out", "/dev/null/x.hdf5"], "/dev/null is not a directory"),
    (["demos", "lift_lowdim", "--out", "x.hdf5", "--episodes", "0"], "--episodes must be >= 1"),
    (["import", "missing.ckpt", "--out", "x.safetensors"], "not found"),
])
def test_other_commands_check_arguments_first(capsys, tmp_path, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    rc, err = _run(capsys, *argv)
    assert rc == 2 and message in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_sampler_specs_validate_and_compare_without_dp_row():
    with pytest.raises(ValueError, match="unknown sampler"):
        SamplerSpec("ddpn")
    with pytest.raises(ValueError, match="guess"):
        replace(SamplerSpec.paper(), guess="noisy")
    lat = {"nfe": 3.0, "pred_ms_median": 20.0, "pred_ms_p90": 25.0}
    score = {"n_action_steps": 1, "score_mean": 0.5, "score_std": 0.1, "success_rate": 0.2}
    table = format_markdown([{"name": "RTI [2,1,0]", "checkpoint": "x", "score": score, "latency": lat, "speedup_vs_dp": None}])
    assert table.rstrip().endswith("| - |")


# ----- the second round (issue 28): the table in tests/bad_inputs.py, also run by scripts/probe_cli.py -----
def test_second_round_of_bad_inputs_fail_in_one_line_and_keep_every_file(tmp_path, capsys, monkeypatch):
    from bad_inputs import cases, digest

    table = cases(tmp_path)
    assert len(table) >= 80
    monkeypatch.chdir(tmp_path)
    failed = []
    for case in table:
        before = digest(case.keep)
        with monkeypatch.context() as m:
            for mod in case.block:
                m.setitem(sys.modules, mod, None)
            rc, err = _run(capsys, *case.argv)
        if rc != 2 or err.count("\n") != 1 or case.message not in err or "Traceback" in err or digest(case.keep) != before:
            failed.append(f"{case.name}: rc {rc}, {err[-300:]!r}")
    assert failed == []


@pytest.mark.parametrize("which", ["Ctrl-C during eval (2 workers)", "Ctrl-C during train",
                                   "kill -9 during a re-export over a complete export"])
def test_interrupts_end_in_one_line_and_keep_the_complete_export(tmp_path, pusht_zarr, which):
    from bad_inputs import interrupt_cases, run_interrupt

    case = next(c for c in interrupt_cases(tmp_path) if c.name == which)
    assert run_interrupt(case) == ""


def test_a_second_train_into_a_running_one_is_refused(tmp_path, capsys, pusht_zarr):
    from bad_inputs import small_train_config

    from rtidp.paths import run_lock

    run = tmp_path / "run"
    with run_lock(run):  # as a running `rtidp train` holds it (flock: a second open file conflicts, same process too)
        rc, err = _run(capsys, "train", "--config", small_train_config(tmp_path / "c.json"), "--out", run)
    assert rc == 2 and "is in use by another run" in err and list(run.iterdir()) == []


def test_staged_export_and_kept_results(tmp_path, monkeypatch):
    from rtidp.paths import OutputPathError, save_result, staged_folder

    out = tmp_path / "export"
    out.mkdir()
    (out / "a").write_text("old")
    with pytest.raises(KeyboardInterrupt), staged_folder(out, ["a"]) as stage:
        (stage / "a").write_text("new")
        raise KeyboardInterrupt
    assert (out / "a").read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["export"]
    with staged_folder(out, ["a"]) as stage:
        (stage / "a").write_text("new")
    assert (out / "a").read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["export"]

    def full(*a):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", full)
    with pytest.raises(OutputPathError, match="No space left on device.*the result is saved in") as e:
        save_result(out / "a", "the result", "--out")
    kept = Path(str(e.value).rsplit(" ", 1)[-1])
    assert kept.read_text() == "the result" and (out / "a").read_text() == "new"
    kept.unlink()


def test_api_inputs_are_named_errors():
    from rtidp.control.controller import RTIController
    from rtidp.control.realtime import RealTimeExecutor

    ctl = RTIController.from_policy(tiny_policy(), SamplerSpec.default(), backend="eager")
    for obs, message in ((np.zeros((0, 20)), "batch of 0"), (np.zeros((2, 20), bool), "dtype bool"),
                         (np.ones((2, 20), complex), "dtype complex128"), (np.array([[None] * 20]), "dtype object"),
                         (torch.zeros(2, 20, dtype=torch.complex64), "dtype torch.complex64")):
        with pytest.raises(ValueError, match=message):
            ctl.select_action(obs)
    wrong = RTIController.from_policy(tiny_policy(), SamplerSpec("ddim", 3), eps=lambda x, t, c: x[:, :1])
    with pytest.raises(ValueError, match=r"eps returned \(2, 1, 2\); it must return a tensor of the sample's shape \(2, 16, 2\)"):
        wrong.select_action(np.zeros((2, 20)))
    for kw, message in (({"extra_latency_s": float("nan")}, "extra_latency_s"), ({"rate_hz": float("inf")}, "rate_hz")):
        with pytest.raises(ValueError, match=message):
            RealTimeExecutor(ctl, **{"rate_hz": 10.0, **kw})
    ex = RealTimeExecutor(ctl, 10.0)
    with pytest.raises(ValueError, match="one seed per environment"):
        ex.run([object(), object()], [1], 5)
    ex.close()


def test_trust_pickle_says_what_it_admits(tmp_path, caplog):
    import collections

    from bad_inputs import dp_checkpoint

    from rtidp.interop.diffusion_policy import load_dp_checkpoint
    from rtidp.interop.safe_pickle import UnsafePickleError

    ckpt = dp_checkpoint(tmp_path / "c.ckpt", lambda c: {**c, "extra": collections.Counter("ab")})
    with pytest.raises(UnsafePickleError, match="collections.Counter"):
        load_dp_checkpoint(ckpt)
    with caplog.at_level("WARNING", logger="rtidp"):
        load_dp_checkpoint(ckpt, trust_pickle=True)
    assert "--trust-pickle" in caplog.text and "collections.Counter" in caplog.text
    plain = dp_checkpoint(tmp_path / "t.ckpt", lambda c: {**c, "task": "pusht"})  # once an AttributeError
    assert load_dp_checkpoint(plain).cfg.task == "pusht_state"  # from task_name
