"""The warm-start levers beyond the paper's: extrapolated tail, adaptive RTI, temporal ensembling."""

from dataclasses import replace
import math

import pytest
import torch

from conftest import tiny_policy
from rtidp import RTIController
from rtidp.config import NoiseConfig
from rtidp.evaluate.compare import Row, row_from_json, row_to_json
from rtidp.sampling.factory import SamplerSpec, make_warm
from rtidp.sampling.rti import WarmStart, shift_chunk

pytestmark = pytest.mark.usefixtures("one_thread")


def _chunk(b=3, t=6, a=2, seed=0):
    return torch.rand(b, t, a, generator=torch.Generator().manual_seed(seed)) - 0.5


def test_extrapolated_tail_continues_the_last_velocity_and_is_clamped():
    c = _chunk()
    out = shift_chunk(c, 2, "extrapolate")
    v = c[:, -1] - c[:, -2]
    assert torch.equal(out[:, :4], c[:, 2:])
    assert torch.allclose(out[:, 4], (c[:, -1] + v).clamp(-1, 1)) and torch.allclose(out[:, 5], (c[:, -1] + 2 * v).clamp(-1, 1))
    steep = torch.zeros(1, 4, 1)
    steep[0, -1] = 0.9
    assert shift_chunk(steep, 3, "extrapolate")[0, -1, 0] == 1.0  # 0.9 + 3 * 0.9, clamped
    assert torch.equal(shift_chunk(c, 2), shift_chunk(c, 2, "repeat"))
    # per-environment counts give each row what its own count gives
    n = torch.tensor([0, 1, 3])
    per = shift_chunk(c, n, "extrapolate")
    for i, k in enumerate(n.tolist()):
        assert torch.allclose(per[i], shift_chunk(c[i : i + 1], k, "extrapolate")[0])
    with pytest.raises(ValueError, match="tail must be one of"):
        shift_chunk(c, 1, "mirror")


def _eps(x, t, cond):  # row-independent and deterministic, so a subset batch gives the same rows
    return 0.3 * x + cond[:, None, :2] * 0.01 * (1 + t.float() / 10)


def test_adaptive_rti_escalates_only_where_the_plan_moves():
    noise = NoiseConfig()
    prev, cond = _chunk(4, 8, 2, 1), torch.randn(4, 4, generator=torch.Generator().manual_seed(2))
    plain = WarmStart(noise, (4, 2, 0), step_kind="ddim")
    ref = plain(_eps, prev, 1, cond)
    never = WarmStart(noise, (4, 2, 0), step_kind="ddim", escalate=math.inf, escalate_steps=(20, 10, 0))
    out, nfe = never.run(_eps, prev, 1, cond)
    assert torch.equal(out, ref) and nfe.tolist() == [3.0] * 4
    always = WarmStart(noise, (4, 2, 0), step_kind="ddim", escalate=0.0, escalate_steps=(20, 10, 0))
    out, nfe = always.run(_eps, prev, 1, cond, torch.Generator().manual_seed(3))
    assert nfe.tolist() == [4.0] * 4  # the first warm evaluation, then the 3 of the longer list
    fb = always.fallback
    assert fb.guess_mode == "renoise" and fb.steps == [20, 10, 0]
    want = fb.denoise(_eps, fb.noised(always.base(prev, 1), torch.Generator().manual_seed(3)), cond)
    assert torch.allclose(out, want)
    # a threshold between the environments' plan changes: only those above it escalate, the rest are unchanged
    x = plain.noised(plain.base(prev, 1))
    t0 = plain.scheduler.timesteps[0]
    change = plain.plan_change(x, _eps(x, t0, cond), t0, plain.base(prev, 1))
    thr = float(change.sort().values[1:3].mean())
    mid = WarmStart(noise, (4, 2, 0), step_kind="ddim", escalate=thr, escalate_steps=(20, 10, 0))
    out, nfe = mid.run(_eps, prev, 1, cond)
    up = change > thr
    assert int(up.sum()) == 2 and nfe.tolist() == [4.0 if u else 3.0 for u in up.tolist()]
    assert torch.allclose(out[~up], ref[~up], atol=1e-7) and not torch.allclose(out[up], ref[up])


def test_adaptive_settings_are_validated():
    with pytest.raises(ValueError, match="needs both"):
        WarmStart(NoiseConfig(), (2, 1, 0), escalate=0.1)
    with pytest.raises(ValueError, match="start above"):
        WarmStart(NoiseConfig(), (2, 1, 0), escalate=0.1, escalate_steps=(2, 0))
    with pytest.raises(ValueError, match="needs both"):
        replace(SamplerSpec.paper(), escalate_steps=(10, 5, 0))
    with pytest.raises(ValueError, match="only apply to the rti sampler"):
        SamplerSpec("ddpm", ensemble=0.5)
    with pytest.raises(ValueError, match="non-negative"):
        replace(SamplerSpec.paper(), ensemble=-1.0)


def test_levers_round_trip_through_rows_files_and_reach_the_warm_start():
    spec = replace(SamplerSpec.paper(), guess="renoise", tail="extrapolate", escalate=0.03, escalate_steps=(10, 5, 0), ensemble=0.5)
    row = Row("adaptive", spec, 1)
    back = row_from_json(row_to_json(row), "test")
    assert back == row and back.spec.escalate_steps == (10, 5, 0)
    warm = make_warm(spec, NoiseConfig())
    assert warm.tail == "extrapolate" and warm.escalate == 0.03 and warm.fallback.steps == [10, 5, 0]
    assert "extrapolate" in spec.label and "ens0.5" in spec.label and "up>0.03" in spec.label


class _Chunks:
    """A stand-in full sampler whose k-th chunk holds 100 k + step index in every channel."""

    nfe = 1

    def __init__(self):
        self.k = 0

    def sample(self, eps, cond, shape, g):
        self.k += 1
        return (100.0 * self.k + torch.arange(shape[1], dtype=torch.float32))[None, :, None].expand(shape).clone()


def test_temporal_ensembling_averages_what_each_chunk_planned_for_this_step():
    decay = 0.5
    every = replace(SamplerSpec.paper(), refresh=1, ensemble=decay)  # refresh 1: every prediction a full denoise
    ctl = RTIController(_eps, NoiseConfig(), n_obs_steps=2, horizon=6, action_dim=2, spec=every)
    ctl.full = _Chunks()
    obs = torch.zeros(2, 3)
    got = [ctl.select_action(obs)[0, 0].item() for _ in range(4)]
    # at call c (1-based), the chunk of call c - j planned this step at its index action_start + j = 1 + j
    for c, g in enumerate(got, start=1):
        w = [math.exp(-decay * j) for j in range(c)]
        want = sum(wj * (100 * (c - j) + 1 + j) for j, wj in enumerate(w)) / sum(w)
        assert g == pytest.approx(want, rel=1e-6)
    ctl.reset(torch.tensor([True, False]))  # env 0 forgets its plans, env 1 keeps them
    a = ctl.select_action(obs)
    assert a[0, 0].item() == pytest.approx(100 * 5 + 1)
    assert a[1, 0].item() != pytest.approx(100 * 5 + 1)
    with pytest.raises(ValueError, match="one action per prediction"):
        RTIController(_eps, NoiseConfig(), 2, 6, 2, every, n_action_steps=2)


def test_ensembled_discrete_dims_take_the_weighted_majority():
    policy = tiny_policy().eval()
    ctl = RTIController.from_policy(policy, replace(SamplerSpec.paper(), ensemble=0.0))
    ctl.discrete_dims = (1,)
    acts = [ctl.select_action(torch.rand(2, 20) * 512) for _ in range(3)]
    assert all(set(a[:, 1].abs().tolist()) == {1.0} for a in acts)


def test_refresh_runs_a_full_denoise_every_nth_prediction():
    ctl = RTIController(_eps, NoiseConfig(num_train_timesteps=10), 2, 6, 2, replace(SamplerSpec.paper(), refresh=3))
    nfes = []
    for _ in range(7):
        ctl.select_action(torch.zeros(2, 3))
        nfes.append(ctl.last_nfe)
    assert nfes == [10, 3, 3, 10, 3, 3, 10]
    ctl.reset(torch.tensor([False, True]))
    ctl.select_action(torch.zeros(2, 3))
    assert ctl.last_nfe_each.tolist() == [3.0, 10.0]  # env 1 restarted its episode, env 0 goes on


def test_steps_file_carries_the_method_and_the_cli_uses_it(tmp_path):
    import json

    from rtidp.cli import build_parser, sampler_spec
    from rtidp.sampling.specfile import StepsFileError, load_method

    f = tmp_path / "steps.json"
    f.write_text(json.dumps({"rti_steps": [4, 2, 0], "num_train_timesteps": 100, "n_action_steps": 2,
                             "sampler": {"guess": "renoise", "ensemble": 0.5, "escalate": 0.03, "escalate_steps": [10, 5, 0]}}))
    args = build_parser().parse_args(["eval", "--sampler", "rti", "--rti-steps-file", str(f), "--ensemble", "0.2"])
    spec, n = sampler_spec(args)
    assert spec.rti_steps == (4, 2, 0) and spec.guess == "renoise" and spec.escalate_steps == (10, 5, 0)
    assert spec.ensemble == 0.2  # the command line wins over the file
    assert n == 2
    old = tmp_path / "old.json"  # made before methods were stored: the paper's raw guess, one action
    old.write_text(json.dumps({"rti_steps": [2, 1, 0]}))
    assert load_method(old) == {"guess": "raw", "execute": "one"}
    spec, _ = sampler_spec(build_parser().parse_args(["eval", "--sampler", "rti", "--rti-steps-file", str(old)]))
    assert spec == SamplerSpec.paper()
    # nothing said: the default preset; a step list changes only the steps; the paper's RTI is a preset
    assert sampler_spec(build_parser().parse_args(["eval", "--sampler", "rti"]))[0] == SamplerSpec.default()
    steps = sampler_spec(build_parser().parse_args(["eval", "--sampler", "rti", "--rti-steps", "2,1,0"]))[0]
    assert steps == replace(SamplerSpec.default(), rti_steps=(2, 1, 0))
    assert sampler_spec(build_parser().parse_args(["eval", "--sampler", "rti", "--preset", "paper"]))[0] == SamplerSpec.paper()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"rti_steps": [2, 1, 0], "sampler": {"temperature": 2}}))
    with pytest.raises(StepsFileError, match="may hold only"):
        load_method(bad)
