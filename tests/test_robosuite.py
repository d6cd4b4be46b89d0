"""robosuite wrapper, scripted experts, demo collection and a 1-episode Lift evaluation (needs the robosuite extra)."""

import dataclasses

import numpy as np
import pytest

from conftest import ENV_ARGS, lift_config, synthetic_demos, tiny_policy
from rtidp.data.dataset import build_dataset
from rtidp.data.robomimic_hdf5 import read_env_args, read_lowdim, write_demos
from rtidp.envs.robosuite_lowdim import OBS_KEYS, TASKS

robosuite = pytest.importorskip("robosuite")  # CI installs it (scripts/setup.sh)


@pytest.fixture(scope="module")
def lift_env():
    from rtidp.envs.robosuite_lowdim import RobosuiteLowdimEnv

    env = RobosuiteLowdimEnv("lift_lowdim")
    yield env
    env.close()


def test_wrapper_shapes_and_seeded_reset(lift_env):
    obs, info = lift_env.reset(seed=3)
    assert obs.shape == (19,) and obs.dtype == np.float32 and lift_env.action_space.shape == (7,)
    again, _ = lift_env.reset(seed=3)
    other, _ = lift_env.reset(seed=4)
    np.testing.assert_array_equal(obs, again)
    assert not np.allclose(obs[:3], other[:3])  # cube placement differs
    # object-to-gripper vector is filled in at reset (robosuite leaves it at zero)
    assert np.linalg.norm(obs[7:10]) > 0.05
    obs, reward, terminated, truncated, info = lift_env.step(np.zeros(7))
    assert obs.shape == (19,) and reward == 0.0 and not terminated and info["state"].ndim == 1
    with pytest.raises(ValueError, match="7 entries"):
        lift_env.step(np.zeros(6))
    with pytest.raises(ValueError, match="NaN"):
        lift_env.step(np.full(7, np.nan))


def test_can_wrapper_observation():
    from rtidp.envs.robosuite_lowdim import RobosuiteLowdimEnv

    env = RobosuiteLowdimEnv("can_lowdim")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (TASKS["can_lowdim"].obs_dim,) == (23,)
    np.testing.assert_allclose(obs[:3], env.raw_obs["Can_pos"], atol=1e-6)
    assert np.linalg.norm(obs[7:10]) > 0.05  # can-to-gripper vector filled in at reset
    env.close()


@pytest.mark.parametrize("task,seeds", [("lift_lowdim", (100, 101)), ("can_lowdim", (100,))])
def test_scripted_expert_succeeds(task, seeds):
    from rtidp.envs.demos import run_expert_episode
    from rtidp.envs.robosuite_lowdim import RobosuiteLowdimEnv

    env = RobosuiteLowdimEnv(task)
    for seed in seeds:
        demo, ok = run_expert_episode(env, task, seed)
        assert ok, f"{task} expert failed on seed {seed}"
        assert set(np.unique(demo.actions[:, 6])) == {-1.0, 1.0}
        assert np.abs(demo.actions[:, :6]).max() <= 1.0
        assert demo.dones[-1] == 1 and demo.dones[:-1].sum() == 0
    env.close()


def test_collect_writes_a_readable_file(tmp_path):
    from rtidp.envs.demos import collect_to_file

    stats = collect_to_file("lift_lowdim", 2, tmp_path / "lift.hdf5", seed_start=7, workers=1, progress=False)
    assert stats.succeeded == 2 and stats.attempted >= 2
    d = read_lowdim(tmp_path / "lift.hdf5", OBS_KEYS)
    assert d.n_episodes == 2 and d.obs.shape[1] == 19
    assert read_env_args(tmp_path / "lift.hdf5")["env_kwargs"]["control_freq"] == 20


def test_one_episode_lift_evaluation_end_to_end(tmp_path, one_thread):
    from rtidp.evaluate.rollout import EvalConfig
    from rtidp.evaluate.sweep import evaluate
    from rtidp.model.checkpoint import save_policy
    from rtidp.sampling.factory import SamplerSpec

    path = write_demos(tmp_path / "d.hdf5", synthetic_demos(), ENV_ARGS)
    cfg = lift_config(path)
    data = build_dataset(cfg)
    save_policy(tmp_path / "p.safetensors", tiny_policy(cfg, data.obs, data.action))
    spec = dataclasses.replace(SamplerSpec.paper(), rti_steps=(3, 2, 1, 0), clip_factor=10.0, first_kind="ddim", num_inference_steps=5)
    s = evaluate(EvalConfig(checkpoint=str(tmp_path / "p.safetensors"), sampler=spec, n_episodes=1, max_steps=15,
                            n_action_steps=1, workers=1, warmup_calls=1), progress=False)
    assert s.n_episodes == 1 and s.episodes[0]["steps"] == 15 and s.max_steps == 15
    assert s.discrete_strategy == "clip" and s.nfe_per_prediction == 4
    assert s.success_rate in (0.0, 1.0)


def test_can_failure_modes_script_runs_and_summarises(tmp_path, one_thread):
    """The Can diagnostic rolls out a (random) policy, files every episode under one category and tables it."""
    import argparse
    import dataclasses
    import json

    import torch

    from rtidp.evaluate import diagnostics as fm
    from rtidp.model.checkpoint import save_policy

    assert fm.episode_category(True, True, 0.0, False) == "success"
    assert fm.episode_category(False, False, 0.3, True) == "no-close"
    assert fm.episode_category(False, True, 0.01, True) == "missed"
    assert fm.episode_category(False, True, 0.1, True) == "in-bin"
    assert fm.episode_category(False, True, 0.1, False) == "elsewhere"

    cfg = lift_config(tmp_path / "unused.hdf5")
    cfg = dataclasses.replace(cfg, task="can_lowdim", model=dataclasses.replace(cfg.model, obs_dim=23))
    save_policy(tmp_path / "can" / "policy.safetensors",
                tiny_policy(cfg, torch.randn(50, 23), torch.rand(50, 7) * 2 - 1))
    args = argparse.Namespace(checkpoint=str(tmp_path / "can" / "policy.safetensors"), sampler="rti",
                              num_inference_steps=3, rti_steps="1,0", guess="raw", clip_factor=10.0,
                              n_action_steps=1, episodes=2, seed_start=5, max_steps=6, workers=1)
    eps = fm.run(args, [5, 6])
    assert [e["seed"] for e in eps] == [5, 6] and all(e["steps"] == 6 for e in eps)
    assert all(e["category"] in fm.CATEGORIES and 0 <= e["gripper_flips"] <= 5 for e in eps)
    folder = tmp_path / "runs"
    folder.mkdir()
    (folder / "a.json").write_text(json.dumps({"args": vars(args), "episodes": eps}))
    table = fm.summarise(folder).splitlines()
    assert len(table) == 3 and table[2].startswith("| can | rti[1,0]-raw,clip10 | 1 | 5..6 | 0.00 |")
