"""Step-list search (rtidp.evaluate.search): the bisection with a fake evaluator, the cache, and `rtidp search-steps`."""

from __future__ import annotations

import dataclasses
import json

import pytest

from rtidp.evaluate.cache import EvalCache, eval_key
from rtidp.evaluate.results import EvalSummary
from rtidp.evaluate.rollout import EvalConfig
from rtidp.evaluate.search import (DEFAULT_CANDIDATES, SearchSettings, cached_candidates, format_search,
                                   parse_candidates, save_search, search_steps)
from rtidp.sampling.factory import SamplerSpec
from rtidp.sampling.specfile import load_spec, load_steps

LISTS = ((0,), (1, 0), (2, 1, 0), (4, 3, 2, 1, 0), (6, 5, 4, 3, 2, 1, 0))


def summary(success: float, nfe: float, steps: int = 40, n_action_steps: int | None = None) -> EvalSummary:
    """An EvalSummary with just the figures the search reads."""
    required = {f.name: None for f in dataclasses.fields(EvalSummary)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
    return EvalSummary(**{**required, "success_rate": success, "nfe_per_prediction": nfe, "n_action_steps": n_action_steps,
                          "episodes": [{"steps": steps}], "eval_wall_time_s": 1.0})


class FakeEvaluator:
    """Success by sampler: DP's fixed, RTI's looked up by step list; records every call."""

    def __init__(self, rti: dict[tuple[int, ...], float], dp: float = 0.9) -> None:
        self.rti, self.dp, self.calls = rti, dp, []

    def __call__(self, cfg: EvalConfig) -> EvalSummary:
        self.calls.append(cfg)
        if cfg.sampler.kind == "ddpm":
            assert cfg.n_action_steps is None  # the policy's own chunk, as evaluate resolves it (8 here)
            return summary(self.dp, 100.0, n_action_steps=8)
        steps = tuple(cfg.sampler.rti_steps)
        return summary(self.rti[steps], float(len(steps)), n_action_steps=cfg.n_action_steps or 8)

    def rti_calls(self) -> list[tuple[int, ...]]:
        return [tuple(c.sampler.rti_steps) for c in self.calls if c.sampler.kind == "rti"]


@pytest.fixture
def ckpt(tmp_path):
    path = tmp_path / "policy.safetensors"
    path.write_bytes(b"weights")  # the search only digests it; the fake evaluator never loads it
    return str(path)


def settings(ckpt: str, cache=None, **kw) -> SearchSettings:
    return SearchSettings(ckpt, kw.pop("candidates", LISTS[::-1]), episodes=10, seed_start=7, workers=1, cache=cache, **kw)


def test_picks_the_smallest_list_that_meets_the_target(ckpt):
    fake = FakeEvaluator({(0,): 0.2, (1, 0): 0.5, (2, 1, 0): 0.86, LISTS[3]: 0.9, LISTS[4]: 0.95})
    res = search_steps(settings(ckpt), fake)
    assert res.met and res.chosen == (2, 1, 0) and res.target == pytest.approx(0.85)
    # bisection over the 5 lists sorted by NFE: [2,1,0] meets -> [0] fails -> [1,0] fails
    assert fake.rti_calls() == [(2, 1, 0), (0,), (1, 0)]
    assert [(e.steps, e.success, e.nfe) for e in res.evaluated] == [((0,), 0.2, 1.0), ((1, 0), 0.5, 2.0),
                                                                     ((2, 1, 0), 0.86, 3.0)]
    assert res.dp.success == 0.9 and res.dp.sampler.kind == "ddpm" and res.dp.n_action_steps == 8
    assert res.candidates == LISTS
    assert "**yes**" in format_search(res)


def test_stops_going_down_once_a_list_fails(ckpt):
    """A failing list sends the search up for good: the shorter lists that would meet are never tried."""
    fake = FakeEvaluator({(0,): 1.0, (1, 0): 1.0, (2, 1, 0): 0.0, LISTS[3]: 0.9, LISTS[4]: 0.9})
    res = search_steps(settings(ckpt), fake)
    assert fake.rti_calls() == [(2, 1, 0), LISTS[3]]
    assert res.met and res.chosen == LISTS[3]


def test_not_met_keeps_the_best_list_tried(ckpt):
    fake = FakeEvaluator({(0,): 0.1, (1, 0): 0.3, (2, 1, 0): 0.2, LISTS[3]: 0.3, LISTS[4]: 0.3}, dp=1.0)
    res = search_steps(settings(ckpt), fake)
    assert not res.met
    assert fake.rti_calls() == [(2, 1, 0), LISTS[3], LISTS[4]]
    assert res.chosen == LISTS[3]  # best success 0.3, tie with [6..0] broken towards fewer steps
    assert "No candidate reached the target" in format_search(res)


def test_resumes_from_the_cache_without_re_evaluating(ckpt, tmp_path):
    store = tmp_path / "cache" / "lift.jsonl"
    rates = {(0,): 0.2, (1, 0): 0.5, (2, 1, 0): 0.86, LISTS[3]: 0.9, LISTS[4]: 0.95}

    class Interrupted(Exception):
        pass

    class Interrupting(FakeEvaluator):
        def __call__(self, cfg):
            if len(self.rti_calls()) == 2:
                raise Interrupted
            return super().__call__(cfg)

    first = Interrupting(rates)
    with pytest.raises(Interrupted):
        search_steps(settings(ckpt, store), first)
    assert first.rti_calls() == [(2, 1, 0), (0,)]  # cut off at the third candidate; the first two are recorded
    second = FakeEvaluator(rates)
    res = search_steps(settings(ckpt, store), second)
    assert [c.sampler.kind for c in second.calls] == ["rti"] and second.rti_calls() == [(1, 0)]  # DP cached too
    assert res.chosen == (2, 1, 0) and [e.from_cache for e in res.evaluated] == [True, False, True]
    assert res.dp.from_cache
    third = FakeEvaluator({})  # would fail on any call
    again = search_steps(settings(ckpt, store), third)
    assert third.calls == [] and again.chosen == res.chosen and all(e.from_cache for e in again.evaluated)
    assert [e.steps for e in cached_candidates(settings(ckpt, store))] == [(0,), (1, 0), (2, 1, 0)]
    # the key is eval_key's (scripts/robomimic_compare.py's too): the spec searched and the action count asked for
    key = eval_key(ckpt, dataclasses.replace(SamplerSpec.default(), rti_steps=(2, 1, 0)).to_dict(), None, 10, 7, None)
    assert EvalCache(store).get(key)["success_rate"] == 0.86
    # another checkpoint content, another key: nothing is reused
    (tmp_path / "policy.safetensors").write_bytes(b"other weights")
    fourth = FakeEvaluator(rates)
    search_steps(settings(ckpt, store), fourth)
    assert len(fourth.calls) == 4


def test_clip_factor_and_actions_reach_the_evaluator(ckpt):
    fake = FakeEvaluator({s: 1.0 for s in LISTS})
    res = search_steps(settings(ckpt, clip_factor=10.0, n_action_steps=2, max_steps=30), fake)
    rti = [c for c in fake.calls if c.sampler.kind == "rti"]
    assert all(c.sampler.clip_factor == 10.0 and c.n_action_steps == 2 and c.max_steps == 30 for c in rti)
    assert all(c.n_episodes == 10 and c.seed_start == 7 for c in fake.calls)
    assert res.chosen == (0,)


def test_settings_and_candidates_validate(ckpt):
    assert parse_candidates("0;1,0; 2,1,0;") == ((0,), (1, 0), (2, 1, 0))
    assert DEFAULT_CANDIDATES[3] == (4, 3, 2, 1, 0) and len(DEFAULT_CANDIDATES) == 9
    with pytest.raises(ValueError, match="strictly descending"):
        parse_candidates("0;0,1")
    with pytest.raises(ValueError, match="not a comma-separated list"):
        parse_candidates("2,x,0")
    with pytest.raises(ValueError, match="no candidate"):
        parse_candidates(" ; ")
    with pytest.raises(ValueError, match="end at 0"):
        SearchSettings(ckpt, ((2, 1),))
    with pytest.raises(ValueError, match="tolerance"):
        SearchSettings(ckpt, tolerance=-0.1)
    with pytest.raises(ValueError, match="--episodes"):
        SearchSettings(ckpt, episodes=0)
    with pytest.raises(ValueError, match="--clip-factor"):
        SearchSettings(ckpt, clip_factor=0.0)
    # ties in NFE are ordered by the lists, duplicates dropped
    assert SearchSettings(ckpt, ((3, 1, 0), (2, 1, 0), (0,), (2, 1, 0))).ordered() == ((0,), (2, 1, 0), (3, 1, 0))


def test_saved_result_is_a_steps_file(ckpt, tmp_path):
    res = search_steps(settings(ckpt), FakeEvaluator({s: 0.9 for s in LISTS}))
    out = tmp_path / "steps.json"
    save_search(res, out, num_train_timesteps=100)
    assert load_steps(out) == list(res.chosen)
    assert load_spec(out) == (dataclasses.replace(SamplerSpec.default(), rti_steps=res.chosen), 8)  # only the steps searched
    data = json.loads(out.read_text())
    assert data["num_train_timesteps"] == 100 and data["met"] is True and len(data["evaluated"]) == 2


def test_cli_search_steps_end_to_end(tmp_path, capsys, one_thread):
    """A tiny random Push-T policy, one short episode per evaluation; the output is an `rtidp eval` steps file."""
    from conftest import tiny_policy
    from rtidp.cli import build_parser, main, sampler_spec
    from rtidp.model.checkpoint import save_policy

    ckpt = tmp_path / "tiny.safetensors"
    save_policy(ckpt, tiny_policy())
    out, cache = tmp_path / "steps.json", tmp_path / "cache.jsonl"
    argv = ["search-steps", "--checkpoint", str(ckpt), "--candidates", "0;1,0", "--episodes", "1", "--max-steps", "3",
            "--workers", "1", "--threads", "1", "--tolerance", "1", "--cache", str(cache), "--out", str(out)]
    assert main(argv) == 0
    assert load_steps(out) == [0]  # tolerance 1: every list meets, the smallest wins
    data = json.loads(out.read_text())
    assert data["clip_factor"] is None and data["dp"]["n_action_steps"] == 8 and data["n_action_steps"] == 8
    assert len(cache.read_text().splitlines()) == 2  # DP and [0]
    assert main(argv) == 0  # all from the cache now
    assert "(cached)" in capsys.readouterr().out
    eval_args = build_parser().parse_args(["eval", "--checkpoint", str(ckpt), "--sampler", "rti", "--rti-steps-file", str(out)])
    assert sampler_spec(eval_args) == (dataclasses.replace(SamplerSpec.default(), rti_steps=(0,)), 8)  # what eval runs


def test_cli_search_steps_checks_arguments_first(tmp_path, capsys):
    from conftest import tiny_policy
    from rtidp.cli import main
    from rtidp.model.checkpoint import save_policy

    ckpt = tmp_path / "tiny.safetensors"
    save_policy(ckpt, tiny_policy())
    base = ["search-steps", "--checkpoint", str(ckpt), "--out", str(tmp_path / "o.json"), "--no-cache"]
    assert main(base + ["--candidates", "200,0"]) == 2
    assert "100 train steps" in capsys.readouterr().err
    assert main(base + ["--episodes", "0"]) == 2
    assert "--episodes" in capsys.readouterr().err
    assert main(["search-steps", "--checkpoint", str(tmp_path / "none.safetensors")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(base + ["--candidates", "2,x"])
    assert "not a comma-separated list" in capsys.readouterr().err
    assert not (tmp_path / "o.json").exists()


def test_look_ahead_rounds_take_the_same_path_in_fewer_rounds(ckpt, tmp_path):
    """With a sweep, each round's candidate goes out with the two the next round may need: the same choice and
    evaluations as one at a time, in fewer rounds; the look-ahead not needed is cached, none marked as from it."""
    rti = {(0,): 0.2, (1, 0): 0.5, (2, 1, 0): 0.86, LISTS[3]: 0.9, LISTS[4]: 0.95}
    one = search_steps(settings(ckpt), FakeEvaluator(rti))
    fake, rounds = FakeEvaluator(rti), []

    def sweep(cfgs):
        rounds.append([c.sampler.kind if c.sampler.kind != "rti" else tuple(c.sampler.rti_steps) for c in cfgs])
        return [fake(c) for c in cfgs]

    store = tmp_path / "c.jsonl"
    res = search_steps(settings(ckpt, store), FakeEvaluator({}), sweep=sweep)  # the evaluator is never called
    assert res.chosen == one.chosen == (2, 1, 0) and res.met
    assert [(e.steps, e.success, e.from_cache) for e in res.evaluated] == [(e.steps, e.success, False) for e in one.evaluated]
    assert not res.dp.from_cache and res.dp.success == one.dp.success
    # round 1: DP, the middle [2,1,0] and both next middles; round 2 needs [0] (cached) and looks ahead to [1,0]
    assert rounds == [["ddpm", (2, 1, 0), (0,), LISTS[3]], [(1, 0)]]
    assert len(EvalCache(store).entries) == 5  # [4..0] was evaluated ahead and kept
    again = search_steps(settings(ckpt, store), FakeEvaluator({}), sweep=sweep)
    assert len(rounds) == 2 and all(e.from_cache for e in again.evaluated) and again.chosen == (2, 1, 0)
