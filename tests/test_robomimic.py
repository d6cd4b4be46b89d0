"""robomimic hdf5 layout (write, read, errors), the hdf5 training dataset and the gripper scale transform."""

import dataclasses

import h5py
import numpy as np
import pytest

from conftest import ENV_ARGS, lift_config, synthetic_demos, tiny_policy
from rtidp.data.dataset import build_dataset
from rtidp.data.replay import DatasetError
from rtidp.data.robomimic_hdf5 import read_env_args, read_lowdim, write_demos
from rtidp.envs.robosuite_lowdim import OBS_KEYS


def test_hdf5_round_trip_in_robomimic_layout(tmp_path):
    demos = synthetic_demos()
    path = write_demos(tmp_path / "d.hdf5", demos, ENV_ARGS)
    with h5py.File(path, "r") as f:
        assert f["data"].attrs["total"] == sum(len(d) for d in demos)
        assert sorted(f["data"].keys()) == ["demo_0", "demo_1", "demo_2"]
        g = f["data/demo_1"]
        assert g.attrs["num_samples"] == 25 and g.attrs["model_file"] == "<mujoco 1/>"
        assert set(g.keys()) == {"obs", "actions", "states", "rewards", "dones"}
        assert set(g["obs"].keys()) == set(OBS_KEYS)
        np.testing.assert_array_equal(g["states"][:], demos[1].states)
    assert read_env_args(path)["env_name"] == "Lift"
    d = read_lowdim(path, OBS_KEYS)
    assert d.obs.shape == (75, 19) and d.action.shape == (75, 7)
    np.testing.assert_array_equal(d.episode_ends, [20, 45, 75])
    # concatenation order is DP's: object, eef_pos, eef_quat, gripper_qpos
    expected = np.concatenate([demos[2].obs[k] for k in OBS_KEYS], 1).astype(np.float32)
    np.testing.assert_array_equal(d.obs[45:], expected)
    np.testing.assert_allclose(d.action[20:45], demos[1].actions, rtol=1e-6)


def test_demo_order_follows_integer_suffix(tmp_path):
    path = write_demos(tmp_path / "d.hdf5", synthetic_demos(12), ENV_ARGS)
    lengths = np.diff(read_lowdim(path, OBS_KEYS).episode_ends, prepend=0)
    np.testing.assert_array_equal(lengths, [20 + 5 * i for i in range(12)])  # demo_10 after demo_9, not demo_1


def test_malformed_files_name_the_missing_key(tmp_path):
    path = write_demos(tmp_path / "d.hdf5", synthetic_demos(), ENV_ARGS)
    with h5py.File(path, "a") as f:
        del f["data/demo_1/obs/object"]
    with pytest.raises(DatasetError, match="data/demo_1/obs/object"):
        read_lowdim(path, OBS_KEYS)
    with h5py.File(path, "a") as f:
        del f["data/demo_0/actions"]
    with pytest.raises(DatasetError, match="data/demo_0/actions"):
        read_lowdim(path, OBS_KEYS)
    with pytest.raises(DatasetError, match="not found"):
        read_lowdim(tmp_path / "missing.hdf5", OBS_KEYS)
    empty = tmp_path / "empty.hdf5"
    with h5py.File(empty, "w") as f:
        f.create_group("data")
    with pytest.raises(DatasetError, match="no demo_"):
        read_lowdim(empty, OBS_KEYS)


def test_dataset_builds_from_hdf5_and_checks_gripper_values(tmp_path):
    path = write_demos(tmp_path / "d.hdf5", synthetic_demos(), ENV_ARGS)
    data = build_dataset(lift_config(path))
    assert data.obs.shape == (75, 19) and data.n_train_episodes + data.n_val_episodes == 3
    demos = synthetic_demos()
    demos[0].actions[3, 6] = 0.5
    bad = write_demos(tmp_path / "bad.hdf5", demos, ENV_ARGS)
    with pytest.raises(DatasetError, match="discrete action dim 6"):
        build_dataset(lift_config(bad))
    with pytest.raises(DatasetError, match="data.path"):
        build_dataset(dataclasses.replace(lift_config(path), data=dataclasses.replace(lift_config(path).data, path=None)))


def test_scale_transform_divides_gripper_in_training_space_and_is_undone_at_output(tmp_path):
    path = write_demos(tmp_path / "d.hdf5", synthetic_demos(), ENV_ARGS)
    cfg = lift_config(path, scale=10.0)
    data = build_dataset(cfg)
    policy = tiny_policy(cfg, data.obs, data.action)
    model_space = policy.to_model_space(data.action)
    np.testing.assert_allclose(model_space[:, 6].abs().numpy(), 0.1, rtol=1e-6)  # +-1 -> +-1/10
    raw = tiny_policy(lift_config(path), data.obs, data.action)
    np.testing.assert_allclose(raw.to_model_space(data.action)[:, 6].abs().numpy(), 1.0, rtol=1e-6)
    back = policy.from_model_space(model_space)
    np.testing.assert_allclose(back[:, :6], data.action[:, :6], atol=1e-5)
    np.testing.assert_array_equal(back[:, 6], data.action[:, 6])
    # any network output is snapped: a slightly-off +-0.1 still decodes to exactly +-1
    noisy = model_space.clone()
    noisy[:, 6] *= 0.3
    assert set(policy.from_model_space(noisy)[:, 6].tolist()) <= {-1.0, 1.0}


def test_demos_cli_refuses_to_overwrite(tmp_path, capsys):
    from rtidp.cli import main

    existing = tmp_path / "d.hdf5"
    existing.write_bytes(b"keep me")
    assert main(["demos", "lift_lowdim", "--episodes", "1", "--out", str(existing)]) == 2
    assert "exists" in capsys.readouterr().err and existing.read_bytes() == b"keep me"
