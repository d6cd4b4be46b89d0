"""The rtidp plugin inside LeRobot 0.4.4 (run in .venv-lerobot: scripts/test_lerobot.sh).

An rtidp policy over gym-pusht's 16-d state is exported to a LeRobot folder (rtidp export --format lerobot); LeRobot's
own DiffusionPolicy and processors load it, and the plugin runs it under rtidp's controller.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy as LeRobotDP
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.policies.utils import populate_queues
from lerobot_policy_rtidp import RTIDPConfig, RTIDPPolicy, make_rtidp_pre_post_processors
from rtidp import RTIController
from rtidp.config import DataConfig, ModelConfig, PolicyConfig
from rtidp.data.gym_pusht_state import FEATURES
from rtidp.envs.registry import make_env
from rtidp.interop import load_policy_any
from rtidp.interop.lerobot_export import export_lerobot
from rtidp.model.checkpoint import save_policy
from rtidp.model.policy import DiffusionPolicy
from rtidp.sampling.factory import SamplerSpec

STATE, ENV = "observation.state", "observation.environment_state"
BUNDLED = Path(__file__).resolve().parents[3] / "checkpoints" / "gym_pusht_state.safetensors"


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """(LeRobot folder, rtidp file) of one small randomly initialised gym_pusht_state policy."""
    torch.set_num_threads(1)
    cfg = PolicyConfig(task="gym_pusht_state",
                       data=DataConfig(horizon=16, n_obs_steps=2, n_action_steps=8, obs_features=FEATURES),
                       model=ModelConfig(obs_dim=18, action_dim=2, down_dims=(16, 32), diffusion_step_embed_dim=16))
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg)
    obs = torch.rand(200, 18) * 400 + 50
    policy.set_normalizers(obs, obs[:, :2] + 5)
    d = tmp_path_factory.mktemp("plugin")
    save_policy(d / "p.safetensors", policy)
    return export_lerobot(policy, d / "lerobot"), d / "p.safetensors"


def _batches(n_steps=5, n_envs=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    return [{STATE: torch.rand(n_envs, 2, generator=g) * 400 + 50, ENV: torch.rand(n_envs, 16, generator=g) * 400 + 50}
            for _ in range(n_steps)]


def test_lerobot_diffusion_policy_gives_rtidps_chunk_for_the_same_noise(folders):
    """LeRobot's own DiffusionPolicy on the exported folder and the plugin running DDPM: same chunk to 1e-5
    (normalised actions, both drawing from torch's global generator seeded alike)."""
    lerobot_dir, _ = folders
    native = LeRobotDP.from_pretrained(str(lerobot_dir)).eval()
    pre, _ = make_pre_post_processors(native.config, pretrained_path=str(lerobot_dir))
    ours = RTIDPPolicy(RTIDPConfig(base_path=str(lerobot_dir), kind="ddpm", backend="eager"))
    batch = {k: v for k, v in pre(_batches(1)[0]).items() if k in (STATE, ENV)}  # the normalised observations
    native.reset()
    ours.reset()
    native._queues = populate_queues(native._queues, batch)  # as its select_action does before predicting
    torch.manual_seed(7)
    a = native.predict_action_chunk(batch)
    torch.manual_seed(7)
    b = ours.predict_action_chunk(batch)
    assert a.shape == b.shape == (3, 8, 2)
    torch.testing.assert_close(b, a, rtol=0, atol=1e-5)


@pytest.mark.parametrize("which", ["lerobot", "rtidp"])
def test_plugin_actions_equal_rtidps_controller(folders, which):
    """Through LeRobot's processors (a LeRobot base: its normaliser; an rtidp file: batching only), the plugin's
    actions for a fixed seed equal RTIController's on the raw observations with the same seed (rtidp's default RTI)."""
    base = folders[0] if which == "lerobot" else folders[1]
    cfg = RTIDPConfig(base_path=str(base), seed=3, backend="eager")
    plugin = get_policy_class("rtidp")(cfg)
    assert isinstance(plugin, RTIDPPolicy) and plugin.spec == SamplerSpec.default().for_policy(plugin.base.cfg)
    pre, post = make_rtidp_pre_post_processors(cfg)
    rtidp_policy = load_policy_any(base)
    ctl = RTIController.from_policy(rtidp_policy, SamplerSpec.default(), backend="eager", seed=3)
    norm = rtidp_policy.action_normalizer.normalize  # compared in normalised units: raw ones are ~500 px
    plugin.reset()
    for raw in _batches(12):
        got = post(plugin.select_action(pre(dict(raw))))
        torch.testing.assert_close(norm(got), norm(ctl.select_action(raw)), rtol=0, atol=1e-5)
    assert len(plugin.select_ms) == 12


def test_missing_base_policy_is_named():
    with pytest.raises(FileNotFoundError, match=r"^policy.base_path: /no/such/policy not found$"):
        RTIDPConfig(base_path="/no/such/policy")
    with pytest.raises(ValueError, match="policy.base_path: required"):
        RTIDPConfig()


def test_lerobot_eval_runs_the_plugin_and_writes_eval_info(folders, tmp_path):
    lerobot_dir, _ = folders
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    exe = Path(sys.executable).with_name("lerobot-eval")
    common = ["--env.type=pusht", "--env.obs_type=environment_state_agent_pos", "--env.episode_length=12",
              "--eval.n_episodes=2", "--eval.batch_size=2", "--seed=1000"]
    out = subprocess.run([str(exe), "--policy.type=rtidp", f"--policy.base_path={lerobot_dir}", "--policy.backend=eager",
                          *common, f"--output_dir={tmp_path / 'eval'}"], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    agg = info["overall"]
    assert {"pc_success", "avg_max_reward"} <= set(agg) and agg["n_episodes"] == 2
    bad = subprocess.run([str(exe), "--policy.type=rtidp", "--policy.base_path=/no/such/policy", *common,
                          f"--output_dir={tmp_path / 'bad'}"], capture_output=True, text=True, env=env, timeout=300)
    assert bad.returncode != 0 and "policy.base_path: /no/such/policy not found" in bad.stderr
    assert not (tmp_path / "bad" / "eval_info.json").exists()


def test_lerobot_eval_and_rtidp_eval_score_the_same_episodes(tmp_path):
    """The bundled gym_pusht_state DP, deterministic DDIM from the same first noise (generator seeded with the first
    episode's seed, as rtidp eval seeds it): lerobot-eval through the plugin and `rtidp eval` on gym_pusht_state run the
    same episodes, so LeRobot's per-episode max reward equals rtidp's score and pc_success its success rate. Seed 1127
    starts the agent beside the T, which it pushes (coverage 0.01 -> 0.34), so the scores depend on the actions."""
    rtidp_file = BUNDLED
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    bindir = Path(sys.executable).parent
    lr = subprocess.run([str(bindir / "lerobot-eval"), "--policy.type=rtidp", f"--policy.base_path={rtidp_file}",
                         "--policy.kind=ddim", "--policy.num_inference_steps=10", "--policy.seed=1127",
                         "--policy.backend=eager", "--env.type=pusht", "--env.obs_type=environment_state_agent_pos",
                         "--env.episode_length=60", "--eval.n_episodes=2", "--eval.batch_size=2", "--seed=1127",
                         f"--output_dir={tmp_path / 'lr'}"], capture_output=True, text=True, env=env, timeout=300)
    assert lr.returncode == 0, lr.stderr[-2000:]
    ours = subprocess.run([str(bindir / "rtidp"), "eval", "--checkpoint", str(rtidp_file), "--sampler", "ddim",
                           "--num-inference-steps", "10", "--episodes", "2", "--batch", "2", "--workers", "1",
                           "--seed-start", "1127", "--start", "gym", "--max-steps", "60", "--backend", "eager",
                           "--out", str(tmp_path / "r.json")], capture_output=True, text=True, env=env, timeout=300)
    assert ours.returncode == 0, ours.stderr[-2000:]
    info = json.loads((tmp_path / "lr" / "eval_info.json").read_text())
    r = json.loads((tmp_path / "r.json").read_text())
    lerobot_max = info["per_task"][0]["metrics"]["max_rewards"]
    start = [make_env("gym_pusht_state", start="gym").reset(seed=s)[1]["coverage"] / 0.95 for s in (1127, 1128)]
    assert max(m - s0 for m, s0 in zip(lerobot_max, start)) > 0.01  # the T was pushed: the scores depend on the actions
    assert lerobot_max == pytest.approx([e["score"] for e in r["episodes"]], abs=1e-6)
    assert info["overall"]["pc_success"] == pytest.approx(100 * r["success_rate"])


@pytest.mark.parametrize("fields", [
    {"kind": "rtc", "delay": 2, "guidance": 3.0, "num_inference_steps": 10},
    {"kind": "bid", "delay": 1, "samples": 4, "decay": 0.25},
    {"kind": "falcon", "threshold": 0.2, "partial": 3},
    {"kind": "rti", "solver": "midpoint", "delay": 1},
])
def test_peer_sampler_fields_round_trip(fields, tmp_path):
    """Every SamplerSpec field is a plugin field; the peers' and the flow solver's survive LeRobot's config
    save / load (config.json) and give the spec rtidp's own parser gives for the same fields."""
    from dataclasses import fields as dc_fields

    from lerobot_policy_rtidp.configuration_rtidp import SPEC_FIELDS

    assert set(SPEC_FIELDS) == {f.name for f in dc_fields(SamplerSpec)} - {"kind"}
    cfg = RTIDPConfig(base_path=str(BUNDLED), **fields)
    cfg._save_pretrained(tmp_path)
    from lerobot.configs.policies import PreTrainedConfig

    back = PreTrainedConfig.from_pretrained(str(tmp_path))  # as lerobot-eval reads a policy folder's config.json
    assert isinstance(back, RTIDPConfig) and back.sampler_spec() == cfg.sampler_spec() == SamplerSpec.from_dict(fields)
    assert {k: getattr(back, k) for k in fields} == fields
