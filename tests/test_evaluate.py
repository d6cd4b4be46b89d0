from dataclasses import replace
import json

import pytest
import torch

from conftest import tiny_policy
from rtidp.cli import main
from rtidp.evaluate.rollout import EvalConfig
from rtidp.evaluate.sweep import evaluate
from rtidp.model.checkpoint import save_policy
from rtidp.sampling.factory import SamplerSpec


def _policy_file(tmp_path):
    path = tmp_path / "tiny.safetensors"
    save_policy(path, tiny_policy())
    return path


def test_two_episode_evaluation_end_to_end(tmp_path):
    cfg = EvalConfig(checkpoint=str(_policy_file(tmp_path)), sampler=SamplerSpec("ddim", 3), n_episodes=2,
                     max_steps=20, workers=1, threads_per_worker=1, warmup_calls=1, video_dir=str(tmp_path / "vid"), video_episodes=1)
    s = evaluate(cfg, progress=False)
    assert s.n_episodes == 2 and [e["seed"] for e in s.episodes] == [100000, 100001]
    assert all(e["steps"] == 20 or e["success"] for e in s.episodes)
    assert 0.0 <= s.score_mean <= 1.0
    assert s.nfe_per_prediction == 3.0
    # 20 steps at 8 actions per call = 3 calls per episode; the first call in the worker is warm-up
    assert s.n_timed_predictions == 5
    assert s.latency_ms_median > 0
    assert (tmp_path / "vid" / "episode_100000.gif").stat().st_size > 1000
    # same seeds, same sampler noise, same thread count: reproducible, also across worker processes
    s2 = evaluate(EvalConfig(checkpoint=cfg.checkpoint, sampler=cfg.sampler, n_episodes=2, max_steps=20,
                             workers=2, threads_per_worker=1), progress=False)
    # (to rounding: a worker process and the test process may pick different CPU kernels)
    assert [e["score"] for e in s2.episodes] == pytest.approx([e["score"] for e in s.episodes], rel=1e-9, abs=1e-12)


def test_cli_eval_writes_json(tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = main(["eval", "--checkpoint", str(_policy_file(tmp_path)), "--sampler", "ddim", "--num-inference-steps", "2",
               "--episodes", "2", "--max-steps", "8", "--workers", "1", "--batch", "2", "--json", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    for key in ("sampler", "n_episodes", "seed_start", "score_mean", "score_std", "success_rate",
                "nfe_per_prediction", "latency_ms_median", "latency_ms_p90", "episodes"):
        assert key in r, key
    assert r["sampler"] == "ddim-2" and r["prediction_batch"] == 2
    assert "score" in capsys.readouterr().out


def test_cli_eval_missing_checkpoint_is_a_clear_error(tmp_path, capsys):
    assert main(["eval", "--checkpoint", str(tmp_path / "none.safetensors")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err


def test_short_rti_evaluation_end_to_end(tmp_path):
    out = tmp_path / "rti.json"
    rc = main(["eval", "--checkpoint", str(_policy_file(tmp_path)), "--sampler", "rti", "--rti-steps", "2,1,0",
               "--execute", "one", "--episodes", "2", "--max-steps", "6", "--workers", "1", "--batch", "2",
               "--json", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["n_action_steps"] == 1 and r["rti_steps"] == [2, 1, 0] and r["guess"] == "renoise"
    assert r["backend"] == "graph" and r["backend_used"] == "graph"  # what ran is recorded beside what was asked
    assert r["discrete_strategy"] == "none"
    # 6 predictions for the batch of 2 episodes; the first two (a full denoise, a warm start) are warm-up
    assert r["n_timed_predictions"] == 4 and r["nfe_per_prediction"] == 3.0
    assert all(e["steps"] == 6 for e in r["episodes"])


def test_compare_end_to_end_writes_table_and_plot(tmp_path, monkeypatch):
    from rtidp.evaluate.compare import Row, compare, write_outputs

    ckpt = str(_policy_file(tmp_path))
    rows = [Row("DP", SamplerSpec("ddim", 2), 8, reference=True), Row("RTI", replace(SamplerSpec.paper(), num_inference_steps=None, rti_steps=(1, 0)), 1)]
    import rtidp.evaluate.compare as cmp

    obs = torch.rand(8, 2, 20) * 512
    monkeypatch.setattr(cmp, "observation_sample", lambda checkpoint, n=256, seed=0, dataset=None: obs)  # tiny policy: no dataset
    res = compare(ckpt, rows, n_episodes=2, workers=1, latency_calls=3, max_steps=8, progress=False)
    assert [r["name"] for r in res] == ["DP", "RTI"]
    assert res[0]["speedup_vs_dp"] == 1.0 and res[1]["latency"]["nfe"] == 2.0
    assert res[1]["score"]["n_action_steps"] == 1
    write_outputs(res, tmp_path / "out", "header\n")
    md = (tmp_path / "out" / "compare.md").read_text()
    assert md.count("\n| ") == 3 and "RTI" in md
    assert (tmp_path / "out" / "compare.png").stat().st_size > 5000


def test_eval_cache_round_trip_and_key_follows_contents(tmp_path):
    from rtidp.evaluate.cache import EvalCache, eval_key

    ckpt = tmp_path / "p.safetensors"
    ckpt.write_bytes(b"weights-a")
    key = eval_key(ckpt, {"kind": "rti", "rti_steps": [2, 1, 0]}, 1, 50, 200000, None)
    store = tmp_path / "cache" / "lift.jsonl"
    cache = EvalCache(store)
    assert cache.get(key) is None
    cache.put(key, {"success_rate": 0.9})
    with store.open("a") as f:
        f.write('{"key": "cut sho')  # an interrupted write must not break the next load
    reloaded = EvalCache(store)
    assert reloaded.get(key) == {"success_rate": 0.9}
    reloaded.put("next", {"success_rate": 0.5})  # written on its own line after the torn one
    assert EvalCache(store).get("next") == {"success_rate": 0.5}
    # same name, new contents (a retrained policy): a different key, so the old result is not reused
    ckpt.write_bytes(b"weights-b")
    assert eval_key(ckpt, {"kind": "rti", "rti_steps": [2, 1, 0]}, 1, 50, 200000, None) != key
    assert eval_key(ckpt, {"kind": "rti", "rti_steps": [1, 0]}, 1, 50, 200000, None) != key
