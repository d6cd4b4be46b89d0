"""NutAssemblySquare: the square_lowdim observation layout and the scripted expert (needs the robosuite extra)."""

import numpy as np
import pytest

from rtidp.envs.robosuite_lowdim import TASKS

robosuite = pytest.importorskip("robosuite")  # CI installs it (scripts/setup.sh)


@pytest.fixture(scope="module")
def square_env():
    from rtidp.envs.robosuite_lowdim import RobosuiteLowdimEnv

    env = RobosuiteLowdimEnv("square_lowdim")
    yield env
    env.close()


def test_square_observation_matches_the_task_spec(square_env):
    spec = TASKS["square_lowdim"]
    assert spec.env_name == "NutAssemblySquare" and spec.max_steps == 400
    obs, _ = square_env.reset(seed=0)
    assert obs.shape == (spec.obs_dim,) == (23,) and obs.dtype == np.float32 and np.isfinite(obs).all()
    raw = square_env.raw_obs
    sizes = [np.asarray(raw[k]).size for k in spec.object_keys]
    assert sizes == [3, 4, 3, 4]
    # robomimic's order (pos, quat, to-eef pos, to-eef quat): the same 14 numbers as robosuite 1.5's object-state,
    # which lists the to-eef pair first
    np.testing.assert_allclose(obs[:14], np.concatenate([raw[k] for k in spec.object_keys]), atol=1e-6)
    np.testing.assert_allclose(np.sort(obs[:14]), np.sort(raw["object-state"].astype(np.float32)), atol=1e-6)
    np.testing.assert_allclose(obs[:3], raw["SquareNut_pos"], atol=1e-6)
    np.testing.assert_allclose(obs[14:17], raw["robot0_eef_pos"], atol=1e-6)
    assert np.linalg.norm(obs[7:10]) > 0.05  # nut-to-gripper vector filled in at reset


def test_square_expert_succeeds(square_env):
    from rtidp.envs.demos import run_expert_episode

    for seed in (100, 101, 102):
        demo, ok = run_expert_episode(square_env, "square_lowdim", seed)
        assert ok, f"square expert failed on seed {seed}"
        assert len(demo) < square_env.max_episode_steps
        assert set(np.unique(demo.actions[:, 6])) == {-1.0, 1.0}
        assert np.abs(demo.actions[:, :6]).max() <= 1.0
        assert demo.obs["object"].shape == (len(demo), 14)
