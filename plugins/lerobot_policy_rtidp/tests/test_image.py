"""A LeRobot image DiffusionPolicy (gym-pusht's pixels_agent_pos: observation.image + observation.state) under rtidp,
against LeRobot 0.4.4 itself (run in .venv-lerobot: scripts/test_lerobot.sh).

The folder is made here by LeRobot's own DiffusionConfig / DiffusionPolicy / processors (random weights, seeded: no
download; ResNet-18 is 45 MB, too big to commit) and save_pretrained; rtidp's importer and LeRobot's class then see
the same normalised observations and the same noise.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy as LeRobotDP
from lerobot.policies.factory import make_pre_post_processors
from lerobot.policies.utils import populate_queues
from lerobot_policy_rtidp import RTIDPConfig, RTIDPPolicy
from rtidp.interop.lerobot import load_lerobot_policy

STATE, IMAGE, IMAGES = "observation.state", "observation.image", "observation.images"


def _stats():
    return {STATE: {"min": torch.tensor([13.0, 32.0]), "max": torch.tensor([496.0, 510.0]),
                    "mean": torch.tensor([250.0, 260.0]), "std": torch.tensor([100.0, 110.0])},
            IMAGE: {"mean": torch.tensor([0.9, 0.85, 0.8]).reshape(3, 1, 1), "std": torch.tensor([0.2, 0.25, 0.3]).reshape(3, 1, 1),
                    "min": torch.zeros(3, 1, 1), "max": torch.ones(3, 1, 1)},
            "action": {"min": torch.tensor([12.0, 25.0]), "max": torch.tensor([511.0, 511.0]),
                       "mean": torch.tensor([250.0, 260.0]), "std": torch.tensor([100.0, 110.0])}}


def _make_folder(path, scheduler, image_shape=(3, 96, 96), **extra):
    torch.manual_seed(0)
    cfg = DiffusionConfig(input_features={STATE: PolicyFeature(FeatureType.STATE, (2,)),
                                          IMAGE: PolicyFeature(FeatureType.VISUAL, image_shape)},
                          output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
                          n_obs_steps=2, horizon=16, n_action_steps=8, down_dims=(16, 32), diffusion_step_embed_dim=16,
                          crop_shape=(84, 84), pretrained_backbone_weights=None, use_group_norm=True,
                          noise_scheduler_type=scheduler, num_inference_steps=10 if scheduler == "DDIM" else None,
                          device="cpu", **extra)
    policy = LeRobotDP(cfg)
    with torch.no_grad():  # GroupNorm's affine and the biases start at 1 / 0: perturb them so they are tested too
        for n, p in policy.named_parameters():
            if "rgb_encoder" in n and p.ndim == 1:
                p.add_(0.1 * torch.randn_like(p))
    pre, post = make_pre_post_processors(cfg, dataset_stats=_stats())
    for obj in (policy, pre, post):
        obj.save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    torch.set_num_threads(2)
    d = tmp_path_factory.mktemp("image")
    made = {s: _make_folder(d / s, s) for s in ("DDPM", "DDIM")}
    made["separate"] = _make_folder(d / "separate", "DDIM", use_separate_rgb_encoder_per_camera=True,
                                    spatial_softmax_num_keypoints=16)  # rgb_encoder.0.* names, 32 features
    return made


def _raw(n_envs=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    return {STATE: torch.rand(n_envs, 2, generator=g) * 400 + 50, IMAGE: torch.rand(n_envs, 3, 96, 96, generator=g)}


@pytest.mark.parametrize("which, features", [("DDPM", 64), ("separate", 32)])
def test_global_conditioning_equals_lerobots(folders, which, features):
    """rtidp's ResNet-18 / SpatialSoftmax / ReLU encoder and normaliser on the raw observation give LeRobot's
    global_cond (state then image features per step, two steps) on its normalised batch; a shared encoder with 32
    keypoints, or a per-camera one with 16."""
    folder = folders[which]
    native = LeRobotDP.from_pretrained(str(folder)).eval()
    pre, _ = make_pre_post_processors(native.config, pretrained_path=str(folder))
    ours = load_lerobot_policy(folder)
    assert ours.cfg.task == "gym_pusht_image" and ours.cfg.vision.crop == 84 and ours.cfg.vision.feature_dim == features
    steps = [_raw(seed=s) for s in (1, 2)]
    nb = [pre(dict(r)) for r in steps]
    batch = {STATE: torch.stack([b[STATE] for b in nb], 1),
             IMAGES: torch.stack([b[IMAGE] for b in nb], 1).unsqueeze(2)}  # (B, To, cameras, C, H, W)
    want = native.diffusion._prepare_global_conditioning(batch)
    flat = torch.stack([torch.cat([r[STATE], r[IMAGE].flatten(1)], -1) for r in steps], 1)
    got = ours.global_cond(flat)
    assert got.shape == want.shape == (2, 2 * (2 + features))
    assert want[:, 2:2 + features].abs().sum() > 0  # the ReLU'd image features are not all zero
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5)


@pytest.mark.parametrize("scheduler", ["DDPM", "DDIM"])
def test_lerobot_and_rtidp_denoise_the_same_chunk(folders, scheduler):
    """Same normalised observations and the same global torch noise: LeRobot's DiffusionPolicy and the plugin
    (rtidp's importer, its scheduler: DDPM over all 100 steps, or the folder's 10 DDIM steps) give one chunk."""
    folder = folders[scheduler]
    native = LeRobotDP.from_pretrained(str(folder)).eval()
    pre, _ = make_pre_post_processors(native.config, pretrained_path=str(folder))
    kind = scheduler.lower()
    ours = RTIDPPolicy(RTIDPConfig(base_path=str(folder), kind=kind, backend="eager",
                                   num_inference_steps=10 if kind == "ddim" else None))
    batch = {k: v for k, v in pre(_raw()).items() if k in (STATE, IMAGE)}
    native.reset()
    ours.reset()
    native._queues = populate_queues(native._queues, {**batch, IMAGES: batch[IMAGE].unsqueeze(1)})
    torch.manual_seed(7)
    a = native.predict_action_chunk({**batch, IMAGES: batch[IMAGE].unsqueeze(1)})
    torch.manual_seed(7)
    b = ours.predict_action_chunk(batch)
    assert a.shape == b.shape == (2, 8, 2)
    torch.testing.assert_close(b, a, rtol=0, atol=1e-5)


def _rtidp(*args):
    exe = Path(sys.executable).with_name("rtidp")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([str(exe), *args], capture_output=True, text=True, env=env, timeout=300)


def test_rtidp_eval_runs_an_image_folder_on_gym_pusht_pixels(folders, tmp_path):
    """`rtidp eval --checkpoint <LeRobot image folder>` picks gym_pusht_image from the folder's features and scores
    episodes from gym-pusht's starts; a folder with 88x88 frames stops before any episode with one line."""
    out = _rtidp("eval", "--checkpoint", str(folders["DDIM"]), "--sampler", "ddim", "--num-inference-steps", "10",
                 "--episodes", "2", "--batch", "2", "--workers", "1", "--start", "gym", "--max-steps", "16",
                 "--backend", "eager", "--out", str(tmp_path / "r.json"))
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads((tmp_path / "r.json").read_text())
    assert len(r["episodes"]) == 2 and all(0 <= e["score"] <= 1 for e in r["episodes"])
    bad = _rtidp("eval", "--checkpoint", str(_make_folder(tmp_path / "small", "DDIM", image_shape=(3, 88, 88))),
                 "--episodes", "1", "--out", str(tmp_path / "bad.json"))
    last = bad.stderr.strip().splitlines()[-1]
    assert bad.returncode == 2 and last.startswith("error: ") and "'observation.image' has shape [3, 88, 88]" in last
    assert not (tmp_path / "bad.json").exists()
