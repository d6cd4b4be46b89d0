"""Can failure modes (rtidp.evaluate.diagnostics): the observer, the categories, the table and a tiny run."""

from __future__ import annotations

import argparse
import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from conftest import lift_config, tiny_policy
from rtidp.evaluate import diagnostics as dg


def can_obs(z: float, eef: float = 0.1) -> np.ndarray:
    o = np.zeros(23, dtype=np.float32)
    o[2], o[7] = z, eef  # can height; can-to-gripper vector
    return o


def test_trace_records_grip_flips_lift_and_bin():
    trace = dg.CanTrace(2)
    env = SimpleNamespace(sim_env=SimpleNamespace(object_id=0, not_in_bin=lambda pos, oid: pos[2] < 0.9))
    for i in range(2):
        trace.start(i, can_obs(0.8))
    grip = [-1, 1, 1, -1, 1]
    for k, g in enumerate(grip):
        trace.step(0, np.array([0, 0, 0, 0, 0, 0, g]), can_obs(0.8 + 0.05 * k, eef=0.05))
        trace.step(1, np.array([0, 0, 0, 0, 0, 0, -1]), can_obs(0.8))
    for i in range(2):
        trace.finish(i, env)
    assert trace.grip[0] == grip and trace.lift[0] == pytest.approx(0.2) and trace.in_bin == [True, False]
    assert trace.close_dist[0] == pytest.approx(0.05) and np.isnan(trace.close_dist[1])
    assert trace.lift[1] == 0.0


def test_categories_in_order():
    assert dg.episode_category(True, False, 0.0, False) == "success"
    assert dg.episode_category(False, False, 0.3, True) == "no-close"
    assert dg.episode_category(False, True, dg.LIFT_M - 1e-3, True) == "missed"
    assert dg.episode_category(False, True, 0.1, True) == "in-bin"
    assert dg.episode_category(False, True, 0.1, False) == "elsewhere"


def test_settings_from_script_arguments():
    ns = argparse.Namespace(checkpoint="c.safetensors", sampler="rti", num_inference_steps=None, rti_steps="3,1,0",
                            guess="renoise", clip_factor=10.0, n_action_steps=2, episodes=4, seed_start=9,
                            max_steps=50, workers=3, json=None, summarise=None)
    s = dg.DiagnosticSettings.from_args(ns)
    assert s.rti_steps == (3, 1, 0) and s.spec().label == "rti[3,1,0]-renoise,clip10"
    assert dg.seed_groups(s) == [[9, 10], [11, 12]]
    assert dg.seed_groups(dataclasses.replace(s, episodes=1)) == [[9]]
    with pytest.raises(ValueError, match="--episodes"):
        dataclasses.replace(s, episodes=0)
    with pytest.raises(ValueError, match="unknown sampler"):
        dataclasses.replace(s, sampler="dpm")


def run_json(checkpoint: str, categories: list[str], flips: list[int], **args) -> dict:
    a = {"checkpoint": checkpoint, "sampler": "rti", "num_inference_steps": None, "rti_steps": "2,1,0",
         "guess": "raw", "clip_factor": None, "n_action_steps": 1, "seed_start": 300000, **args}
    return {"args": a, "episodes": [{"category": c, "gripper_flips": f} for c, f in zip(categories, flips)]}


def test_summary_table(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps(run_json(
        "checkpoints/can_scale.safetensors", ["success", "in-bin", "elsewhere", "missed"], [2, 4, 6, 1])))
    (tmp_path / "b.json").write_text(json.dumps(run_json(
        "runs/can/policy.safetensors", ["success", "lifted"], [3, 5], sampler="ddpm", rti_steps=[2, 1, 0])))
    (tmp_path / "c.json").write_text(json.dumps(run_json(
        "checkpoints/can.safetensors", ["no-close"], [0], rti_steps="6,5,4,3,2,1,0", clip_factor=10.0)))
    lines = dg.summarise(tmp_path).splitlines()
    assert len(lines) == 5
    assert lines[2] == "| can | DP (DDPM-100) | 1 | 300000..300001 | 0.50 | 0 | 0 | 1 (not split) | 4.0 (median 4) |"
    assert lines[3] == "| can | rti[6..0]-raw,clip10 | 1 | 300000..300000 | 0.00 | 1 | 0 | 0 (0 / 0) | 0.0 (median 0) |"
    assert lines[4] == "| can_scale | rti[2,1,0]-raw | 1 | 300000..300003 | 0.25 | 0 | 1 | 2 (1 / 1) | 3.2 (median 3) |"
    with pytest.raises(FileNotFoundError, match="no run JSONs"):
        dg.summarise(tmp_path / "empty")


def test_diagnose_a_random_can_policy(tmp_path, one_thread):
    """Two short Can episodes in this process: every episode described, counts add up."""
    pytest.importorskip("robosuite")
    from rtidp.model.checkpoint import save_policy

    cfg = lift_config(tmp_path / "unused.hdf5")
    cfg = dataclasses.replace(cfg, task="can_lowdim", model=dataclasses.replace(cfg.model, obs_dim=23))
    ckpt = tmp_path / "can.safetensors"
    save_policy(ckpt, tiny_policy(cfg, torch.randn(50, 23), torch.rand(50, 7) * 2 - 1))
    s = dg.DiagnosticSettings(str(ckpt), num_inference_steps=3, rti_steps=(1, 0), clip_factor=10.0, episodes=2,
                              seed_start=5, max_steps=6, workers=1)
    out = dg.diagnose(s)
    assert torch.get_num_threads() == 1  # restored
    assert [e["seed"] for e in out["episodes"]] == [5, 6] and sum(out["categories"].values()) == 2
    assert out["success_rate"] == out["categories"]["success"] / 2 and out["mean_gripper_flips"] <= 5
