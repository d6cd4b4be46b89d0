"""Multimodal BlockPush: the env against DP's definitions, the oracle, the demonstrations and an end-to-end eval."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet", reason="the blockpush extra (pip install -e \".[blockpush]\") is not installed")

from rtidp.envs.blockpush import BOTH_REWARD, ENTER_REWARD, BlockPushEnv  # noqa: E402
from rtidp.envs.blockpush_task import BLOCK_XY, EFFECTOR_XY, TARGET_XY, count_switches, in_target  # noqa: E402
from rtidp.envs.expert_blockpush import ORDERS, BlockPushOracle  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def env():
    e = BlockPushEnv()
    yield e
    e.close()


def test_seeded_reset_is_deterministic_and_draws_dp_placements(env):
    other = BlockPushEnv()
    actions = np.random.default_rng(0).uniform(-0.03, 0.03, (15, 2)).astype(np.float32)
    try:
        for seed in (0, 7, 100000):
            a, _ = env.reset(seed=seed)
            b, _ = other.reset(seed=seed)
            np.testing.assert_array_equal(a, b)
            for act in actions:
                np.testing.assert_array_equal(env.step(act)[0], other.step(act)[0])
        starts = np.stack([env.reset(seed=s)[0] for s in range(40)])
        first = BlockPushEnv()  # a seed's episode does not depend on the episodes its env ran before
        try:
            np.testing.assert_array_equal(first.reset(seed=0)[0], starts[0])
            np.testing.assert_array_equal(first.step(actions[0])[0], env.reset(seed=0) and env.step(actions[0])[0])
        finally:
            first.close()
    finally:
        other.close()
    assert starts.shape == (40, 16) and len({tuple(s) for s in starts}) == 40
    b0, b1 = starts[:, BLOCK_XY[0]], starts[:, BLOCK_XY[1]]
    for b in (b0, b1):  # x = 0.4 + U(-0.1, 0.1), y = -0.2 + U(-0.15, 0.15)
        assert np.all(np.abs(b[:, 0] - 0.4) <= 0.1 + 1e-3) and np.all(np.abs(b[:, 1] + 0.2) <= 0.15 + 1e-3)
    assert np.all(np.abs(b0[:, 0] - b1[:, 0]) > 0.1 - 1e-3)  # DP separates the blocks in x
    t0, t1 = starts[:, TARGET_XY[0]], starts[:, TARGET_XY[1]]
    assert np.allclose(np.abs(t0[:, 0] - 0.4), 0.12, atol=0.006) and np.allclose(t0[:, 0] + t1[:, 0], 0.8, atol=0.011)
    assert np.allclose(t0[:, 1], 0.2, atol=0.008) and {bool(x) for x in t0[:, 0] > 0.4} == {True, False}
    np.testing.assert_allclose(starts[:, EFFECTOR_XY], np.tile([0.3, -0.4], (40, 1)), atol=1e-3)
    yaws = starts[:, [2, 5, 12, 15]]
    assert np.all((yaws >= 0) & (yaws < math.pi))  # DP's yaw mod pi


def test_gymnasium_env_checker_and_render():
    from gymnasium.utils.env_checker import check_env

    e = BlockPushEnv(render_size=64)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the checker only warns, e.g. when a seed's steps are not repeated exactly
            check_env(e, skip_render_check=True)
        e.reset(seed=1)
        frame = e.render()
        assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8 and frame.std() > 0
    finally:
        e.close()


def _put(env, block: int, xy) -> np.ndarray:
    env._place(env.blocks[block], np.asarray(xy), 0.02, 1.0)
    return env.step(np.zeros(2, dtype=np.float32))


def test_rewards_p1_p2_and_termination_follow_dp(env):
    obs, info = env.reset(seed=3)
    assert info["score"] == 0 and not info["p1"]
    t0, t1 = obs[TARGET_XY[0]], obs[TARGET_XY[1]]
    obs, r, term, _, info = _put(env, 0, t0 + [0.03, 0.0])  # within the 0.05 tolerance of target 0
    assert info["dp_reward"] == ENTER_REWARD and r == ENTER_REWARD and info["p1"] and not info["p2"] and not term
    obs, r, term, _, info = env.step(np.zeros(2, dtype=np.float32))  # a pair is rewarded once
    assert info["dp_reward"] == 0 and r == ENTER_REWARD and info["in_target"] == [0, -1]
    obs, r, term, _, info = _put(env, 1, t1 + [0.0, -0.04])
    assert info["dp_reward"] == BOTH_REWARD and r == 1.0 and term and info["p2"] and info["is_success"]
    assert info["episode_metrics"] == {"p1": 1.0, "p2": 1.0, "mode_switches": 0.0}
    # both blocks in the same target: DP's 0.49s (once per block) but never the 0.51 that ends the episode
    obs, _ = env.reset(seed=3)
    _put(env, 0, obs[TARGET_XY[1]] + [0.02, 0.0])
    _, r, term, _, info = _put(env, 1, obs[TARGET_XY[1]] + [-0.025, 0.0])
    assert info["dp_reward"] == ENTER_REWARD and r == ENTER_REWARD and not term and info["in_target"] == [1, 1]


def test_actions_move_the_effector_target_within_the_workspace(env):
    env.reset(seed=0)
    for _ in range(20):
        obs = env.step(np.array([-0.1, -0.1], dtype=np.float32))[0]
    np.testing.assert_allclose(obs[8:10], [0.15, -0.5], atol=1e-6)  # DP's workspace bounds clip the target
    assert np.linalg.norm(obs[6:8] - obs[8:10]) < 0.01  # the effector follows its target
    with pytest.raises(ValueError, match="2 entries"):
        env.step(np.zeros(3))


def test_oracle_succeeds_and_draws_all_four_modes(env):
    for seed in (0, 1, 2, 3):
        obs, _ = env.reset(seed=seed)
        oracle = BlockPushOracle(np.random.default_rng(seed + 1_000_000))
        for step in range(350):
            obs, _, term, trunc, info = env.step(oracle.act(obs))
            if term or trunc:
                break
        assert info["p2"] and step < 250 and info["mode_switches"] == 0, (seed, step, info)
        # each block ended in the target the episode's mode chose for it
        assert [info["in_target"][b] for b, _ in oracle.order] == [t for _, t in oracle.order]
    modes = {BlockPushOracle(np.random.default_rng(s)).order for s in range(40)}
    assert modes == set(ORDERS)


def test_mode_switch_measure_counts_only_unfinished_departures():
    obs = np.zeros(16)
    obs[BLOCK_XY[0]], obs[BLOCK_XY[1]] = [0.3, -0.2], [0.5, -0.2]
    obs[TARGET_XY[0]], obs[TARGET_XY[1]] = [0.28, 0.2], [0.52, 0.2]

    def at(eff, block0=None):
        o = obs.copy()
        o[EFFECTOR_XY] = eff
        if block0 is not None:
            o[BLOCK_XY[0]] = block0
        return o

    dither = [at([0.3, -0.24]), at([0.4, -0.3]), at([0.5, -0.24]), at([0.3, -0.24])]  # 0 -> 1 -> 0, none delivered
    assert count_switches(np.stack(dither)) == 2
    delivered = [at([0.3, -0.24]), at([0.28, 0.16], block0=[0.28, 0.2]), at([0.5, -0.24], block0=[0.28, 0.2])]
    assert in_target(delivered[-1]) == [0, -1] and count_switches(np.stack(delivered)) == 0


def test_demos_are_dp_zarr_and_train_windows_read_them(tmp_path):
    from rtidp.config import PolicyConfig
    from rtidp.data.dataset import build_dataset
    from rtidp.data.replay import ReplayBuffer
    from rtidp.envs.blockpush_demos import collect_to_file

    stats, modes = collect_to_file(2, tmp_path / "bp.zarr", seed_start=5, workers=1, progress=False)
    assert stats.succeeded == 2 and sum(modes.values()) == 2
    buf = ReplayBuffer(tmp_path / "bp.zarr")
    assert buf.keys() == ["action", "obs"] and buf.n_episodes == 2
    assert buf.get("obs").shape == (buf.n_steps, 16) and buf.get("action").dtype == np.float32
    cfg = PolicyConfig.load(ROOT / "configs" / "blockpush.json")
    assert (cfg.task, cfg.data.horizon, cfg.data.n_obs_steps, cfg.data.n_action_steps) == ("blockpush", 12, 3, 1)
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, path=str(tmp_path / "bp.zarr"), val_ratio=0.0))
    data = build_dataset(cfg)
    assert data.obs.shape == (buf.n_steps, 16) and data.train_windows.shape[1] == 12


def test_tiny_policy_evaluates_end_to_end_with_p1_p2_and_mode_switches(tmp_path, one_thread):
    """`rtidp eval` on a (random) tiny BlockPush policy: episodes run, the summary has DP's p1/p2 and the mode
    switches beside score and success, and a video is written."""
    import torch

    from conftest import tiny_policy
    from rtidp.cli import main
    from rtidp.config import DataConfig, ModelConfig, PolicyConfig
    from rtidp.model.checkpoint import save_policy

    cfg = PolicyConfig(task="blockpush", data=DataConfig(path="unused.zarr", horizon=12, n_obs_steps=3, n_action_steps=1),
                       model=ModelConfig(obs_dim=16, action_dim=2, down_dims=(16, 32), diffusion_step_embed_dim=16))
    obs = torch.rand(200, 16) * 0.6 - 0.3
    save_policy(tmp_path / "bp.safetensors", tiny_policy(cfg, obs, torch.rand(200, 2) * 0.04 - 0.02))
    out = tmp_path / "eval.json"
    rc = main(["eval", "--checkpoint", str(tmp_path / "bp.safetensors"), "--sampler", "rti", "--preset", "paper",
               "--num-inference-steps", "5", "--episodes", "2", "--batch", "2", "--max-steps", "10", "--workers", "1",
               "--threads", "1", "--out", str(out), "--video", str(tmp_path / "video"), "--video-episodes", "1", "--backend", "eager"])
    assert rc == 0
    s = json.loads(out.read_text())
    assert s["n_episodes"] == 2 and all(e["steps"] == 10 for e in s["episodes"])
    assert set(s["task_metrics"]) == {"p1", "p2", "mode_switches", "switched"}
    assert all(set(e["metrics"]) == {"p1", "p2", "mode_switches"} for e in s["episodes"])
    assert s["success_rate"] == s["task_metrics"]["p2"] and s["nfe_histogram"] == {"3": 18, "5": 2}
    assert (tmp_path / "video" / "episode_100000.gif").stat().st_size > 0


def test_missing_pybullet_is_one_line_naming_the_extra(tmp_path):
    """Without pybullet: `rtidp demos --task blockpush` says how to install it (exit 2, one line), the env raises the
    same sentence, and rtidp still imports and checks the other tasks."""
    code = (
        "import sys; sys.modules['pybullet'] = None\n"
        "import rtidp, rtidp.envs.registry as r\n"
        "r.check_simulator('pusht_state')\n"
        "try:\n    from rtidp.envs.blockpush import BlockPushEnv; BlockPushEnv()\n"
        "except ImportError as e:\n    print('env:', e)\n"
        "from rtidp.cli import main\n"
        f"sys.exit(main(['demos', '--task', 'blockpush', '--episodes', '1', '--out', {str(tmp_path / 'd.zarr')!r}]))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    err = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.returncode == 2, res.stderr
    assert len(err) == 1 and err[0].startswith("error: ") and '".[blockpush]"' in err[0] and "pybullet" in err[0]
    assert 'env: task blockpush needs pybullet' in res.stdout and not (tmp_path / "d.zarr").exists()


def test_compare_rows_file_parses():
    from rtidp.evaluate.compare import load_rows

    rows = load_rows(ROOT / "configs" / "compare" / "blockpush.json")
    assert rows[0].reference and {r.spec.kind for r in rows} >= {"ddpm", "ddim", "rti"}


def test_compare_table_has_p1_p2_and_mode_switch_columns_only_for_tasks_that_report_them():
    from rtidp.evaluate.compare import format_markdown

    score = {"score_mean": 0.5, "score_std": 0.1, "success_rate": 0.2, "n_action_steps": 1, "nfe_per_prediction": 3.0,
             "nfe_histogram": {"3": 10}}
    row = {"name": "RTI", "checkpoint": "a", "speedup_vs_dp": None,
           "latency": {"nfe": 3.0, "pred_ms_median": 5.0, "pred_ms_p90": 6.0}}
    metrics = {"p1": 0.54, "p2": 0.24, "mode_switches": 0.31, "switched": 0.22}
    table = format_markdown([{**row, "score": {**score, "task_metrics": metrics}}]).splitlines()
    assert table[0].endswith("| p1 | p2 | mode switches / episode (episodes with one) |")
    assert table[2].endswith("| 0.54 | 0.24 | 0.31 (22%) |") and table[1].count("|") == table[2].count("|")
    assert "p1" not in format_markdown([{**row, "score": score}])  # Push-T, robosuite: as before
