"""diffusion_policy checkpoints and live policies under rtidp, against goldens recorded by diffusion_policy itself.

Fixtures: tests/fixtures/diffusion_policy/*.ckpt were written by diffusion_policy's own workspace save
(scripts/fixtures/make_diffusion_policy_fixture.py, commit and versions in its README); the goldens are
outputs of the reloaded diffusion_policy policy object (diffusers 0.11.1, as diffusion_policy pins).
"""

from dataclasses import replace
import os
from pathlib import Path

import pytest
import torch
from diffusers import DDPMScheduler
from safetensors.torch import load_file

from rtidp import RTIController
from rtidp.cli import main
from rtidp.interop import load_policy_any
from rtidp.interop.diffusion_policy import DPPolicyRTI, UnsupportedPolicyError, load_dp_checkpoint
from rtidp.interop.safe_pickle import UnsafePickleError, load_checkpoint, to_plain
from rtidp.model.checkpoint import CheckpointError, load_policy
from rtidp.sampling.factory import SamplerSpec
from rtidp.sampling.full import FullSampler
from tolerances import assert_float32_close, float32_atol, layer_depth

pytestmark = pytest.mark.usefixtures("one_thread")  # tiny networks run fastest on one thread

FIX = Path(__file__).parent / "fixtures" / "diffusion_policy"
VARIANTS = ("global", "inpaint")


def _ckpt(v):
    return FIX / f"pusht_lowdim_{v}.ckpt"


def _golden(v):
    return load_file(str(FIX / f"pusht_lowdim_{v}_golden.safetensors"))


@pytest.fixture(scope="module", params=VARIANTS)
def loaded(request):
    return request.param, load_dp_checkpoint(_ckpt(request.param)), _golden(request.param)


class _Diffusers011Step:
    """diffusers 0.11.1's DDPMScheduler.step (epsilon, fixed_small, clip_sample), which diffusion_policy pins and its
    goldens ran, transcribed with FullSampler's step signature: its coefficients use the stored betas[t] and alphas[t];
    rtidp's step (newer diffusers' formulas) derives them from alphas_cumprod (1 - abar_t / abar_t-1)."""

    def __init__(self, scheduler):
        self.s = scheduler

    def coeffs(self, t):
        s = self.s
        a_t, a_prev = s.alphas_cumprod[t], s.alphas_cumprod[t - 1] if t > 0 else s.one
        c0 = (a_prev ** 0.5 * s.betas[t]) / (1 - a_t)
        cx = s.alphas[t] ** 0.5 * (1 - a_prev) / (1 - a_t)
        std = torch.clamp((1 - a_prev) / (1 - a_t) * s.betas[t], min=1e-20) ** 0.5 if t > 0 else None
        return (1 - a_t) ** 0.5, a_t ** 0.5, c0, cx, std

    def __call__(self, e, t, x, generator):
        sb, sa, c0, cx, std = self.coeffs(int(t))
        prev = c0 * ((x - sb * e) / sa).clamp(-1, 1) + cx * x
        if std is not None:
            prev = prev + std * torch.randn(e.shape, generator=generator, dtype=e.dtype)
        return prev


def _dp_sampler(policy):
    """DDPM over all steps with diffusion_policy's (diffusers 0.11's) step arithmetic."""
    sampler = FullSampler(policy.cfg.noise)
    sampler.step = _Diffusers011Step(sampler.scheduler)
    return sampler


def _formula_gap_bound(policy, shape, seed):
    """First-order bound on how far rtidp's DDPM chunk lies from the 0.11 step's for the same noise: per step the two
    formulas' coefficients differ by the float32 rounding of beta_t, moving x_t-1 by at most
    |dc0| |x0| + |dcx| |x_t| + |dsigma| |z_t| (|x0| <= 1, clipped; |x_t| bounded by the same recursion; z_t the
    sampler's own draws for `seed`), carried through the later steps with gain <= 1 (the denoiser contracts)."""
    sampler = FullSampler(policy.cfg.noise)
    ours, theirs = sampler.step, _Diffusers011Step(sampler.scheduler)
    g = torch.Generator().manual_seed(seed)
    x_max, gap = float(torch.randn(shape, generator=g).abs().max()), 0.0
    for t in sampler.scheduler.timesteps.tolist():
        _, _, c0, cx, std = ours.coeffs(t)
        _, _, c0_, cx_, std_ = theirs.coeffs(t)
        z = float(torch.randn(shape, generator=g).abs().max()) if std is not None else 0.0
        gap += float(abs(c0 - c0_)) + float(abs(cx - cx_)) * x_max + (float(abs(std - std_)) * z if z else 0.0)
        x_max = float(c0) + float(cx) * x_max + (float(std) * z if z else 0.0)
    return gap


def _predict_both(policy, g):
    """predict_action on the goldens' observations and global-generator seed: with the 0.11 step and with rtidp's."""
    outs = []
    for sampler in (_dp_sampler(policy), None):
        torch.manual_seed(int(g["chunk_seed"]))  # diffusion_policy's predict_action draws from the global generator
        outs.append(policy.predict_action(g["obs"], sampler=sampler))
    return outs


def _norm_rounding(policy, raw):
    """The action normaliser's roundings in a comparison of unnormalised chunks in normalised space: ours
    (unnormalise, normalise: 4) and the golden's (unnormalise: 2), at the magnitude of x * scale."""
    return float32_atol(raw * policy.action_normalizer.scale, 6)


def test_network_and_normalizer_match_diffusion_policy(loaded):
    v, policy, g = loaded
    with torch.no_grad():
        out = policy.model(g["eps_x"], g["eps_t"], g.get("eps_cond"))
    assert_float32_close(out, g["eps_out"], layer_depth(policy.model), what="network")
    for name in ("obs", "action"):
        norm = getattr(policy, f"{name}_normalizer")
        assert torch.equal(norm.scale, g[f"normalizer_{name}_scale"]) and torch.equal(norm.offset, g[f"normalizer_{name}_offset"])
    assert policy.cfg.data.action_start == 1  # oa_step_convention: True
    assert policy.cfg.model.obs_as_global_cond == (v == "global")


def test_full_ddpm_chunk_matches_with_the_same_noise(loaded):
    """With diffusers 0.11's step arithmetic (the goldens') rtidp's network and DDPM loop give diffusion_policy's
    chunk to float32 rounding through 100 network calls; rtidp's own step (newer diffusers: coefficients from
    alphas_cumprod, not the stored betas) adds the formula gap (~2.4e-5), bounded by _formula_gap_bound and measured
    here on the same kernels and noise."""
    v, policy, g = loaded
    seed, shape, depth = int(g["chunk_seed"]), (3, 16, policy.sample_dim), 100 * layer_depth(policy.model)
    norm = policy.action_normalizer.normalize
    cond = policy.global_cond(g["obs"])
    n_dp = _dp_sampler(policy).sample(policy.eps, cond, shape, torch.Generator().manual_seed(seed))
    assert_float32_close(n_dp[..., :2], g["nchunk"][..., :2], depth, what="chunk, 0.11 step")
    n = FullSampler(policy.cfg.noise).sample(policy.eps, cond, shape, torch.Generator().manual_seed(seed))
    bound = _formula_gap_bound(policy, shape, seed)
    assert float((n - n_dp)[..., :2].abs().max()) <= bound  # same machine, same noise: the formulas alone
    out_dp, out = _predict_both(policy, g)
    assert out["action"].shape == g["action"].shape == (3, 8, 2)
    for key in ("action_pred", "action"):
        assert_float32_close(norm(out_dp[key]), norm(g[key]), depth, extra=_norm_rounding(policy, g[key]), what=key)
        gap = float((norm(out[key]) - norm(out_dp[key])).abs().max())
        assert gap <= bound
        assert_float32_close(norm(out[key]), norm(g[key]), depth, extra=gap + _norm_rounding(policy, g[key]),
                             what=f"{key}, rtidp's step")


def test_ema_weights_are_the_default(loaded):
    v, policy, g = loaded
    raw = load_dp_checkpoint(_ckpt(v), use_ema=False)
    with torch.no_grad():  # farther from the goldens than float32 rounding (not just unequal: so is the EMA model here)
        diff = float((raw.model(g["eps_x"], g["eps_t"], g.get("eps_cond")) - g["eps_out"]).abs().max())
    assert diff > float32_atol(g["eps_out"], layer_depth(raw.model))


def test_rti_runs_and_import_round_trips(loaded, tmp_path):
    v, policy, g = loaded
    ctl = RTIController.from_policy(policy, replace(SamplerSpec.paper(), rti_steps=(2, 1, 0)), generator=torch.Generator().manual_seed(0))
    for k in range(3):
        a = ctl.select_action(g["obs"][:, -1])
    assert a.shape == (3, 2) and ctl.last_nfe == 3 and torch.isfinite(a).all()
    out = tmp_path / "imported.safetensors"
    assert main(["import", str(_ckpt(v)), "--out", str(out)]) == 0
    again = load_policy(out)
    assert again.cfg.to_dict() == policy.cfg.to_dict()
    for a_, b_ in zip(again.state_dict().values(), policy.state_dict().values()):
        assert torch.equal(a_, b_)
    assert again.info["imported_from"] == str(_ckpt(v)) and again.info["weights_from"] == "ema_model"
    assert main(["import", str(_ckpt(v)), "--out", str(out)]) == 2  # never overwrites silently


def test_eval_cli_runs_a_ckpt_directly(tmp_path):
    out = tmp_path / "r.json"
    rc = main(["eval", "--checkpoint", str(_ckpt("global")), "--sampler", "rti", "--rti-steps", "2,1,0", "--episodes", "1",
               "--max-steps", "6", "--workers", "1", "--json", str(out)])
    assert rc == 0 and out.is_file()


class _Norm:
    def __init__(self, scale, offset):
        self.scale, self.offset = scale, offset

    def normalize(self, x):
        return x * self.scale + self.offset

    def unnormalize(self, x):
        return (x - self.offset) / self.scale


class _Net(torch.nn.Module):
    """diffusion_policy's ConditionalUnet1D call signature over the loaded weights."""

    def __init__(self, unet):
        super().__init__()
        self.unet = unet

    def forward(self, sample, timestep, local_cond=None, global_cond=None):
        assert local_cond is None
        return self.unet(sample, timestep, global_cond)


class _DPPolicy:
    """The attributes of a live DiffusionUnetLowdimPolicy that the wrapper reads (values from the loaded .ckpt)."""

    def __init__(self, p):
        n = p.cfg.noise
        self.model = _Net(p.model)
        self.normalizer = {"obs": _Norm(p.obs_normalizer.scale, p.obs_normalizer.offset),
                           "action": _Norm(p.action_normalizer.scale, p.action_normalizer.offset)}
        self.noise_scheduler = DDPMScheduler(num_train_timesteps=n.num_train_timesteps, beta_start=n.beta_start,
                                             beta_end=n.beta_end, beta_schedule=n.beta_schedule,
                                             variance_type=n.variance_type, clip_sample=n.clip_sample,
                                             prediction_type=n.prediction_type)
        self.horizon, self.n_obs_steps, self.n_action_steps = 16, 2, 8
        self.action_dim, self.obs_dim = 2, 20
        self.obs_as_global_cond, self.oa_step_convention, self.pred_action_steps_only = True, True, False


def test_live_policy_wrapper_keeps_predict_action_and_reset():
    policy, g = load_dp_checkpoint(_ckpt("global")), _golden("global")
    rti = DPPolicyRTI(_DPPolicy(policy), SamplerSpec.paper())
    torch.manual_seed(int(g["chunk_seed"]))  # same global draws as diffusion_policy's predict_action
    first = rti.predict_action({"obs": g["obs"]})
    norm = policy.action_normalizer.normalize
    assert first["action"].shape == (3, 1, 2) and first["action_pred"].shape == (3, 16, 2)
    out_dp, out = _predict_both(policy, g)  # the formula gap of rtidp's step, on this machine's kernels
    gap = float((norm(out["action_pred"]) - norm(out_dp["action_pred"])).abs().max())
    assert_float32_close(norm(first["action_pred"]), norm(g["action_pred"]), 100 * layer_depth(policy.model),
                         extra=gap + _norm_rounding(policy, g["action_pred"]), what="wrapper's first chunk")
    assert rti.controller.last_nfe == 100
    second = rti.predict_action({"obs": g["obs"]})
    assert rti.controller.last_nfe == 3 and torch.isfinite(second["action"]).all()
    rti.reset(torch.tensor([False, True, False]))
    rti.predict_action({"obs": g["obs"]})
    assert rti.controller.last_nfe == pytest.approx((3 + 100 + 3) / 3)
    rti.reset()
    rti.predict_action({"obs": g["obs"]})
    assert rti.controller.last_nfe == 100
    with pytest.raises(KeyError, match="'obs'"):
        rti.predict_action({"state": g["obs"]})


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch rtidp_pwned_marker",))


def test_restricted_unpickler_refuses_code_and_runs_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    bad = tmp_path / "evil.ckpt"
    torch.save({"cfg": {"policy": {}}, "state_dicts": {}, "pickles": {"x": _Evil()}}, bad)
    with pytest.raises(UnsafePickleError, match="system"):
        load_dp_checkpoint(bad)
    assert not (tmp_path / "rtidp_pwned_marker").exists()
    assert main(["eval", "--checkpoint", str(bad), "--episodes", "1"]) == 2
    assert not (tmp_path / "rtidp_pwned_marker").exists()
    # the real checkpoint's omegaconf objects come back as inert stand-ins, converted to plain data
    payload = load_checkpoint(_ckpt("global"))
    cfg = to_plain(payload["cfg"])
    assert cfg["policy"]["noise_scheduler"]["beta_schedule"] == "squaredcos_cap_v2"
    assert type(payload["cfg"]).__module__ == "rtidp.interop.safe_pickle"


def _with_cfg(tmp_path, edit):
    payload = load_checkpoint(_ckpt("global"))
    cfg = to_plain(payload["cfg"])
    edit(cfg)
    path = tmp_path / "edited.ckpt"
    torch.save({"cfg": cfg, "state_dicts": payload["state_dicts"], "pickles": {}}, path)
    return path


@pytest.mark.parametrize("edit, message", [
    (lambda c: c["policy"].update(_target_="diffusion_policy.policy.diffusion_unet_hybrid_image_policy.DiffusionUnetHybridImagePolicy"), "image encoder"),
    (lambda c: c["policy"].update(_target_="diffusion_policy.policy.diffusion_transformer_lowdim_policy.DiffusionTransformerLowdimPolicy"), "transformer"),
    (lambda c: c["policy"].update(_target_="my_lab.policies.Custom"), "unknown policy _target_"),
    (lambda c: c["policy"].update(pred_action_steps_only=True), "pred_action_steps_only"),
    (lambda c: c["policy"]["noise_scheduler"].update(_target_="diffusers.EulerDiscreteScheduler"), "unknown noise scheduler"),
    (lambda c: c["policy"]["model"].update(down_dims=[16, 32, 128]), "does not match|shape"),
])
def test_unsupported_checkpoints_are_named(tmp_path, edit, message):
    with pytest.raises(CheckpointError, match=message):
        load_policy_any(_with_cfg(tmp_path, edit))


def test_ddim_policy_keeps_all_steps_and_tune_k_refuses_inpainting(tmp_path, capsys):
    ddim = _with_cfg(tmp_path, lambda c: c["policy"].update(
        noise_scheduler={**c["policy"]["noise_scheduler"], "_target_": "diffusers.schedulers.scheduling_ddim.DDIMScheduler"},
        num_inference_steps=16))
    assert load_dp_checkpoint(ddim).cfg.noise.num_inference_steps is None  # not a strided DDPM-16
    assert load_dp_checkpoint(_ckpt("global")).cfg.noise.num_inference_steps == 100
    assert main(["tune-k", "--checkpoint", str(_ckpt("inpaint")), "--out", str(tmp_path / "k.json")]) == 2
    assert "does not support obs-inpainting" in capsys.readouterr().err


def test_allowlisted_functions_cannot_be_modified_by_a_pickle(tmp_path):
    """BUILD on an allowlisted function only reaches a per-load wrapper, never torch's own function."""
    import pickle as pk

    import torch._utils as tu

    before = tu._rebuild_tensor_v2.__dict__.copy()
    evil = b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\n}X\x06\x00\x00\x00markedK\x01sb."
    from rtidp.interop.safe_pickle import pickle_module

    pk_mod = pickle_module("test")
    import io

    out = pk_mod.Unpickler(io.BytesIO(evil)).load()
    assert getattr(out, "marked", None) == 1 and tu._rebuild_tensor_v2.__dict__ == before
    assert not hasattr(tu._rebuild_tensor_v2, "marked")
    del pk


def test_corrupt_and_missing_ckpt(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_dp_checkpoint(tmp_path / "nope.ckpt")
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(_ckpt("global").read_bytes()[:100_000])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_dp_checkpoint(cut)
    text = tmp_path / "text.ckpt"
    text.write_text("hello\n")  # not a zip: torch falls back to its legacy unpickler
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_dp_checkpoint(text)
    assert issubclass(UnsupportedPolicyError, CheckpointError)
