"""The `auto` backend: it keeps only candidates that build and agree with eager, picks the fastest, caches the
choice (a second start measures nothing), yields to a named backend, and changes no score."""

from __future__ import annotations

import dataclasses
import logging
import subprocess
import sys
import time

import pytest

from conftest import tiny_policy
from rtidp.deploy import auto
from rtidp.deploy.compiled import choose_backend, fast_samplers
from rtidp.sampling.factory import SamplerSpec

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("RTIDP_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


class Builder:
    """Real backends plus fakes: 'wrong' is fast but computes something else, 'broken' fails to build, 'slow' is
    right but sleeps."""

    def __init__(self):
        self.built: list[str] = []

    def __call__(self, policy, spec, name, threads=None):
        self.built.append(name)
        if name == "broken":
            raise RuntimeError("no such compiler here")
        if name in ("wrong", "slow"):
            real = fast_samplers(policy, spec, "eager")
            if name == "wrong":
                return real._replace(eps=lambda x, t, c, *a: 1.01 * real.eps(x, t, c, *a), backend_used=name)

            def slow(x, t, c, *a):
                time.sleep(0.01)
                return real.eps(x, t, c, *a)

            return real._replace(eps=slow, backend_used=name)
        return fast_samplers(policy, spec, name, threads)


def test_auto_refuses_wrong_skips_broken_and_picks_the_fastest(cache, caplog):
    policy = tiny_policy()
    b = Builder()
    with caplog.at_level(logging.INFO, logger="rtidp"):
        choice, fast = auto.choose(policy, SamplerSpec.paper(), 1, b, candidates=("wrong", "broken", "slow", "jit"))
    assert choice.backend == "jit" and fast is not None and fast.backend_used == "jit"
    assert set(choice.timings_ms) == {"slow@1", "jit@1"} and choice.timings_ms["slow@1"] > choice.timings_ms["jit@1"]
    assert choice.threads == 1 and fast.threads == 1  # the one_thread fixture: one count to try
    assert "differs from eager" in choice.skipped["wrong"] and "no such compiler" in choice.skipped["broken"]
    assert "auto chose jit" in choice.note and "wrong" in caplog.text
    # a second start reads the cache and builds nothing
    again = Builder()
    cached, none = auto.choose(policy, SamplerSpec.paper(), 1, again, candidates=("wrong", "broken", "slow", "jit"))
    assert again.built == [] and none is None and cached.backend == "jit" and cached.from_cache
    # another batch size or sampler is another decision
    auto.choose(policy, SamplerSpec.paper(), 2, again, candidates=("jit",))
    assert again.built == ["eager", "jit"]


def test_auto_in_a_controller_and_named_backends_win(cache, monkeypatch):
    from rtidp import RTIController

    policy = tiny_policy()
    ctl = RTIController.from_policy(policy, SamplerSpec.paper(), backend="auto")
    assert ctl.backend_used in auto.CANDIDATES and ctl.backend_note.startswith(f"auto chose {ctl.backend_used}")
    assert RTIController.from_policy(policy, SamplerSpec.paper(), backend="eager").backend_used == "eager"
    RTIController.from_policy(policy, SamplerSpec.paper(), backend="auto", batch=3)  # measured at the batch it says
    assert choose_backend(policy, SamplerSpec.paper(), 3)[0].from_cache
    code = "from rtidp.deploy import DEFAULT_BACKEND; print(DEFAULT_BACKEND)"
    for env, want in (("jit", "jit"), ("", "auto")):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             env={**__import__("os").environ, "RTIDP_BACKEND": env})
        assert out.stdout.strip() == want


def test_scores_with_auto_equal_those_of_the_backend_it_chose(cache, tmp_path):
    from rtidp.evaluate.rollout import EvalConfig
    from rtidp.evaluate.sweep import evaluate
    from rtidp.model.checkpoint import save_policy

    ckpt = tmp_path / "p.safetensors"
    save_policy(ckpt, tiny_policy())
    cfg = EvalConfig(checkpoint=str(ckpt), sampler=SamplerSpec.paper(), n_episodes=2, max_steps=6, workers=1, batch=2,
                     backend="auto")
    a = evaluate(cfg, progress=False)
    assert a.backend == "auto" and a.backend_used in auto.CANDIDATES and "auto chose" in a.backend_note
    b = evaluate(dataclasses.replace(cfg, backend=a.backend_used), progress=False)
    assert [e["score"] for e in a.episodes] == [e["score"] for e in b.episodes]
    assert choose_backend(tiny_policy(), SamplerSpec.paper(), 2)[0].from_cache  # evaluate measured at its batch


def test_startup_is_measured_in_fresh_processes_sharing_a_new_cache(tmp_path):
    from rtidp.evaluate.startup import startup
    from rtidp.model.checkpoint import save_policy

    ckpt = tmp_path / "p.safetensors"
    save_policy(ckpt, tiny_policy())
    out = startup(ckpt, SamplerSpec.paper(), "auto", threads=1)
    assert set(out) == {"cold", "warm"}
    for t in out.values():
        assert t["backend_used"] in auto.CANDIDATES
        assert t["to_first_warm_action_s"] == pytest.approx(t["build_s"] + t["first_call_s"] + t["first_warm_call_s"])
    assert out["warm"]["build_s"] < out["cold"]["build_s"]  # the second process read auto's choice: it measured nothing


def test_a_choice_measured_on_a_busy_machine_is_measured_again_when_it_is_quieter(cache, monkeypatch):
    policy = tiny_policy()
    monkeypatch.setattr(auto, "_load", lambda: 3.0)  # measured while other work held the cores
    auto.choose(policy, SamplerSpec.paper(), 1, Builder(), candidates=("jit",))
    again = Builder()
    assert auto.choose(policy, SamplerSpec.paper(), 1, again, candidates=("jit",))[0].from_cache  # still busy: kept
    monkeypatch.setattr(auto, "_load", lambda: 0.2)
    fresh = Builder()
    choice = auto.choose(policy, SamplerSpec.paper(), 1, fresh, candidates=("jit",))[0]
    assert not choice.from_cache and fresh.built == ["eager", "jit"]
    assert auto.choose(policy, SamplerSpec.paper(), 1, Builder(), candidates=("jit",))[0].from_cache  # quiet: final
