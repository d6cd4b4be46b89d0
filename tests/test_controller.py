"""RTIController: the closed loop (history, queue, resets, warm start) over the stateless samplers."""

from dataclasses import replace
import pytest
import torch
from diffusers import DDIMScheduler, DDPMScheduler

from conftest import tiny_policy
from rtidp import RTIController
from rtidp.config import NoiseConfig
from rtidp.control import ObsWindow
from rtidp.sampling.factory import SamplerSpec
from rtidp.sampling.full import FullSampler
from rtidp.sampling.rti import WarmStart

pytestmark = pytest.mark.usefixtures("one_thread")  # tiny networks run fastest on one thread


@pytest.fixture(scope="module")
def policy():
    return tiny_policy().eval()


def _obs(b, seed=0):
    return torch.rand(b, 20, generator=torch.Generator().manual_seed(seed)) * 512


def test_obs_window_fills_on_reset_then_shifts():
    w = ObsWindow(2)
    first = torch.tensor([[1.0, 1.0], [0.0, 0.0]])
    assert torch.equal(w.push(first), first[:, None].repeat(1, 2, 1))
    out = w.push(torch.tensor([[5.0, 5.0], [3.0, 3.0]]))
    assert out[0].tolist() == [[1, 1], [5, 5]] and out[1].tolist() == [[0, 0], [3, 3]]
    w.reset(torch.tensor([False, True]))
    out = w.push(torch.tensor([[6.0, 6.0], [9.0, 9.0]]))
    assert out[0].tolist() == [[5, 5], [6, 6]] and out[1].tolist() == [[9, 9], [9, 9]]
    with pytest.raises(ValueError, match="reset\\(\\) without a mask"):
        w.push(torch.zeros(3, 2))


def test_dp_mode_equals_open_loop_prediction_and_replans_every_n(policy):
    obs = _obs(2)
    ctl = RTIController.from_policy(policy, SamplerSpec("ddpm"), generator=torch.Generator().manual_seed(4))
    assert ctl.n_action_steps == 8
    ref = policy.predict_action(obs[:, None].repeat(1, 2, 1), FullSampler(policy.cfg.noise),
                                generator=torch.Generator().manual_seed(4))
    got = torch.stack([ctl.select_action(obs) for _ in range(8)], dim=1)
    assert torch.equal(got, ref["action"])
    assert ctl.last_nfe == 0.0 and not ctl.last_predicted.any()  # the 8th action came from the queue
    ctl.select_action(obs)
    assert ctl.last_predicted.all() and ctl.last_nfe == 100


def test_rti_first_call_is_full_denoise_then_warm_start_of_the_shifted_chunk(policy):
    noise = policy.cfg.noise
    obs0, obs1 = _obs(3, 0), _obs(3, 1)
    ctl = RTIController.from_policy(policy, replace(SamplerSpec.paper(), rti_steps=(2, 1, 0)), generator=torch.Generator().manual_seed(0))
    a0 = ctl.select_action(obs0)
    assert ctl.last_nfe == 100
    g = torch.Generator().manual_seed(0)
    cond0 = policy.global_cond(obs0[:, None].repeat(1, 2, 1))
    chunk0 = FullSampler(noise).sample(policy.eps, cond0, (3, 16, 2), g)
    assert torch.equal(a0, policy.from_model_space(chunk0)[:, 1])
    a1 = ctl.select_action(obs1)
    assert ctl.last_nfe == 3
    cond1 = policy.global_cond(torch.stack([obs0, obs1], dim=1))
    chunk1 = WarmStart(noise, (2, 1, 0))(policy.eps, chunk0, 1, cond1, g)
    assert torch.equal(a1, policy.from_model_space(chunk1)[:, 1])
    assert torch.equal(ctl.prev, chunk1)


def test_newest_observations_condition_the_prediction(policy):
    """A longer history is conditioned on its newest To steps (diffusion_policy's wrapper keeps exactly To)."""
    hist = torch.rand(1, 5, 20) * 512
    changed = hist.clone()
    changed[:, -1] += 50
    assert not torch.equal(policy.global_cond(hist), policy.global_cond(changed))
    assert torch.equal(policy.global_cond(hist), policy.global_cond(hist[:, -2:]))


def test_per_environment_reset_restarts_only_those(policy):
    spec = replace(SamplerSpec.paper(), rti_steps=(2, 1, 0))

    def run(prev_override=None):
        ctl = RTIController.from_policy(policy, spec, generator=torch.Generator().manual_seed(0))
        ctl.select_action(_obs(3, 0))
        if prev_override is not None:
            ctl.prev = prev_override(ctl.prev.clone())
        ctl.reset(torch.tensor([False, True, False]))
        a = ctl.select_action(_obs(3, 1))
        return a, ctl

    out, ctl = run()
    assert ctl.last_nfe == pytest.approx((100 + 2 * 3) / 3)
    assert ctl.has_prev.all()

    def garbage(p):
        p[1] = 1e3
        return p

    assert torch.equal(run(garbage)[0], out)  # the reset environment's old chunk does not matter

    def nudge(p):
        p[0] += 0.5
        return p

    o2 = run(nudge)[0]
    assert torch.equal(o2[2], out[2]) and not torch.equal(o2[0], out[0])  # no leak between environments
    with pytest.raises(ValueError, match="boolean"):
        ctl.reset(torch.tensor([0, 1, 0]))
    with pytest.raises(ValueError, match="shape \\(3,\\)"):
        ctl.reset(torch.tensor([True, False]))


def test_queue_of_several_actions_and_out_of_sync_environments(policy):
    spec = replace(SamplerSpec.paper(), rti_steps=(2, 1, 0))
    ctl = RTIController.from_policy(policy, spec, n_action_steps=4, generator=torch.Generator().manual_seed(1))
    obs = _obs(2)
    acts = [ctl.select_action(obs) for _ in range(4)]
    chunk = ctl.last_chunk
    assert torch.equal(torch.stack(acts, 1), chunk[:, 1:5])
    prev = ctl.prev.clone()
    ctl.select_action(obs)
    assert ctl.last_predicted.all() and ctl.last_nfe == 3
    g = torch.Generator().manual_seed(1)
    _ = FullSampler(policy.cfg.noise).sample(policy.eps, policy.global_cond(obs[:, None].repeat(1, 2, 1)), (2, 16, 2), g)
    expect = WarmStart(policy.cfg.noise, (2, 1, 0))(policy.eps, prev, 4, policy.global_cond(obs[:, None].repeat(1, 2, 1)), g)
    assert torch.equal(ctl.prev, expect)  # shifted by the 4 actions handed out
    # environment 1 restarts mid-queue: only it predicts, environment 0 keeps popping its queue
    queued = ctl.queue[0, 1].clone()
    ctl.reset(torch.tensor([False, True]))
    a = ctl.select_action(obs)
    assert ctl.last_predicted.tolist() == [False, True] and ctl.last_nfe == 100
    assert torch.equal(a[0], queued)


def test_select_chunk_hands_out_every_action(policy):
    ctl = RTIController.from_policy(policy, SamplerSpec.paper(), n_action_steps=3, generator=torch.Generator().manual_seed(2))
    c = ctl.select_chunk(_obs(2))
    assert c.shape == (2, 3, 2) and torch.equal(c, ctl.last_chunk[:, 1:4])
    ctl.select_chunk(_obs(2, 1))
    assert ctl.last_nfe == 3


def test_user_eps_network_and_diffusers_scheduler_objects(policy):
    """The README's path: any eps network, a diffusers scheduler object, plain callables for (un)normalising."""
    net = policy.model  # stands for a user's own nn.Module

    def make(schedule, **kw):
        return RTIController(net, schedule, n_obs_steps=2, horizon=16, action_dim=2, spec=SamplerSpec.paper(),
                             obs_to_cond=policy.global_cond, chunk_to_action=policy.from_model_space,
                             generator=torch.Generator().manual_seed(3), **kw)

    sched = DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                          prediction_type="epsilon")
    a, b = make(sched), make(NoiseConfig())
    for k in range(3):
        assert torch.equal(a.select_action(_obs(2, k)), b.select_action(_obs(2, k)))
    # a DDIM scheduler object: the first prediction is DDIM with its own step count
    ddim = DDIMScheduler.from_config(sched.config)
    ddim.set_timesteps(5)
    c = make(ddim)
    c.select_action(_obs(1))
    assert c.last_nfe == 5
    c.select_action(_obs(1))
    assert c.last_nfe == 3
    from diffusers import EulerDiscreteScheduler

    with pytest.raises(TypeError, match="DDPMScheduler / DDIMScheduler"):
        make(EulerDiscreteScheduler(num_train_timesteps=100))


def test_dtype_follows_the_inputs(policy):
    p64 = tiny_policy().double().eval()
    ctl = RTIController.from_policy(p64, SamplerSpec.paper(), generator=torch.Generator().manual_seed(0))
    for k in range(2):
        a = ctl.select_action(_obs(2, k).double())
    assert a.dtype == torch.float64 and ctl.prev.dtype == torch.float64


def test_bad_inputs_are_named(policy):
    ctl = RTIController.from_policy(policy, SamplerSpec.paper())
    with pytest.raises(ValueError, match="shape \\(B, 20\\)"):
        ctl.select_action(torch.zeros(2, 2, 20))
    bad = _obs(2)
    bad[1, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf \\(environments \\[1\\]\\)"):
        ctl.select_action(bad)
    ctl.select_action(_obs(2))
    with pytest.raises(ValueError, match="holds 2 environments"):
        ctl.select_action(_obs(3))
    ctl.reset()
    assert ctl.select_action(_obs(3)).shape == (3, 2)  # a full reset allows a new batch size
    with pytest.raises(ValueError, match="does not fit in the horizon"):
        RTIController.from_policy(policy, SamplerSpec.paper(), n_action_steps=16)
    with pytest.raises(ValueError, match="positive integer"):
        RTIController.from_policy(policy, SamplerSpec.paper(), n_action_steps=0)
    with pytest.raises(ValueError, match="obs is on meta but the policy is on cpu"):
        RTIController.from_policy(policy, SamplerSpec.paper()).select_action(torch.zeros(2, 20, device="meta"))
    broken = tiny_policy().eval()
    broken.action_normalizer.scale.zero_()
    with pytest.raises(FloatingPointError, match="zero scale"):
        RTIController.from_policy(broken, SamplerSpec("ddim", 2)).select_action(_obs(1))


def test_predict_from_a_longer_window_uses_the_newest_steps_and_returns_a_copy(policy):
    net = policy.model

    def make():
        return RTIController(net, NoiseConfig(), n_obs_steps=2, horizon=16, action_dim=2, spec=SamplerSpec.paper(),
                             generator=torch.Generator().manual_seed(0))

    window = torch.rand(2, 4, 20)
    a, b = make(), make()
    out = a.predict(window)
    assert torch.equal(out, b.predict(window[:, -2:]))
    kept = out.clone()
    a.reset(torch.tensor([True, False]))
    a.select_action(window[:, -1])  # env 0 predicts alone: the earlier result must not change under the caller
    assert torch.equal(out, kept)
