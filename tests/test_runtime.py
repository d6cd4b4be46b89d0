from dataclasses import replace
import importlib.util
import sys

import pytest
import torch

from conftest import tiny_config, tiny_policy
from tolerances import assert_float32_close, layer_depth
from rtidp.config import PolicyConfig
from rtidp.evaluate.bench import COLUMNS, bench, format_bench
from rtidp.model.policy import DiffusionPolicy
from rtidp.model.runtime import BackendMismatch, TracedEps, make_eps, max_abs_diff
from rtidp.sampling.factory import SamplerSpec
from rtidp.sampling.full import FullSampler

HAVE_ORT = importlib.util.find_spec("onnxruntime") is not None
FAST = ("jit", "jit-opt", pytest.param("onnx", marks=pytest.mark.skipif(not HAVE_ORT, reason="onnxruntime missing")))
SAME_KERNELS = ("jit",)
"""Backends that run eager's own ATen kernels in eager's order (trace + freeze): bit-identical to eager. jit-opt
(oneDNN's prepacked convolutions) and onnx (ONNX Runtime's kernels) round differently: within float32 rounding of
the network's layers (tests/tolerances.py)."""


def _assert_as_eager(out, ref, backend, policy, n_calls=1, what=""):
    if backend in SAME_KERNELS:
        assert torch.equal(out, ref), f"{what}: {backend} differs from eager by {(out - ref).abs().max().item():.3g}"
    else:
        assert_float32_close(out, ref, n_calls * layer_depth(policy.model), what=f"{backend} {what}")


pytestmark = pytest.mark.usefixtures("one_thread")


def _policy(cfg: PolicyConfig) -> DiffusionPolicy:
    return tiny_policy(cfg).eval()


@pytest.fixture(scope="module")
def tiny():
    return _policy(tiny_config())


@pytest.fixture(scope="module")
def real_shape():
    """The default network ([64, 128, 256]), random weights."""
    return _policy(PolicyConfig())


@pytest.mark.parametrize("backend", FAST)
@pytest.mark.parametrize("which", ["tiny", "real_shape"])
def test_backend_matches_eager_at_any_batch(backend, which, request):
    policy = request.getfixturevalue(which)
    fn = make_eps(policy, backend, batch_sizes=(1, 4))
    g, k = torch.Generator().manual_seed(3), policy.cfg.noise.num_train_timesteps
    with torch.inference_mode():  # the inputs of rtidp.model.runtime.max_abs_diff, compared case by case
        for b in (1, 2, 7):
            x = torch.randn((b, policy.horizon, policy.sample_dim), generator=g)
            cond = torch.rand((b, policy.global_cond_dim), generator=g) * 2 - 1
            for t in (torch.tensor(k - 1), torch.randint(0, k, (b,), generator=g)):
                _assert_as_eager(fn(x, t, cond), policy.eps(x, t, cond), backend, policy, what=f"batch {b}")


@pytest.mark.parametrize("backend", FAST)
def test_timestep_forms_and_shapes_as_eager(tiny, backend):
    fn = make_eps(tiny, backend)
    x, cond = torch.randn(3, 32, 2), torch.rand(3, 40)  # another horizon than traced with
    for t in (7, torch.tensor(7), torch.tensor([7]), torch.tensor([1, 50, 99]), torch.tensor(7.5)):
        out = fn(x, t, cond)
        assert out.shape == (3, 32, 2) and out.dtype == torch.float32
        _assert_as_eager(out, tiny.eps(x, t, cond), backend, tiny, what=f"t={t}")
    with pytest.raises(RuntimeError):
        fn(x, torch.tensor([1, 2]), cond)


@pytest.mark.parametrize("backend", FAST)
def test_ddim_sample_matches_eager(tiny, backend):
    fn = make_eps(tiny, backend, batch_sizes=(2,))
    cond = tiny.global_cond(torch.rand(2, 2, 20) * 512)
    sampler = FullSampler(tiny.cfg.noise, "ddim", 3)

    def run(eps):
        return sampler.sample(eps, cond, (2, 16, 2), torch.Generator().manual_seed(1))

    _assert_as_eager(run(fn), run(tiny.eps), backend, tiny, n_calls=3, what="DDIM-3 chunk")


def test_policy_predicts_through_backend(tiny):
    fn = make_eps(tiny, "jit")
    obs = torch.rand(2, 2, 20) * 512
    sampler = FullSampler(tiny.cfg.noise, "ddim", 3)
    ref = tiny.predict_action(obs, sampler, generator=torch.Generator().manual_seed(0))
    out = tiny.predict_action(obs, sampler, generator=torch.Generator().manual_seed(0), eps=fn)
    assert torch.equal(out["action"], ref["action"])


def test_per_shape_traces_when_batch_does_not_generalise(tiny):
    fn = TracedEps(tiny.model, False, (torch.zeros(1, 16, 2), torch.zeros(1), torch.zeros(1, 40)))
    fn.dynamic = False
    assert max_abs_diff(fn, tiny, (1, 3, 5)) == 0.0
    assert len(fn.traces) == 3


def test_mismatch_and_missing_onnxruntime_are_clear(tiny, monkeypatch):
    with pytest.raises(BackendMismatch, match="'jit'.*max abs"):
        make_eps(tiny, "jit", atol=-1.0)
    with pytest.raises(ValueError, match="unknown backend"):
        make_eps(tiny, "tensorrt")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(ImportError, match="rtidp\\[fast\\]"):
        make_eps(tiny, "onnx")


def test_bench_rows(tiny):
    specs = [SamplerSpec("ddim", 4), replace(SamplerSpec.paper(), rti_steps=(2, 1, 0), num_inference_steps=5)]
    rows = bench(tiny, specs, batches=(1, 2), backend="jit", n_calls=5, warmup=1)
    assert [(r["sampler"], r["batch"]) for r in rows] == [(s.label, b) for b in (1, 2) for s in specs]
    for r in rows:
        assert set(COLUMNS) <= set(r) and r["backend"] == "jit"
        assert r["pred_ms_median"] > 0 and r["forward_ms_median"] > 0 and r["overhead"] > 0
    assert [r["nfe"] for r in rows] == [4.0, 3.0, 4.0, 3.0]
    assert rows[0]["speedup_vs_first_spec"] == 1.0
    table = format_bench(rows)
    assert table.count("\n") == len(rows) + 1 and "rti[2,1,0]-raw" in table


def test_resized_policy_keeps_everything_but_the_widths(tiny, tmp_path):
    from rtidp.cli import main
    from rtidp.evaluate.bench import resized_policy

    big = resized_policy(tiny, (32, 64))
    assert big.cfg.model.down_dims == (32, 64) and big.cfg.data == tiny.cfg.data and big.cfg.noise == tiny.cfg.noise
    assert torch.equal(big.obs_normalizer.scale, tiny.obs_normalizer.scale)
    assert sum(p.numel() for p in big.model.parameters()) > sum(p.numel() for p in tiny.model.parameters())
    out = tmp_path / "b.json"
    assert main(["bench", "--down-dims", "16,32", "--batches", "1", "--calls", "1", "--warmup", "0", "--out", str(out)]) == 0
    import json

    rows = json.loads(out.read_text())["rows"]
    assert rows[0]["down_dims"] == [16, 32] and rows[0]["random_weights"] is True and rows[0]["parameters"] > 0
