import pytest
import torch

from conftest import tiny_config, tiny_policy
from rtidp.config import NoiseConfig
from rtidp.model.policy import DiffusionPolicy
from rtidp.sampling.discrete import clip_guess, scale_dims, snap, unscale_dims
from rtidp.sampling.full import FullSampler
from rtidp.sampling.rti import RTISampler, parse_steps, shift_chunk, steps_from


@pytest.fixture(scope="module")
def policy():
    return tiny_policy().eval()


def _cond(policy, b, seed=1):
    g = torch.Generator().manual_seed(seed)
    return policy.global_cond(torch.rand(b, 2, 20, generator=g) * 512)


def test_full_list_from_noise_reproduces_standard_sampling(policy):
    noise = NoiseConfig()
    cond = _cond(policy, 2)
    x = torch.randn(2, 16, 2, generator=torch.Generator().manual_seed(5))
    ref = FullSampler(noise).denoise(policy.eps, x.clone(), cond, FullSampler(noise).scheduler.timesteps,
                                     torch.Generator().manual_seed(9))
    rti = RTISampler(noise, steps=list(range(99, -1, -1)), guess="raw")
    rti.prev = x.clone()
    rti.notify_executed(0)
    out = rti.sample(policy.eps, cond, (2, 16, 2), torch.Generator().manual_seed(9), reset=torch.zeros(2, dtype=torch.bool))
    assert torch.equal(out, ref)
    assert rti.nfe_last == 100
    # and the first prediction of an episode is exactly the cold DDPM-100 sample
    cold = FullSampler(noise).sample(policy.eps, cond, (2, 16, 2), torch.Generator().manual_seed(3))
    assert torch.equal(RTISampler(noise).sample(policy.eps, cond, (2, 16, 2), torch.Generator().manual_seed(3)), cold)


def test_shift_by_one_and_by_n():
    c = torch.arange(5.0).reshape(1, 5, 1).repeat(2, 1, 2)
    assert shift_chunk(c, 1)[0, :, 0].tolist() == [1, 2, 3, 4, 4]
    assert shift_chunk(c, 3)[0, :, 0].tolist() == [3, 4, 4, 4, 4]
    assert shift_chunk(c, 9)[0, :, 0].tolist() == [4, 4, 4, 4, 4]
    assert torch.equal(shift_chunk(c, 0), c)


def test_guess_uses_executed_count(policy):
    rti = RTISampler(NoiseConfig(), steps=[0])
    prev = torch.arange(16.0).reshape(1, 16, 1).repeat(1, 1, 2)
    rti.prev = prev
    rti.notify_executed(4)
    g = rti.initial_guess(prev, None)
    assert g[0, :, 0].tolist() == list(range(4, 16)) + [15] * 4


def test_per_environment_reset(policy):
    noise = NoiseConfig()
    cond = _cond(policy, 3)
    shape = (3, 16, 2)
    rti = RTISampler(noise, steps=[2, 1, 0])
    first = rti.sample(policy.eps, cond, shape, torch.Generator().manual_seed(0))
    assert rti.nfe_last == 100

    def second(prev):
        r = RTISampler(noise, steps=[2, 1, 0])
        r.prev = prev.clone()
        out = r.sample(policy.eps, cond, shape, torch.Generator().manual_seed(1), reset=torch.tensor([False, True, False]))
        return out, r.nfe_last

    out, nfe = second(first)
    assert nfe == pytest.approx((100 + 2 * 3) / 3)
    garbage = first.clone()
    garbage[1] = 1e3  # the reset environment's old chunk must not matter
    assert torch.equal(second(garbage)[0], out)
    other = first.clone()
    other[0] += 0.5  # one environment's chunk never leaks into another's
    o2 = second(other)[0]
    assert torch.equal(o2[2], out[2]) and not torch.equal(o2[0], out[0])
    # the reset environment got a full denoise: not a function of its previous chunk, and different from warm rows
    warm_only = RTISampler(noise, steps=[2, 1, 0])
    warm_only.prev = first.clone()
    w = warm_only.sample(policy.eps, cond, shape, torch.Generator().manual_seed(1), reset=torch.zeros(3, dtype=torch.bool))
    assert warm_only.nfe_last == 3
    assert (w[1] - out[1]).abs().max() > 1e-3


def test_renoise_guess_follows_forward_process(policy):
    noise = NoiseConfig()
    rti = RTISampler(noise, steps=[10, 5, 0], guess="renoise")
    prev = torch.full((4000, 16, 2), 0.5)
    rti.notify_executed(1)
    g = rti.initial_guess(prev, torch.Generator().manual_seed(0))
    ab = rti.scheduler.alphas_cumprod[10]
    assert g.mean().item() == pytest.approx(0.5 * ab.sqrt().item(), abs=2e-3)
    assert g.std().item() == pytest.approx((1 - ab).sqrt().item(), rel=2e-2)


def test_step_lists_validated():
    assert parse_steps([3, 1, 0], 100) == [3, 1, 0]
    assert steps_from(6, 2) == [6, 4, 2, 0]
    for bad in ([], [1, 2, 0], [3, 1], [100, 0]):
        with pytest.raises(ValueError):
            parse_steps(bad, 100)
    with pytest.raises(ValueError, match="stride"):
        RTISampler(NoiseConfig(), steps=[3, 1, 0], step_kind="ddim")
    RTISampler(NoiseConfig(), steps=[4, 2, 0], step_kind="ddim")


def test_clip_scale_and_snap():
    x = torch.tensor([[[0.3, -0.9, 0.0], [0.1, 0.7, -0.2]]])
    c = clip_guess(x, [1, 2], 10)
    assert torch.allclose(c[..., 0], x[..., 0])
    assert c[0, :, 1].tolist() == pytest.approx([-0.1, 0.1])
    assert c[0, :, 2].tolist() == pytest.approx([0.1, -0.1])
    s = scale_dims(x, [-1], 10)
    assert s[0, :, 2].tolist() == pytest.approx([0.0, -0.02])
    torch.testing.assert_close(unscale_dims(s, [-1], 10), x)
    assert snap(x, [1])[0, :, 1].tolist() == [-1.0, 1.0]
    assert torch.equal(clip_guess(x, [], 10), x)
    with pytest.raises(ValueError, match="out of range"):
        snap(x, [3])


def test_scale_strategy_in_policy_round_trip():
    cfg = tiny_config()
    cfg.model.action_dim = 3
    cfg.discrete.dims = (2,)
    cfg.discrete.scale_factor = 10.0
    p = DiffusionPolicy(cfg)
    act = torch.cat([torch.rand(50, 2) * 5, torch.where(torch.rand(50, 1) > 0.5, 1.0, -1.0)], dim=1)
    p.set_normalizers(torch.rand(50, 20), act)
    m = p.to_model_space(act)
    assert m[:, 2].abs().max().item() == pytest.approx(0.1)  # gripper at +-1/factor where the network sees it
    assert m[:, :2].abs().max().item() == pytest.approx(1.0, abs=1e-5)
    torch.testing.assert_close(p.from_model_space(m), act, rtol=1e-5, atol=1e-5)
    # outputs snap to +-1 even from an in-between value
    assert p.from_model_space(torch.tensor([[0.0, 0.0, 0.03]]))[0, 2].item() == 1.0


def test_cached_ddpm_step_is_bit_identical_to_diffusers():
    from rtidp.model.noise import ddpm_scheduler
    from rtidp.sampling.ddpm_step import DDPMStep

    torch.manual_seed(0)
    W = torch.randn(2, 2)

    def eps(x, t):
        return torch.tanh(x @ W) * (1 + t / 100)

    for timesteps in (None, [5, 3, 0], [2, 1, 0]):
        ref_s, fast_s = ddpm_scheduler(NoiseConfig()), ddpm_scheduler(NoiseConfig())
        for s in (ref_s, fast_s):
            s.set_timesteps(100) if timesteps is None else s.set_timesteps(timesteps=timesteps)
        step = DDPMStep(fast_s)
        x_ref = x_fast = torch.randn(3, 16, 2) * 2
        g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
        for t in ref_s.timesteps:
            x_ref = ref_s.step(eps(x_ref, t), t, x_ref, generator=g1).prev_sample
            x_fast = step(eps(x_fast, t), t, x_fast, g2)
        assert torch.equal(x_ref, x_fast)
