"""`rtidp export --format lerobot`: a LeRobot policy folder, checked by round trip through rtidp's LeRobot importer.

LeRobot's own DiffusionPolicy on the exported folder is checked in plugins/lerobot_policy_rtidp/tests (its venv).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from conftest import tiny_policy
from rtidp import RTIController
from rtidp.cli import main
from rtidp.config import DataConfig, ModelConfig, PolicyConfig
from rtidp.data.gym_pusht_state import FEATURES
from rtidp.interop.lerobot import UnsupportedLeRobotPolicy, load_lerobot_policy, unet_key
from rtidp.interop.lerobot_export import WRITES, export_lerobot, lerobot_key
from rtidp.model.checkpoint import save_policy
from rtidp.sampling.factory import SamplerSpec

pytestmark = pytest.mark.usefixtures("one_thread")
FIXTURE = Path(__file__).parent / "fixtures" / "lerobot" / "pusht_state"


def gym_pusht_policy(seed: int = 0):
    cfg = PolicyConfig(task="gym_pusht_state",
                       data=DataConfig(horizon=16, n_obs_steps=2, n_action_steps=8, obs_features=FEATURES),
                       model=ModelConfig(obs_dim=18, action_dim=2, down_dims=(16, 32), diffusion_step_embed_dim=16))
    return tiny_policy(cfg, seed=seed)


def _chunk(policy, obs, seed=3):
    """Executed actions for the observation steps `obs` (B, T, obs_dim), DDPM from a fixed generator, in the policy's
    normalised action space ([-1, 1]: raw pixels would carry float32 rounding of ~500 px values)."""
    ctl = RTIController.from_policy(policy, SamplerSpec("ddpm"), backend="eager", generator=torch.Generator().manual_seed(seed))
    return policy.action_normalizer.normalize(torch.stack([ctl.select_action(o) for o in obs.unbind(1)], 1))


def test_parameter_names_are_lerobots():
    keys = list(load_file(str(FIXTURE / "model.safetensors")))
    assert all(lerobot_key(unet_key(k)) == k for k in keys) and len(keys) == 148


def test_round_trip_through_the_importer_gives_the_same_actions(tmp_path):
    """rtidp policy -> LeRobot folder -> rtidp's importer: same weights, task chosen by its features, actions to 1e-5."""
    policy = gym_pusht_policy()
    out = export_lerobot(policy, tmp_path / "lr")
    assert sorted(p.name for p in out.iterdir()) == sorted(WRITES)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["type"] == "diffusion" and cfg["input_features"]["observation.environment_state"]["shape"] == [16]
    again = load_lerobot_policy(out)
    assert again.cfg.task == "gym_pusht_state" and again.cfg.data.obs_index == ()
    assert all(torch.equal(a, b) for a, b in zip(again.model.state_dict().values(), policy.model.state_dict().values()))
    obs = torch.rand(3, 4, 18, generator=torch.Generator().manual_seed(1)) * 512
    torch.testing.assert_close(_chunk(again, obs), _chunk(policy, obs), rtol=0, atol=1e-5)


def test_lerobots_own_folder_survives_export(tmp_path):
    """LeRobot's fixture folder (MEAN_STD env state) -> rtidp -> exported (MIN_MAX) -> rtidp: same actions to 1e-5."""
    policy = load_lerobot_policy(FIXTURE, task="lerobot")
    again = load_lerobot_policy(export_lerobot(policy, tmp_path / "lr"), task="lerobot")
    obs = torch.rand(2, 3, 20, generator=torch.Generator().manual_seed(2)) * 512
    torch.testing.assert_close(_chunk(again, obs), _chunk(policy, obs), rtol=0, atol=1e-5)


def test_cli_export_then_eval_on_gym_pusht(tmp_path, capsys):
    src = tmp_path / "p.safetensors"
    save_policy(src, gym_pusht_policy())
    out = tmp_path / "lerobot"
    assert main(["export", "--checkpoint", str(src), "--format", "lerobot", "--out", str(out)]) == 0
    j = tmp_path / "r.json"
    assert main(["eval", "--checkpoint", str(out), "--sampler", "rti", "--episodes", "1", "--max-steps", "4",
                 "--start", "gym", "--workers", "1", "--json", str(j)]) == 0
    r = json.loads(j.read_text())
    assert r["n_episodes"] == 1
    assert f"pc_success {100 * r['success_rate']:.1f} %, avg_max_reward {r['score_mean']:.3f}" in capsys.readouterr().out


def test_policy_without_lerobot_feature_names_is_refused_before_writing(tmp_path):
    with pytest.raises(UnsupportedLeRobotPolicy, match="data.obs_features"):
        export_lerobot(tiny_policy(), tmp_path / "no")
    assert not (tmp_path / "no").exists()


def test_folder_whose_features_match_no_task_is_refused_by_eval_in_one_line(tmp_path, capsys):
    cfg = PolicyConfig(task="lerobot", data=DataConfig(horizon=16, n_obs_steps=2, n_action_steps=8,
                                                       obs_features=(("observation.state", 2),)),
                       model=ModelConfig(obs_dim=2, action_dim=2, down_dims=(16, 32), diffusion_step_embed_dim=16))
    f = export_lerobot(tiny_policy(cfg), tmp_path / "state_only")
    assert main(["eval", "--checkpoint", str(f), "--episodes", "1", "--workers", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "input features observation.state (2) match no rtidp task" in err


@pytest.mark.parametrize("shape, message", [([3, 384, 384], r"'observation.image' has shape \[3, 384, 384\]"),
                                            ([3, 96, 96], "'observation.image' together with 'observation.environment_state'")])
def test_image_folders_are_refused_naming_the_field(tmp_path, shape, message):
    f = export_lerobot(gym_pusht_policy(), tmp_path / "img")
    cfg = json.loads((f / "config.json").read_text())
    cfg["input_features"]["observation.image"] = {"type": "VISUAL", "shape": shape}
    (f / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(UnsupportedLeRobotPolicy, match=message):
        load_lerobot_policy(f)


def test_rtidp_needs_no_lerobot():
    """The exporter, the importer and the gym-pusht task import nothing of LeRobot (rtidp's .venv has none)."""
    import subprocess
    import sys

    code = ("import sys, rtidp.interop.lerobot_export, rtidp.interop.lerobot, rtidp.envs.gym_pusht; "
            "print(any(m == 'lerobot' or m.startswith('lerobot.') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
