"""Push-T image observation: layout and range as Diffusion Policy's pusht_image, and the simulator's frames against
the demonstrations' `data/img` within what scripts/check_pusht_image.py measured (500 states: 99.65 % of values equal,
worst frame 99.40 %, mean abs difference 0.078 of 255)."""

from __future__ import annotations

from dataclasses import replace

import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest
import torch

from rtidp.data.replay import ReplayBuffer
from rtidp.envs.pusht_image import PushTImageEnv, dataset_image

if TYPE_CHECKING:
    from rtidp.config import PolicyConfig


def test_observation_layout_and_range():
    env = PushTImageEnv()
    obs, info = env.reset(seed=100000)
    assert obs["image"].shape == (3, 96, 96) and obs["image"].dtype == np.float32
    assert 0.0 <= obs["image"].min() and obs["image"].max() <= 1.0
    assert np.array_equal(obs["agent_pos"], info["state"][:2].astype(np.float32))
    assert obs in env.observation_space
    obs2, reward, *_ = env.step(np.array([256.0, 256.0]))
    assert obs2["image"].shape == (3, 96, 96) and np.isfinite(reward)
    assert np.array_equal(dataset_image(env.frame()), obs2["image"])
    with pytest.raises(ValueError, match="96, 96, 3"):
        dataset_image(np.zeros((84, 84, 3)))


def test_gymnasium_env_checker():
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(PushTImageEnv())


def test_simulator_frames_match_the_dataset(pusht_zarr):
    buf = ReplayBuffer(pusht_zarr)
    state, frames = buf.get("state"), buf.root["data"]["img"]
    env = PushTImageEnv()
    for r in np.random.default_rng(1).choice(len(state), 20, replace=False):
        env.reset(options={"state": state[r]})
        d = np.abs(env.frame().astype(np.float32) - np.asarray(frames[int(r)], dtype=np.float32))
        assert (d == 0).mean() >= 0.99 and d.mean() < 0.5, (int(r), float((d == 0).mean()), float(d.mean()))


def test_flat_env_observation_is_agent_pos_then_image():
    from rtidp.envs.registry import make_env

    flat, plain = make_env("pusht_image"), PushTImageEnv()
    o, _ = flat.reset(seed=100003)
    p, _ = plain.reset(seed=100003)
    assert o.shape == (2 + 3 * 96 * 96,) and o.dtype == np.float32 and o in flat.observation_space
    assert np.array_equal(o[:2], p["agent_pos"]) and np.array_equal(o[2:].reshape(3, 96, 96), p["image"])
    o2, *_ = flat.step(np.array([200.0, 300.0]))
    p2, *_ = plain.step(np.array([200.0, 300.0]))
    assert np.array_equal(o2[2:], p2["image"].reshape(-1))


def _small_image_zarr(src: Path, dst: Path, n_episodes: int = 3) -> Path:
    """The shared dataset's first episodes copied into a small replay buffer of the same layout."""
    import zarr

    buf = ReplayBuffer(src)
    end = int(buf.episode_ends[n_episodes - 1])
    root = zarr.open(str(dst), mode="w")
    for key in ("state", "keypoint", "action", "img"):
        root.create_dataset(f"data/{key}", data=np.asarray(buf.root["data"][key][:end]))
    root.create_dataset("meta/episode_ends", data=np.asarray(buf.episode_ends[:n_episodes]))
    return dst


def image_config(path: str, **vision: object) -> "PolicyConfig":
    from rtidp.config import DataConfig, ModelConfig, PolicyConfig, TrainConfig, VisionConfig

    return PolicyConfig(
        task="pusht_image",
        data=DataConfig(path=path, horizon=16, n_obs_steps=2, n_action_steps=8, val_ratio=0.34),
        model=ModelConfig(obs_dim=2 + 3 * 96 * 96, action_dim=2, down_dims=(16, 32), diffusion_step_embed_dim=16),
        train=TrainConfig(batch_size=4, warmup_steps=1, max_steps=3, val_every=3, val_batches=1, checkpoint_every=3,
                          snapshot_every=0, num_threads=1),
        vision=VisionConfig(encoder="small_cnn", feature_dim=8, width=16, **vision),  # type: ignore[arg-type]
    )


def test_image_dataset_layout_and_normalisation(tmp_path, pusht_zarr):
    from rtidp.data.dataset import build_dataset
    from rtidp.model.policy import DiffusionPolicy

    cfg = image_config(str(_small_image_zarr(pusht_zarr, tmp_path / "small.zarr")))
    data = build_dataset(cfg)
    buf = ReplayBuffer(cfg.data.path)
    state, img = buf.get("state"), buf.get("img")
    assert data.obs.shape == (len(state), 2 + 3 * 96 * 96)
    assert torch.equal(data.obs[:, :2], torch.from_numpy(state[:, :2].astype(np.float32)))
    assert torch.equal(data.obs[:, 2:].reshape(-1, 3, 96, 96), torch.from_numpy(dataset_image(img)))
    obs, action = data.batch(data.train_windows, torch.arange(4))
    assert obs.shape == (4, 2, 2 + 3 * 96 * 96) and action.shape == (4, 16, 2)  # only the To observed frames
    policy = DiffusionPolicy(cfg)
    policy.set_normalizers(data.obs, data.action)
    n = policy.obs_normalizer.normalize(data.obs)
    assert torch.allclose(n[:, 2:], data.obs[:, 2:] * 2 - 1)  # DP's fixed image range, whatever the pixels hold
    assert n[:, :2].min() == pytest.approx(-1, abs=1e-5) and n[:, :2].max() == pytest.approx(1, abs=1e-5)


def test_observation_sample_reads_only_the_sampled_frames(tmp_path, pusht_zarr):
    """The latency sample equals the full dataset's windows (same seed), without decoding every frame."""
    from rtidp.data.dataset import build_dataset, sample_observations

    cfg = image_config(str(_small_image_zarr(pusht_zarr, tmp_path / "small.zarr")))
    data = build_dataset(cfg)
    idx = torch.randint(len(data.train_windows), (6,), generator=torch.Generator().manual_seed(3))
    want = data.batch(data.train_windows, idx)[0]
    got = sample_observations(cfg, 6, seed=3)
    assert got.shape == (6, 2, 2 + 3 * 96 * 96) and torch.equal(got, want)
    assert not torch.equal(got, sample_observations(cfg, 6, seed=4))


def test_image_policy_trains_its_encoder_and_round_trips(tmp_path, pusht_zarr, one_thread):
    from rtidp.model.checkpoint import load_policy
    from rtidp.train.loop import Trainer

    cfg = image_config(str(_small_image_zarr(pusht_zarr, tmp_path / "small.zarr")))
    tr = Trainer(cfg, tmp_path / "run")
    enc0 = {k: v.clone() for k, v in tr.policy.obs_encoder.state_dict().items()}
    tr.run(progress=False)
    moved = [k for k, v in tr.policy.obs_encoder.state_dict().items() if not torch.equal(v, enc0[k])]
    assert moved, "the encoder must be trained with the network"
    p = load_policy(tmp_path / "run" / "policy.safetensors")
    assert p.cfg == cfg and p.global_cond_dim == 2 * (2 + 8)
    for k, v in tr.ema_weights()["obs_encoder"].items():
        assert torch.equal(p.obs_encoder.state_dict()[k], v), k
    # resume: the encoder's raw weights, EMA and optimiser state come back
    tr2 = Trainer(cfg, tmp_path / "run2")
    tr2.load(tmp_path / "run" / "latest.safetensors")
    for k, v in tr.policy.obs_encoder.state_dict().items():
        assert torch.equal(tr2.policy.obs_encoder.state_dict()[k], v), k
    # inference: a centre crop (deterministic), training: random crops
    obs, _ = tr.data.batch(tr.data.train_windows, torch.arange(3))
    assert torch.equal(p.global_cond(obs), p.global_cond(obs)) and p.global_cond(obs).shape == (3, 20)
    g = torch.Generator().manual_seed(0)
    assert not torch.equal(p.global_cond(obs, random_crop=True, generator=g), p.global_cond(obs))
    out = p.predict_action(obs, generator=torch.Generator().manual_seed(0))
    assert out["action"].shape == (3, 8, 2) and torch.isfinite(out["action"]).all()


def test_image_config_checks_the_observation_width():
    from rtidp.config import ConfigError

    with pytest.raises(ConfigError, match="obs_dim"):
        cfg = image_config("x.zarr")
        type(cfg).from_dict({**cfg.to_dict(), "model": {**cfg.to_dict()["model"], "obs_dim": 20}})
    with pytest.raises(ConfigError, match="vision.crop"):
        image_config("x.zarr", crop=120)


def test_image_policy_closed_loop_in_the_simulator(tmp_path, one_thread):
    """rtidp eval's path: the flat image env, the controller's history and RTI warm steps with the encoder once
    per prediction (its conditioning reused by every warm step)."""
    from rtidp.evaluate.rollout import EvalConfig
    from rtidp.evaluate.sweep import evaluate
    from rtidp.model.checkpoint import save_policy
    from rtidp.model.policy import DiffusionPolicy
    from rtidp.sampling.factory import SamplerSpec

    cfg = image_config("unused.zarr")
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg)
    obs = torch.rand(50, cfg.model.obs_dim)
    obs[:, :2] *= 512
    policy.set_normalizers(obs, torch.rand(50, 2) * 512)
    path = tmp_path / "img.safetensors"
    save_policy(path, policy)
    calls = []
    original = DiffusionPolicy.global_cond
    try:
        DiffusionPolicy.global_cond = (  # type: ignore[method-assign]
            lambda self, *a, **k: calls.append(torch.is_grad_enabled()) or original(self, *a, **k))
        s = evaluate(EvalConfig(checkpoint=str(path), sampler=replace(SamplerSpec.paper(), rti_steps=(2, 1, 0)), n_episodes=2, n_action_steps=1, batch=2,
                                max_steps=6, workers=1, threads_per_worker=1, warmup_calls=1, backend="eager"),
                     progress=False)
    finally:
        DiffusionPolicy.global_cond = original  # type: ignore[method-assign]
    assert s.n_episodes == 2 and all(e["steps"] == 6 for e in s.episodes)
    assert s.nfe_histogram == {"100": 2, "3": 10}  # per episode: the full denoise, then five warm starts of 3 steps
    assert len(calls) == 6  # one conditioning per batched prediction, reused by its network calls
    assert not any(calls)  # the encoder runs without recording a graph


def test_bench_reports_the_encoder_share(one_thread):
    from rtidp.evaluate.bench import bench
    from rtidp.evaluate.compare import format_markdown
    from rtidp.model.policy import DiffusionPolicy
    from rtidp.sampling.factory import SamplerSpec

    torch.manual_seed(0)
    policy = DiffusionPolicy(image_config("unused.zarr")).eval()
    obs = torch.rand(4, 2, policy.cfg.model.obs_dim)
    rows = bench(policy, [replace(SamplerSpec.paper(), rti_steps=(2, 1, 0))], batches=(1,), backend="eager", n_calls=5,
                 warmup=1, obs=obs)
    r = rows[0]
    assert r["encoder"] == "small_cnn" and r["nfe"] == 3
    assert 0 < r["encode_ms_median"] < r["pred_ms_median"] and r["encoder_share"] == pytest.approx(
        r["encode_ms_median"] / r["pred_ms_median"])
    table = format_markdown([{"name": "RTI", "checkpoint": "x", "latency": r, "speedup_vs_dp": None,
                              "score": {"n_action_steps": 1, "score_mean": 0.5, "score_std": 0.1, "success_rate": 0.2}}])
    assert "of which encoder ms (share)" in table and f"({r['encoder_share']:.0%})" in table


def test_baseline_students_refuse_image_policies():
    from rtidp.model.init_from import init_from_dp
    from rtidp.model.policy import DiffusionPolicy

    dp = DiffusionPolicy(image_config("unused.zarr"))
    with pytest.raises(ValueError, match="low-dimensional policies only"):
        init_from_dp(DiffusionPolicy(image_config("unused.zarr")), dp)
