"""LeRobot DiffusionPolicy folders under rtidp, against goldens recorded by lerobot 0.4.4 itself.

Fixture: tests/fixtures/lerobot/pusht_state/ was written by lerobot's own save_pretrained (policy and
processors; scripts/fixtures/make_lerobot_fixture.py, versions in its README); the goldens are outputs
of the reloaded lerobot policy and processors (diffusers 0.35.2).
"""

from dataclasses import replace
import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from rtidp import RTIController
from rtidp.cli import main
from rtidp.interop import load_policy_any
from rtidp.interop.lerobot import UnsupportedLeRobotPolicy, load_lerobot_policy
from rtidp.model.checkpoint import CheckpointError, load_policy
from rtidp.sampling.factory import SamplerSpec
from rtidp.sampling.full import FullSampler
from tolerances import assert_float32_close, float32_atol, layer_depth

pytestmark = pytest.mark.usefixtures("one_thread")  # tiny networks run fastest on one thread

FIX = Path(__file__).parent / "fixtures" / "lerobot"
FOLDER = FIX / "pusht_state"


@pytest.fixture(scope="module")
def policy():
    return load_lerobot_policy(FOLDER)


@pytest.fixture(scope="module")
def golden():
    return load_file(str(FIX / "pusht_state_golden.safetensors"))


def _env_obs(g):
    """The windows as rtidp's Push-T env observes them: [9 keypoints (18), agent position (2)]."""
    return torch.cat([g["obs_env_state"], g["obs_state"]], dim=-1)


def _action_norm_rounding(policy, raw):
    """Comparing raw actions in normalised space: LeRobot's min-max unnormalise ((y + 1) / 2 * (max - min) + min: 4
    roundings) against ours ((y - offset) / scale, then normalise: 4), at the magnitude of raw * scale."""
    return float32_atol(raw * policy.action_normalizer.scale, 8)


def test_network_conditioning_and_chunk_match_lerobot(policy, golden):
    """To float32 rounding (tests/tolerances.py): the network through its layers, the DDPM chunk through 100 calls
    of it (diffusers' own step formulas on both sides), the conditioning through the two normaliser formulas."""
    g = golden
    depth = layer_depth(policy.model)
    with torch.no_grad():
        assert_float32_close(policy.model(g["eps_x"], g["eps_t"], g["eps_cond"]), g["eps_out"], depth, what="network")
    obs, n_obs = _env_obs(g)[:, -policy.n_obs_steps:, list(policy.cfg.data.obs_index)], policy.obs_normalizer
    # LeRobot: (x - min) / (max - min) * 2 - 1 (4 roundings); ours: x * scale + offset with scale and offset computed
    # from the same statistics (2 + 4), at the magnitude of its two terms
    magnitude = float(((obs * n_obs.scale).abs() + n_obs.offset.abs()).max())
    assert_float32_close(policy.global_cond(_env_obs(g)), g["global_cond"], 10, magnitude=magnitude, what="conditioning")
    seed = int(g["chunk_seed"])
    n = FullSampler(policy.cfg.noise).sample(policy.eps, g["global_cond"], (3, 16, 2), torch.Generator().manual_seed(seed))
    assert_float32_close(n, g["nchunk"], 100 * depth, what="chunk")
    torch.manual_seed(seed)  # lerobot's predict_action_chunk draws from the global generator
    out = policy.predict_action(_env_obs(g))
    assert out["action"].shape == g["action_chunk_raw"].shape == (3, 8, 2)  # lerobot's slice: [To - 1, To - 1 + 8)
    norm = policy.action_normalizer.normalize
    assert_float32_close(norm(out["action"]), norm(g["action_chunk_raw"]), 100 * depth,
                         extra=_action_norm_rounding(policy, g["action_chunk_raw"]), what="actions")
    assert policy.cfg.task == "pusht_state" and policy.info["legacy_normalization"] is False


def test_controller_select_action_matches_lerobot_select_action(policy, golden):
    """LeRobot's select_action fills its queue with the first observation, then predicts: the same as ours."""
    g = golden
    obs = _env_obs(g)
    ctl = RTIController.from_policy(policy, SamplerSpec("ddpm"))
    torch.manual_seed(int(g["chunk_seed"]))
    ctl.window.push(obs[:, 0])  # lerobot: populate_queues(s_0) then select_action(s_1)
    a = ctl.select_action(obs[:, 1])
    norm = policy.action_normalizer.normalize
    assert_float32_close(norm(a), norm(g["select_action_raw"]), 100 * layer_depth(policy.model),
                         extra=_action_norm_rounding(policy, g["select_action_raw"]), what="select_action")
    rti = RTIController.from_policy(policy, replace(SamplerSpec.paper(), rti_steps=(2, 1, 0)), generator=torch.Generator().manual_seed(0))
    for k in range(3):
        rti.select_action(obs[:, 1])
    assert rti.last_nfe == 3


def test_import_round_trip_and_eval_cli(policy, tmp_path):
    out = tmp_path / "lerobot.safetensors"
    assert main(["import", str(FOLDER), "--out", str(out)]) == 0
    again = load_policy(out)
    assert again.cfg.to_dict() == policy.cfg.to_dict()
    assert all(torch.equal(a, b) for a, b in zip(again.state_dict().values(), policy.state_dict().values()))
    j = tmp_path / "r.json"
    assert main(["eval", "--checkpoint", str(FOLDER), "--sampler", "rti", "--episodes", "1", "--max-steps", "6",
                 "--workers", "1", "--json", str(j)]) == 0
    assert json.loads(j.read_text())["n_episodes"] == 1


def test_older_layout_with_normalisation_buffers_in_the_model_file(policy, tmp_path):
    """Releases before 0.4 kept the stats as normalize_inputs.buffer_<key>.<stat> inside model.safetensors (this
    folder is rebuilt from the 0.4.4 fixture under those names) and put the MIN_MAX eps in the denominator."""
    old = tmp_path / "old"
    old.mkdir()
    shutil.copy(FOLDER / "config.json", old / "config.json")
    tensors = load_file(str(FOLDER / "model.safetensors"))
    stats = load_file(str(FOLDER / "policy_preprocessor_step_3_normalizer_processor.safetensors"))
    for flat, v in stats.items():
        key, stat = flat.rsplit(".", 1)
        module = "unnormalize_outputs" if key == "action" else "normalize_inputs"
        tensors[f"{module}.buffer_{key.replace('.', '_')}.{stat}"] = v
    save_file(tensors, str(old / "model.safetensors"))
    legacy = load_lerobot_policy(old)
    assert legacy.info["legacy_normalization"] is True
    assert all(torch.equal(a, b) for a, b in zip(legacy.model.state_dict().values(), policy.model.state_dict().values()))
    torch.testing.assert_close(legacy.obs_normalizer.scale, policy.obs_normalizer.scale, rtol=1e-6, atol=0)
    torch.testing.assert_close(legacy.action_normalizer.offset, policy.action_normalizer.offset, rtol=1e-6, atol=1e-6)


def _edited(tmp_path, edit):
    f = tmp_path / "edited"
    shutil.copytree(FOLDER, f)
    cfg = json.loads((f / "config.json").read_text())
    edit(cfg)
    (f / "config.json").write_text(json.dumps(cfg))
    return f


@pytest.mark.parametrize("edit, message", [
    (lambda c: c["input_features"].update({"observation.images.top": {"type": "VISUAL", "shape": [3, 96, 96]}}), "one camera"),
    (lambda c: c["input_features"].update({"observation.image": {"type": "VISUAL", "shape": [3, 84, 84]}}),
     r"input feature 'observation.image' has shape \[3, 84, 84\]; gym-pusht's Push-T frames here are \[3, 96, 96\]"),
    (lambda c: c.update(type="act"), "'diffusion'"),
    (lambda c: c.update(down_dims=[32, 64, 256]), "does not match|shape"),
])
def test_unsupported_folders_are_named(tmp_path, edit, message):
    with pytest.raises(CheckpointError, match=message):
        load_policy_any(_edited(tmp_path, edit))


def test_missing_files_are_named(tmp_path):
    f = tmp_path / "nostats"
    shutil.copytree(FOLDER, f)
    for p in f.glob("policy_*"):
        p.unlink()
    with pytest.raises(CheckpointError, match="no normalisation statistics"):
        load_lerobot_policy(f)
    with pytest.raises(CheckpointError, match="without config.json"):
        load_policy_any(tmp_path)
    assert issubclass(UnsupportedLeRobotPolicy, CheckpointError)


def test_observations_by_lerobot_name_equal_the_flat_env_order(policy):
    """A LeRobot folder's controller takes {"observation.state", "observation.environment_state"} in LeRobot's terms;
    the flat array stays rtidp's env order [keypoints 18, agent 2]; both give the same actions for the same seed."""
    assert policy.cfg.data.obs_features == (("observation.state", 2), ("observation.environment_state", 18))
    obs = torch.rand(3, 20, generator=torch.Generator().manual_seed(0)) * 512
    named = {"observation.state": obs[:, 18:], "observation.environment_state": obs[:, :18]}
    a = RTIController.from_policy(policy, SamplerSpec.paper(), backend="eager", seed=5)
    b = RTIController.from_policy(policy, SamplerSpec.paper(), backend="eager", seed=5)
    for _ in range(3):
        assert torch.equal(a.select_action(named), b.select_action(obs))
    with pytest.raises(ValueError, match="differ from the policy's"):
        a.select_action({"observation.state": obs[:, 18:]})
    with pytest.raises(ValueError, match="must have shape"):
        a.select_action({"observation.state": obs[:, :3], "observation.environment_state": obs[:, :18]})
