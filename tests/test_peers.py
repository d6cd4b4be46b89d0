"""The training-free peers as samplers (issue 29): Real-Time Chunking, Bidirectional Decoding, Falcon, each by its
defining property on a tiny policy; the simulated inference delay; their specs, flags and rows files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from conftest import tiny_policy

from rtidp.control.controller import RTIController
from rtidp.sampling import base
from rtidp.sampling.bid import BidirectionalDecoding, coherence
from rtidp.sampling.factory import SamplerSpec
from rtidp.sampling.falcon import Falcon
from rtidp.sampling.full import FullSampler
from rtidp.sampling.rtc import RealTimeChunking, prefix_weights
from rtidp.sampling.rti import shift_chunk

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def policy():
    torch.set_num_threads(1)
    return tiny_policy()


def _inputs(batch: int = 3, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(batch, 16, 2, generator=g) * 1.6 - 0.8, torch.rand(batch, 40, generator=g)


def test_peers_implement_the_protocols(policy):
    n = policy.cfg.noise
    for s in (RealTimeChunking(n, 5), BidirectionalDecoding(n, 5), Falcon(n, 6)):
        assert isinstance(s, base.WarmSampler)
    assert isinstance(Falcon(n, 6), base.Sampler)


def test_rtc_prefix_weights_are_the_authors_exp_schedule():
    # their docstring's linear example (start 2, end 6, total 10), then w * (e^w - 1) / (e - 1)
    lin = torch.tensor([1, 1, 4 / 5, 3 / 5, 2 / 5, 1 / 5, 0, 0, 0, 0])
    assert torch.allclose(prefix_weights(2, 6, 10), lin * torch.expm1(lin) / (math.e - 1))
    assert torch.equal(prefix_weights(0, 0, 4), torch.zeros(4))  # end 0: the prefix is ignored
    rows = prefix_weights(torch.tensor([2, 3]), torch.tensor([6, 3]), 10)  # start > end is pushed down to end
    assert torch.allclose(rows[0], prefix_weights(2, 6, 10)) and torch.equal(rows[1], (torch.arange(10) < 3).float())


def test_rtc_full_guidance_reproduces_the_frozen_prefix(policy):
    prev, cond = _inputs()
    y = shift_chunk(prev, 8)
    frozen = 1 + 2  # the observed step and the delay's two actions

    def run(guidance: float) -> torch.Tensor:
        rtc = RealTimeChunking(policy.cfg.noise, 5, guidance, delay=2, action_start=1)
        out, nfe = rtc.run(policy.eps, prev, 8, cond, torch.Generator().manual_seed(1))
        assert nfe.tolist() == [5.0] * 3
        return out

    full, none = run(math.inf), run(0.0)
    assert (full[:, :frozen] - y[:, :frozen]).abs().max() < 0.05
    assert (none[:, :frozen] - y[:, :frozen]).abs().max() > 0.3
    # no guidance is DDIM over the same steps from the same noise
    cold = FullSampler(policy.cfg.noise, "ddim", 5).sample(policy.eps, cond, tuple(prev.shape),
                                                           torch.Generator().manual_seed(1))
    assert torch.allclose(none, cold, atol=1e-5)
    # the guidance acts on the overlap only through the network: far positions move less than the frozen ones
    assert (full - none)[:, :frozen].abs().mean() > (full - none)[:, 12:].abs().mean()


def test_bid_keeps_the_sample_that_minimises_backward_coherence(policy):
    prev, cond = _inputs()
    bid = BidirectionalDecoding(policy.cfg.noise, 3, samples=6, decay=0.5, action_start=1)
    out, nfe = bid.run(policy.eps, prev, 8, cond, torch.Generator().manual_seed(2))
    assert nfe.tolist() == [18.0] * 3
    cand = bid.candidates(policy.eps, cond, tuple(prev.shape), torch.Generator().manual_seed(2))
    n = torch.full((3,), 8)
    crit = coherence(cand, shift_chunk(prev, 8), n, 1, 0.5)
    for b in range(3):
        chosen = [i for i in range(6) if torch.equal(cand[i, b], out[b])]
        assert chosen == [int(crit[:, b].argmin())] and crit[chosen[0], b] == crit[:, b].min()
    assert len({int(i) for i in crit.argmin(0)}) > 1 or crit.std() > 0  # the criterion separates the samples
    # the criterion itself: weights 0.5^i normalised over positions 1 .. T - n, Euclidean distance per step
    w = torch.tensor([0.5**i for i in range(7)])
    w = w / w.sum()
    d = (cand[0, 0, 1:8] - shift_chunk(prev, 8)[0, 1:8]).norm(dim=-1)
    assert torch.allclose(crit[0, 0], (w * d).sum())


def _cond_only_eps(x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
    """A network whose output depends on the observation alone: a shifted buffer's clean estimate is the shifted
    estimate, so an entry is consistent exactly when the observation did not change."""
    return (0.3 * torch.tanh(cond[:, :2]))[:, None, :].expand_as(x).contiguous()


def test_falcon_reuses_a_consistent_buffer_entry_and_not_an_inconsistent_one():
    from rtidp.config import NoiseConfig

    falcon = Falcon(NoiseConfig(), 6, threshold=0.05)
    cond = torch.rand(2, 40, generator=torch.Generator().manual_seed(3))
    state = falcon.sample(_cond_only_eps, cond, (2, 16, 2), torch.Generator().manual_seed(4))
    assert state.shape == (2, 16, 6)
    moved = cond.clone()
    moved[1, :2] += 3.0  # the second environment's observation changed: its buffered chunk no longer fits
    out, nfe = falcon.run(_cond_only_eps, state, 8, moved, torch.Generator().manual_seed(5))
    assert nfe.tolist() == [3.0, 7.0]  # reused: the 3 partial steps; fallback: the check + a cold DDIM-6
    g = torch.Generator().manual_seed(5)
    part, est = falcon.reentry(state, torch.tensor([8, 8]), g)
    assert torch.equal(part[:, :8], shift_chunk(state[..., 2:4], 8)[:, :8])  # the overlap: the buffered sample
    assert torch.equal(est, shift_chunk(state[..., 4:], 8))
    assert not torch.allclose(part[:, 8:], part[:, 15:].expand(-1, 8, -1))  # the new tail: fresh noise, not copies
    assert torch.allclose(out[0], falcon.denoise(_cond_only_eps, part[:1], moved[:1], falcon.j, None)[0])
    cold = falcon.sample(_cond_only_eps, moved[1:], (1, 16, 2), g)
    assert torch.allclose(out[1], cold[0])


def test_falcon_through_the_controller_keeps_its_state_and_hands_out_actions(policy):
    ctl = RTIController.from_policy(policy, SamplerSpec("falcon", 6, threshold=math.inf), 8, backend="eager", seed=0)
    obs = torch.rand(2, 20) * 512
    nfes = []
    for i in range(24):
        assert ctl.select_action(obs + i).shape == (2, 2)
        nfes += [ctl.last_nfe] if ctl.last_nfe else []
    assert nfes == [6.0, 3.0, 3.0] and ctl.prev.shape == (2, 16, 6)


def _plans(spec: SamplerSpec, n_steps: int) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """(actions executed each step, the chunk of each prediction) of a seeded tiny controller."""
    def eps(x, t, cond):
        return 0.1 * x + cond[:, :2, None].transpose(1, 2)

    from rtidp.config import NoiseConfig

    ctl = RTIController(eps, NoiseConfig(), 2, 16, 2, spec, 4, generator=torch.Generator().manual_seed(0))
    acts, chunks = [], []
    for i in range(n_steps):
        acts.append(ctl.select_action(torch.full((1, 4), float(i))))
        if bool(ctl.last_predicted.any()):
            chunks.append(ctl.last_chunk)
    return acts, chunks


def test_delay_runs_the_previous_plan_and_drops_the_new_plans_first_actions():
    acts, chunks = _plans(SamplerSpec("ddim", 2, delay=3), 12)
    plain, plain_chunks = _plans(SamplerSpec("ddim", 2), 12)
    assert all(torch.equal(a, b) for a, b in zip(chunks, plain_chunks))  # the plans themselves are the same
    c1, c2, c3 = chunks
    assert all(torch.equal(acts[i], c1[:, 1 + i]) for i in range(4))  # an episode's first plan is waited for
    assert all(torch.equal(acts[4 + i], c1[:, 5 + i]) for i in range(3))  # the delay: the old plan's next actions
    assert torch.equal(acts[7], c2[:, 4])  # then the new plan from its action after the delay
    assert torch.equal(acts[8], c2[:, 5]) and torch.equal(acts[11], c3[:, 4])
    assert not torch.equal(acts[4], plain[4])


def test_delay_is_checked_and_refused_where_it_cannot_be_simulated():
    from rtidp.config import NoiseConfig

    def eps(x, t, cond):
        return torch.zeros_like(x)

    make = lambda spec, n: RTIController(eps, NoiseConfig(), 2, 16, 2, spec, n)  # noqa: E731
    with pytest.raises(ValueError, match="delay 5 exceeds the 4 actions"):
        make(SamplerSpec("ddim", 2, delay=5), 4)
    with pytest.raises(ValueError, match="do not fit"):
        make(SamplerSpec("ddim", 2, delay=8), 12)
    with pytest.raises(ValueError, match="ensembling"):
        make(SamplerSpec("rti", delay=1, ensemble=0.1), 1)
    with pytest.raises(ValueError, match="replan"):
        make(SamplerSpec("ddim", 2, delay=1), 4).replan(torch.zeros(1, 2, 4), 1)
    with pytest.raises(ValueError, match="non-negative integer"):
        SamplerSpec("ddim", delay=-1)


def test_peer_specs_fill_their_defaults_and_refuse_others_fields():
    assert SamplerSpec("rtc").guidance == 5.0 and SamplerSpec("rtc").samples is None
    b = SamplerSpec("bid", 5)
    assert (b.samples, b.decay, b.label) == (15, 0.5, "bid-5[samples15,decay0.5]")
    assert SamplerSpec("falcon", 10, delay=2).label == "falcon-10[threshold0.1]@delay2"
    assert SamplerSpec.from_dict(b.to_dict()) == b
    for kind, field in (("rti", "guidance"), ("rtc", "samples"), ("ddim", "threshold"), ("bid", "partial")):
        with pytest.raises(ValueError, match=f"{field} \\("):
            SamplerSpec(kind, **{field: 1})
    from rtidp.config import NoiseConfig

    with pytest.raises(ValueError, match="at least 2 DDIM steps"):
        Falcon(NoiseConfig(), 1)


def test_cli_flags_build_peer_specs():
    from rtidp.cli import build_parser
    from rtidp.cli.args import sampler_spec

    p = build_parser()
    spec, _ = sampler_spec(p.parse_args(["eval", "--sampler", "rtc", "--num-inference-steps", "5", "--delay", "2",
                                         "--guidance", "inf"]))
    assert (spec.kind, spec.num_inference_steps, spec.delay, spec.guidance) == ("rtc", 5, 2, math.inf)
    spec, _ = sampler_spec(p.parse_args(["eval", "--sampler", "rti", "--delay", "1"]))
    assert spec.delay == 1 and spec.rti_steps == (30, 15, 7, 3, 0)
    with pytest.raises(ValueError, match="samples \\(bid\\)"):
        sampler_spec(p.parse_args(["eval", "--sampler", "falcon", "--samples", "4"]))


@pytest.mark.parametrize("name, delays", [("pusht_peers.json", {0, 2}), ("can_peers.json", {0, 1, 2, 4})])
def test_peer_rows_files_hold_the_issues_rows(name, delays):
    from rtidp.evaluate.compare import load_rows

    rows = load_rows(ROOT / "configs" / "compare" / name)
    kinds = {r.spec.kind for r in rows}
    assert {"ddpm", "ddim", "rti", "rtc", "bid", "falcon"} <= kinds
    ddim = [r for r in rows if r.spec.kind == "ddim" and not r.spec.delay]
    assert [(r.spec.num_inference_steps, r.n_action_steps) for r in ddim] == [(5, 8)]  # the cold control
    assert {r.spec.delay or 0 for r in rows} == delays  # Push-T: the delays run (scripts/peers_study.sh)
    assert json.loads((ROOT / "configs" / "compare" / name).read_text())  # plain JSON


class _Hold:
    """A stand-in controller that keeps the agent where it is (its target is its own position)."""

    generator = None
    last_predicted = None

    def reset(self) -> None:
        pass

    def select_action(self, obs: torch.Tensor) -> torch.Tensor:
        return obs[:, -2:].clone()


def test_a_disturbance_pushes_the_block_by_its_stated_size_the_same_in_every_run():
    import numpy as np

    from rtidp.envs.disturb import Disturbance
    from rtidp.envs.pusht import PushTKeypointsEnv

    d = Disturbance(0.5, shift=40.0, turn=0.5)
    moved = []
    for _ in range(2):
        env = PushTKeypointsEnv()
        env.reset(seed=100000)
        block = env.sim.block
        before, angle = np.array(block.local_to_world(block.center_of_gravity)), block.angle
        obs = d.apply(env, d.rng(100000))
        after = np.array(block.local_to_world(block.center_of_gravity))
        assert np.isclose(np.linalg.norm(after - before), 40.0) and np.isclose(abs(env.sim.block.angle - angle), 0.5)
        assert np.allclose(obs[-2:], env.sim.agent.position)  # the observation is the displaced state's
        moved.append(after)
        env.close()
    assert np.allclose(*moved)
    with pytest.raises(ValueError, match="coverage must be in"):
        Disturbance(0.95)


def test_rollouts_push_once_when_coverage_first_passes_the_level_and_record_it():
    from rtidp.envs.disturb import Disturbance
    from rtidp.evaluate.metrics import disturbance
    from rtidp.evaluate.rollout import EvalConfig, run_group

    cfg = EvalConfig(checkpoint="unused.safetensors", max_steps=6, disturb=Disturbance(0.5, 40.0, 0.5))
    group = run_group(tiny_policy(), _Hold(), [8, 0], cfg, latency_warmed_up=True)  # seed 8 starts at coverage 0.56
    first, other = group.episodes
    assert (first.disturbed_at, first.recovered_in, first.steps) == (1, None, 6)  # a held agent does not recover
    assert other.disturbed_at is None and other.recovered_in is None
    stats = disturbance(cfg, group.episodes)
    assert (stats["n_disturbed"], stats["success_after"], stats["recover_steps_median"]) == (1, 0.0, None)
    plain = run_group(tiny_policy(), _Hold(), [8], EvalConfig(checkpoint="unused.safetensors", max_steps=6), True)
    assert plain.episodes[0].disturbed_at is None


def test_compare_table_gains_the_push_column_only_with_a_disturbance():
    from rtidp.cli import build_parser
    from rtidp.cli.args import disturbance
    from rtidp.evaluate.compare import format_markdown

    def result(push):
        score = {"n_action_steps": 8, "score_mean": 0.9, "score_std": 0.1, "success_rate": 0.5, "nfe_per_prediction": 5.0,
                 "nfe_histogram": {"5": 10}, "disturbance": push}
        return {"name": "x", "checkpoint": "p", "score": score, "speedup_vs_dp": None,
                "latency": {"nfe": 5.0, "pred_ms_median": 10.0, "pred_ms_p90": 12.0}}

    push = {"coverage": 0.5, "shift": 40.0, "turn": 0.5, "n_disturbed": 12, "success_after": 0.5,
            "recover_steps_median": 87.0, "recover_steps_p90": 120.0}
    assert "steps to recover" not in format_markdown([result(None)])
    assert "steps to recover" in format_markdown([result(push)]) and "| 12 pushed: 0.50, 87 |" in format_markdown([result(push)])
    args = build_parser().parse_args(["compare", "--disturb", "--disturb-shift", "20"])
    assert (disturbance(args).shift, disturbance(args).coverage) == (20.0, 0.5)
    assert disturbance(build_parser().parse_args(["compare"])) is None


def test_a_steps_file_may_hold_a_delay(tmp_path):
    from rtidp.sampling.specfile import load_spec, save_spec

    path = tmp_path / "steps.json"
    save_spec(path, SamplerSpec("rti", rti_steps=(2, 1, 0), delay=2), 4)
    assert load_spec(path) == (SamplerSpec("rti", rti_steps=(2, 1, 0), delay=2), 4)
    save_spec(path, SamplerSpec("rti", rti_steps=(2, 1, 0)), 4)
    assert "delay" not in json.loads(path.read_text())["sampler"]  # files without one are written as before
