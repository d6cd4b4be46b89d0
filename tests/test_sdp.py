"""Streaming Diffusion Policy: per-position DDPM step, training levels, the buffer's defining property, DP warm start."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from diffusers import DDPMScheduler

from conftest import started_from_tiny_dp, tiny_config, tiny_policy
from tolerances import assert_float32_close, layer_depth
from rtidp.config import ConfigError, DataConfig, NoiseConfig, PolicyConfig
from rtidp.control.controller import RTIController
from rtidp.data.dataset import WindowDataset
from rtidp.data.windows import window_indices
from rtidp.sampling.factory import SamplerSpec
from rtidp.sampling.noise import ddpm_scheduler
from rtidp.sampling.streaming import PositionDDPM, StreamingSampler, chunk_levels, training_levels

pytestmark = pytest.mark.usefixtures("one_thread")


def sdp_config(**train: object) -> PolicyConfig:
    c = tiny_config(**train)
    return PolicyConfig(data=DataConfig(horizon=20, n_obs_steps=2, n_action_steps=8), model=c.model, train=c.train,
                        method="sdp")


def test_steady_state_levels_are_sdp_push_t_values():
    lv = chunk_levels(20, 2, 8, 100)
    assert lv.tolist() == [49] * 9 + [99] * 11  # the observed step and chunk 0 at 49; chunk 1 and the leftover at 99
    assert StreamingSampler(NoiseConfig(), 20, 2, 8).nfe == 50


def test_position_step_at_uniform_levels_is_diffusers_ddpm_step():
    sched = ddpm_scheduler(NoiseConfig())
    step = PositionDDPM(NoiseConfig())
    g = torch.Generator().manual_seed(0)
    x, e = torch.randn(3, 20, 2, generator=g), torch.randn(3, 20, 2, generator=g)
    for t in (99, 50, 1, 0):
        ref = sched.step(e, t, x, generator=torch.Generator().manual_seed(1)).prev_sample
        noise = torch.randn(x.shape, generator=torch.Generator().manual_seed(1))
        out = step.step(e, torch.full((3, 20), t), x, noise)
        assert torch.allclose(out, ref, atol=2e-5), t  # SDP's formulas use the betas, diffusers 1 - abar_t / abar_t-1
    # positions at different levels each take their own step; positions below 0 are kept
    lv = torch.tensor([[0] * 5 + [50] * 10 + [-1] * 5])
    out = step.step(e[:1], lv, x[:1], torch.zeros_like(x[:1]))
    ref0 = DDPMScheduler.from_config(sched.config).step(e[:1], 0, x[:1]).prev_sample
    assert torch.allclose(out[:, :5], ref0[:, :5], atol=2e-5)
    assert torch.equal(out[:, 15:], x[:1, 15:])


def test_training_levels_mix_constant_and_chunkwise():
    g = torch.Generator().manual_seed(0)
    constant = chunked = 0
    for _ in range(200):
        lv = training_levels(4, 20, 2, 8, 100, 0.2, g)
        assert lv.shape == (4, 20) and int(lv.min()) >= 0 and int(lv.max()) <= 99
        if bool((lv == lv[:, :1]).all()):
            constant += 1
        else:
            chunked += 1
            assert bool((lv[:, 1:] >= lv[:, :-1]).all())  # levels rise along the buffer
            assert bool((lv[:, 9:] - lv[:, :9].max(1, keepdim=True).values == 50).all())  # one offset, chunks 50 apart
    assert 20 <= constant <= 65 and chunked > 100  # 0.2 of 200 batches: 40 expected


class Recorder:
    """Wraps an eps function and keeps the sample and levels of every call."""

    def __init__(self, fn):
        self.fn, self.levels, self.samples = fn, [], []

    def __call__(self, x, t, cond, *a):
        self.levels.append(t.clone())
        self.samples.append(x.clone())
        return self.fn(x, t, cond, *a)


def test_one_prediction_cleans_the_first_chunk_and_levels_rise_along_the_buffer():
    policy = tiny_policy(sdp_config())
    rec = Recorder(policy.eps)
    ctl = RTIController.from_policy(policy, SamplerSpec("sdp"), eps=rec, generator=torch.Generator().manual_seed(0))
    assert ctl.n_action_steps == 8
    obs = torch.rand(2, 20) * 512
    ctl.select_action(obs)
    assert len(rec.levels) == 50 and ctl.last_nfe == 50
    for lv in rec.levels:
        assert bool((lv[:, 2:] >= lv[:, 1:-1]).all())  # rise (never fall) after the observed step
    last = rec.levels[-1]
    assert bool((last[:, 1:9] == 0).all())  # the executed chunk takes its last step at level 0: clean afterwards
    assert bool((last[:, 9:] == 50).all())  # the next chunk is left at level 49
    first_buffer = ctl.prev.clone()
    for _ in range(7):
        ctl.select_action(obs)
    assert len(rec.levels) == 50  # the queue of 8 actions runs before the next prediction
    ctl.select_action(obs)
    assert len(rec.levels) == 100
    assert rec.levels[50][0].tolist() == [49] * 9 + [99] * 11  # back to the steady-state levels
    assert torch.equal(rec.samples[50][:, :9], first_buffer[:, 8:17])  # the buffer went on, shifted by the chunk


def test_refill_shifts_by_a_chunk_and_appends_noise():
    sdp = StreamingSampler(NoiseConfig(), 20, 2, 8)
    prev = torch.arange(20.0)[None, :, None].expand(2, 20, 2)
    new = sdp.refill(prev, torch.Generator().manual_seed(0))
    assert torch.equal(new[:, :9], prev[:, 8:17])  # the last executed action, then chunk 1; the 3 leftover dropped
    assert new.shape == prev.shape and not torch.equal(new[:, 9:], prev[:, :11])
    with pytest.raises(ValueError, match="shifts its buffer by the 8 actions"):
        sdp.run(lambda x, t, c: x, prev, 1, torch.zeros(2, 40))


def test_sdp_network_from_dp_weights_is_the_dp_at_uniform_levels():
    dp, sdp, x, cond = started_from_tiny_dp(sdp_config(), 3)
    t = torch.tensor([3, 40, 99])
    with torch.no_grad():  # the same function through layers of other shapes (the flattened time embedding)
        ref = dp.eps(x, t, cond)
        assert_float32_close(sdp.eps(x, t[:, None].expand(3, 20), cond), ref, layer_depth(sdp.model), what="SDP at uniform levels")
    assert torch.equal(sdp.obs_normalizer.scale, dp.obs_normalizer.scale)


def test_sdp_trains_and_refuses_other_samplers(tmp_path):
    from conftest import synthetic_dataset
    from rtidp.model.checkpoint import load_policy
    from rtidp.train.loop import Trainer

    base = synthetic_dataset()
    ends = np.arange(1, 7) * 40
    train = np.ones(6, dtype=bool)
    train[-1] = False
    data = WindowDataset(base.obs, base.action, torch.from_numpy(window_indices(ends, 20, 1, 7, train)),
                         torch.from_numpy(window_indices(ends, 20, 1, 7, ~train)), 5, 1)
    cfg = sdp_config(max_steps=20)
    Trainer(cfg, tmp_path, data).run(progress=False)
    policy = load_policy(tmp_path / "policy.safetensors")
    assert policy.method == "sdp" and policy.horizon == 20
    ctl = RTIController.from_policy(policy, generator=torch.Generator().manual_seed(0))  # its own sampler by default
    a = ctl.select_action(base.obs[:2])
    assert a.shape == (2, 2) and torch.isfinite(a).all()
    with pytest.raises(ValueError, match="does not run SDP policies"):
        RTIController.from_policy(policy, SamplerSpec.paper())
    with pytest.raises(ConfigError, match="at least two chunks"):
        PolicyConfig(method="sdp")  # horizon 16 holds one chunk of 8 after the observed step


def test_bench_times_the_streaming_prediction():
    from rtidp.evaluate.bench import bench

    policy = tiny_policy(sdp_config())
    row = bench(policy, [SamplerSpec("sdp")], batches=(1,), n_calls=3, warmup=1)[0]
    assert row["nfe"] == 50 and row["sampler"] == "sdp" and row["pred_ms_median"] > row["forward_ms_median"] > 0


FIXTURE = Path(__file__).parent / "fixtures" / "baselines" / "sdp_unet.safetensors"


def test_network_and_step_reproduce_the_authors_code():
    """Goldens from Streaming Diffusion Policy's own ConditionalUnet1D (tedi) and DDPMTEDiScheduler
    (scripts/fixtures/make_sdp_network_fixture.py, another machine and torch build): its state dict loads one to one;
    the outputs agree to float32 rounding (tests/tolerances.py). The network through its layers; the scheduler's
    step and add_noise are the authors' formulas operation for operation (its code, run here, gives rtidp's outputs
    bit for bit), so only what IEEE arithmetic leaves open may differ: the golden machine's `** 0.5` (not the
    correctly rounded sqrt: its level-0 value is exp(0.5 log a)) and, for the step, the normal draw."""
    from safetensors.torch import load_file

    from rtidp.model.unet1d import ConditionalUnet1D

    f = load_file(FIXTURE)
    net = ConditionalUnet1D(2, 40, 16, (16, 32), 5, 8, True, time_cond="per_position", horizon=20).eval()
    net.load_state_dict({k[6:]: v for k, v in f.items() if k.startswith("model/")}, strict=True)
    with torch.no_grad():
        out = net(f["in/sample"], f["in/levels"], f["in/global_cond"])
    assert_float32_close(out, f["out/eps"], layer_depth(net), what="network")
    step = PositionDDPM(NoiseConfig())
    noise = torch.randn(f["in/sample"].shape, generator=torch.Generator().manual_seed(2))
    # step: 5 powers (sqrt(1 - a), sqrt(a), sqrt(a_prev), sqrt(alpha), the std) and the draw; add_noise: 2 powers
    assert_float32_close(step.step(f["out/eps"], f["in/step_levels"], f["in/sample"], noise), f["out/step"], 6,
                         what="step")
    assert_float32_close(step.add_noise(f["in/sample"], f["in/noise"], f["in/levels"]), f["out/add_noise"], 2,
                         what="add_noise")


def test_sdp_refuses_what_it_cannot_run():
    policy = tiny_policy(sdp_config())
    with pytest.raises(ValueError, match="n_action_steps must be 8"):
        RTIController.from_policy(policy, SamplerSpec("sdp"), n_action_steps=1)
    with pytest.raises(ValueError, match="num_inference_steps does not apply"):
        RTIController.from_policy(policy, SamplerSpec("sdp", num_inference_steps=10))
    from rtidp.deploy.export import export_policy
    from rtidp.evaluate.sensitivity import observation_sensitivity
    from rtidp.theory.tune import tune_k

    with pytest.raises(ValueError, match="does not run SDP policies"):
        export_policy(policy, "unused-dir")
    with pytest.raises(ValueError, match="does not run SDP policies"):
        observation_sensitivity(policy, SamplerSpec.paper())
    with pytest.raises(ValueError, match="does not run SDP policies"):
        tune_k(policy, None, 1.0)  # type: ignore[arg-type]
