"""Compiled predictions (one graph per warm step), the paper-loop timing reference, ONNX export and its runner."""

import dataclasses
import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from conftest import tiny_config, tiny_policy
from tolerances import assert_float32_close, float32_atol, layer_depth
from rtidp import RTIController
from rtidp.config import DiscreteConfig, NoiseConfig
from rtidp.deploy.compiled import CompiledWarm, cache_dir, fast_samplers
from rtidp.deploy.graph import draw_noise
from rtidp.evaluate.paper_loop import PaperRTILoop
from rtidp.sampling.factory import SamplerSpec, make_warm
from rtidp.sampling.rti import WarmStart

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def policy():
    return tiny_policy().eval()


def _inputs(policy, b, seed=0):
    g = torch.Generator().manual_seed(seed)
    cond = torch.rand(b, policy.n_obs_steps * 20, generator=g) * 2 - 1
    prev = torch.rand(b, policy.horizon, policy.sample_dim, generator=g) * 2 - 1
    return cond, prev


@pytest.mark.parametrize("spec", [
    dataclasses.replace(SamplerSpec.paper(), rti_steps=(2, 1, 0)),
    dataclasses.replace(SamplerSpec.paper(), rti_steps=(10, 5, 0), guess="renoise"),
    dataclasses.replace(SamplerSpec.paper(), rti_steps=(3, 2, 1, 0), guess="renoise", tail="extrapolate"),
])
def test_compiled_warm_step_is_bit_identical_to_the_eager_one(policy, spec):
    warm = make_warm(spec, policy.cfg.noise)
    compiled = CompiledWarm(policy, warm)
    cond, prev = _inputs(policy, 3)
    for n in (1, torch.tensor([0, 1, 4])):
        ref = warm.run(policy.eps, prev, n, cond, torch.Generator().manual_seed(5))[0]
        got = compiled.run(None, prev, n, cond, torch.Generator().manual_seed(5))[0]
        assert torch.equal(got, ref)
    assert compiled.max_abs_diff[3] == 0.0


def test_compiled_warm_step_with_rti_clip_on_a_gripper_policy():
    cfg = dataclasses.replace(tiny_config(), discrete=DiscreteConfig(dims=(1,)))
    policy = tiny_policy(cfg).eval()
    warm = make_warm(dataclasses.replace(SamplerSpec.paper(), clip_factor=10.0), policy.cfg.noise, (1,))
    cond, prev = _inputs(policy, 2)
    ref = warm.run(policy.eps, prev, 1, cond, torch.Generator().manual_seed(1))[0]
    assert torch.equal(CompiledWarm(policy, warm).run(None, prev, 1, cond, torch.Generator().manual_seed(1))[0], ref)


def test_default_controller_matches_eager_step_for_step_and_caches_its_graph(policy):
    obs = [torch.rand(2, 20, generator=torch.Generator().manual_seed(i)) * 512 for i in range(5)]
    spec = dataclasses.replace(SamplerSpec.default(), execute="one")  # a warm start on every call
    fast = RTIController.from_policy(policy, spec, generator=torch.Generator().manual_seed(0))
    slow = RTIController.from_policy(policy, spec, backend="eager", generator=torch.Generator().manual_seed(0))
    assert isinstance(fast.warm, CompiledWarm) and isinstance(slow.warm, WarmStart)
    for o in obs:
        assert torch.equal(fast.select_action(o), slow.select_action(o))
    assert torch.equal(fast.prev, slow.prev)
    cached = sorted(cache_dir().glob("warm-*.pt"))
    assert cached
    again = CompiledWarm(policy, make_warm(spec, policy.cfg.noise))
    again.compiled(2)
    assert again.build_s[2] < fast.warm.build_s[2] or again.build_s[2] < 1.0  # loaded, not traced
    for f in cached:  # a damaged cache file is traced again, not trusted
        f.write_bytes(b"not a torchscript file")
    fresh = CompiledWarm(policy, make_warm(spec, policy.cfg.noise))
    assert fresh.compiled(2) is not None and fresh.max_abs_diff[2] == 0.0


def test_uncovered_warm_starts_fall_back_to_the_python_loop_and_say_so(policy, caplog):
    fast = fast_samplers(policy, dataclasses.replace(SamplerSpec.paper(), step_kind="ddim"))
    assert isinstance(fast.warm, WarmStart) and fast.backend_used == "jit" and "DDIM warm steps" in fast.note
    fast = fast_samplers(policy, dataclasses.replace(SamplerSpec.paper(), escalate=0.1, escalate_steps=(10, 5, 0)))
    assert isinstance(fast.warm, WarmStart) and fast.backend_used == "jit"
    assert fast_samplers(policy, SamplerSpec.paper()).backend_used == "graph"
    ctl = RTIController.from_policy(tiny_policy().double(), SamplerSpec.paper())  # float64 weights: no trace, eager
    assert ctl.backend_used == "eager" and "float64" in ctl.backend_note
    with pytest.raises(ValueError, match="unknown backend"):
        fast_samplers(policy, SamplerSpec.default(), "tpu")


def test_paper_loop_reproduces_the_raw_rti_chunks(policy):
    """The timing reference does the paper's work and gets rtidp's chunks (its one unused draw aside)."""
    loop = PaperRTILoop(policy, (2, 1, 0))
    obs0 = torch.rand(2, 2, 20, generator=torch.Generator().manual_seed(0)) * 512
    obs1 = torch.rand(2, 2, 20, generator=torch.Generator().manual_seed(1)) * 512
    g = torch.Generator().manual_seed(3)
    loop.predict(obs0, g)
    first = loop.guess.clone()
    act = loop.predict(obs1, g)
    g2 = torch.Generator().manual_seed(3)
    ref_first = RTIController.from_policy(policy, SamplerSpec("ddpm"), backend="eager").full.sample(
        policy.eps, policy.global_cond(obs0), first.shape, g2)
    assert torch.equal(first, ref_first)
    torch.randn((2, policy.horizon - 1, policy.sample_dim), generator=g2)  # the paper's unused draw
    ref = WarmStart(policy.cfg.noise, (2, 1, 0))(policy.eps, ref_first, 1, policy.global_cond(obs1), g2)
    assert torch.allclose(loop.guess, ref, atol=1e-6)
    assert torch.allclose(act, policy.from_model_space(ref)[:, 1:2], atol=1e-4)


def test_export_and_onnxruntime_only_runner_reproduce_rtidp(tmp_path):
    pytest.importorskip("onnxruntime")
    from rtidp.deploy.export import export_policy

    cfg = dataclasses.replace(tiny_config(), noise=NoiseConfig(num_train_timesteps=10))
    policy = tiny_policy(cfg).eval()
    spec = dataclasses.replace(SamplerSpec.paper(), rti_steps=(3, 1, 0), guess="renoise")
    meta = export_policy(policy, tmp_path / "exp", spec)
    assert meta["warm"]["n_noise"] == 3 and meta["first"]["n_noise"] == 10  # renoise + t=3, t=1; start + 9 steps
    assert meta["n_action_steps"] == 1  # the paper's step list: one action per prediction
    B, T, A = 2, policy.horizon, policy.sample_dim
    window = torch.rand(B, 2, 20, generator=torch.Generator().manual_seed(0)) * 512
    window2 = torch.cat([window[:, 1:], torch.rand(B, 1, 20, generator=torch.Generator().manual_seed(1)) * 512], 1)
    g = torch.Generator().manual_seed(4)
    first_noise = draw_noise(meta["first"]["n_noise"], (B, T, A), g, window)
    warm_noise = draw_noise(meta["warm"]["n_noise"], (B, T, A), g, window)
    ctl = RTIController.from_policy(policy, spec, backend="eager", generator=torch.Generator().manual_seed(4))
    ref0 = ctl.full.sample(policy.eps, policy.global_cond(window), (B, T, A), torch.Generator().manual_seed(4))
    g4 = torch.Generator().manual_seed(4)
    draw_noise(meta["first"]["n_noise"], (B, T, A), g4, window)  # the stream after the first prediction's draws
    ref1 = ctl.warm(policy.eps, ref0, 1, policy.global_cond(window2), g4)
    np.savez(tmp_path / "in.npz", window=window.numpy(), window2=window2.numpy(), first_noise=first_noise.numpy(),
             warm_noise=warm_noise.numpy())
    script = textwrap.dedent(f"""
        import sys
        sys.modules["torch"] = None; sys.modules["rtidp"] = None  # importing either fails
        sys.path.insert(0, {str(tmp_path / "exp")!r})
        import numpy as np
        from runner import OnnxRTIPolicy
        d = np.load({str(tmp_path / "in.npz")!r})
        p = OnnxRTIPolicy({str(tmp_path / "exp")!r})
        c0, a0 = p.first(d["window"], d["first_noise"])
        c1, a1 = p.warm(d["window2"], c0, np.ones(2, dtype=np.int64), d["warm_noise"])
        p.reset()
        acts = [p.act(d["window"][:, 0]), p.act(d["window"][:, 1]), p.act(d["window2"][:, 1])]
        np.savez({str(tmp_path / "out.npz")!r}, c0=c0, a0=a0, c1=c1, a1=a1, acts=np.stack(acts))
    """)
    subprocess.run([sys.executable, "-c", script], check=True)
    out = np.load(tmp_path / "out.npz")
    # ONNX Runtime's kernels against torch's: float32 rounding through every network call (tests/tolerances.py);
    # the warm step starts from the runner's own first chunk, so its depth counts the first prediction's 10 calls too
    d = layer_depth(policy.model)
    assert_float32_close(out["c0"], ref0, 10 * d, what="first chunk")
    assert_float32_close(out["c1"], ref1, (10 + 3) * d, what="warm chunk")
    a_ref = policy.from_model_space(ref1)  # px, on a 0-512 range: the chunk's bound divided by the scale, + 2 roundings
    px = float32_atol(ref1, (10 + 3) * d) / float(policy.action_normalizer.scale.abs().min())
    assert_float32_close(out["a1"], a_ref, 2, extra=px, what="warm actions")
    assert out["acts"].shape == (3, B, 2) and np.isfinite(out["acts"]).all()
    assert json.loads((tmp_path / "exp" / "policy.json").read_text())["format"] == "rtidp-onnx/1"


def test_onnx_graph_warm_step_with_rti_clip_agrees_with_eager():
    """A DP with a discrete dim on onnx-graph: the exported warm step (RTI-clip inside) loads and matches eager (the
    clip's indexed assignment once exported a node without inputs, which onnxruntime refused)."""
    from rtidp.deploy.onnx_warm import OnnxWarm

    p = tiny_policy(dataclasses.replace(tiny_config(), discrete=DiscreteConfig((1,)))).eval()
    spec = SamplerSpec("rti", rti_steps=(2, 1, 0)).for_policy(p.cfg)
    fast = fast_samplers(p, spec, "onnx-graph")
    assert isinstance(fast.warm, OnnxWarm) and fast.note is None and spec.clip_factor == 10.0
    g = torch.Generator().manual_seed(0)
    prev, cond = torch.rand(3, 16, 2, generator=g) * 2 - 1, torch.rand(3, p.global_cond_dim, generator=g) * 2 - 1
    want = make_warm(spec, p.cfg.noise, (1,)).run(p.eps, prev, 2, cond, torch.Generator().manual_seed(1))[0]
    got = fast.warm.run(fast.eps, prev, 2, cond, torch.Generator().manual_seed(1))[0]
    assert float((got - want).abs().max()) <= 1e-4
