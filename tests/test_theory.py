"""The contraction bound, the Lipschitz power iteration, the automatic K' choice and the steps file."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from conftest import synthetic_dataset, tiny_config
from rtidp.config import NoiseConfig
from rtidp.model.policy import DiffusionPolicy
from rtidp.sampling.factory import SamplerSpec
from rtidp.sampling.specfile import StepsFileError, load_method, load_spec, load_steps
from rtidp.theory import (
    KRow,
    TuneResult,
    choose_k,
    consecutive_pairs,
    cumulative_factors,
    deviation_scores,
    estimate_lipschitz,
    format_table,
    jacobian_norms,
    save_steps,
    step_factors,
    tune_k,
)

BETAS = [0.1, 0.2, 0.3, 0.4]


pytestmark = pytest.mark.usefixtures("one_thread")


def test_step_factors_match_hand_computation() -> None:
    ab = np.cumprod([1 - b for b in BETAS])  # 0.9, 0.72, 0.504, 0.3024
    assert ab == pytest.approx([0.9, 0.72, 0.504, 0.3024])
    hand = [
        (1 + 2 * 0.1 / math.sqrt(0.1)) / math.sqrt(0.9),
        (1 + 2 * 0.2 / math.sqrt(0.28)) / math.sqrt(0.8),
        (1 + 2 * 0.3 / math.sqrt(0.496)) / math.sqrt(0.7),
        (1 + 2 * 0.4 / math.sqrt(0.6976)) / math.sqrt(0.6),
    ]
    c = step_factors(torch.tensor(BETAS), torch.tensor(ab), 2.0)
    assert c == pytest.approx(hand, rel=1e-6)
    C = cumulative_factors(c)
    assert C[0] == pytest.approx(hand[0])
    assert C[2] == pytest.approx(hand[0] * hand[1] * hand[2])  # start at K' = 2: steps 2, 1, 0
    per_k = step_factors(BETAS, ab, [0.0, 1.0, 0.0, 3.0])
    assert per_k[0] == pytest.approx(1 / math.sqrt(0.9)) and per_k[2] == pytest.approx(1 / math.sqrt(0.7))
    assert per_k[3] == pytest.approx((1 + 3 * 0.4 / math.sqrt(0.6976)) / math.sqrt(0.6))
    assert (step_factors(BETAS, ab, 0.0) > 1).all()  # the bound never contracts


def linear_policy(w: torch.Tensor, clip: bool) -> DiffusionPolicy:
    """A tiny policy whose eps is sample @ w: d eps / d A is block diagonal with blocks w^T."""
    cfg = dataclasses.replace(tiny_config(), noise=NoiseConfig(clip_sample=clip))
    policy = DiffusionPolicy(cfg)
    ds = synthetic_dataset()
    policy.set_normalizers(ds.obs, ds.action)
    policy.eps = lambda sample, timestep, cond: sample @ w  # type: ignore[method-assign]
    return policy


def test_lipschitz_of_linear_eps_is_its_spectral_norm() -> None:
    w = torch.tensor([[2.0, 0.5], [0.3, -1.0]])
    policy = linear_policy(w, clip=False)
    ds = synthetic_dataset()
    obs, action = ds.batch(ds.train_windows, torch.arange(3))
    ks = [0, 5, 50, 99]
    est = estimate_lipschitz(policy, obs, action, ks, n_iter=60, generator=torch.Generator().manual_seed(0))
    assert est.eps_max == pytest.approx([np.linalg.norm(w.numpy(), 2)] * 4, abs=1e-3)
    s = policy.noise_scheduler
    for j, k in enumerate(ks):
        b, ab = float(s.betas[k]), float(s.alphas_cumprod[k])
        step_map = (np.eye(2) - b / math.sqrt(1 - ab) * w.numpy()) / math.sqrt(1 - b)
        assert est.map_max[j] == pytest.approx(np.linalg.norm(step_map, 2), abs=1e-3)
        assert est.map_mean[j] == pytest.approx(est.map_max[j], abs=1e-3)
        assert est.map_max[j] <= step_factors([b], [ab], est.eps_max[j])[0] + 1e-6  # the bound holds


def test_clipped_step_map_stays_within_the_bound() -> None:
    w = torch.tensor([[2.0, 0.5], [0.3, -1.0]])
    policy = linear_policy(w, clip=True)
    ds = synthetic_dataset()
    obs, action = ds.batch(ds.train_windows, torch.arange(4))
    ks = [0, 10, 60]
    est = estimate_lipschitz(policy, obs, action, ks, n_iter=50, generator=torch.Generator().manual_seed(1))
    s = policy.noise_scheduler
    bound = step_factors(s.betas[ks], s.alphas_cumprod[ks], est.eps_max)
    assert (est.map_max <= bound + 1e-6).all()


def test_power_iteration_on_a_batch_of_matrices() -> None:
    mats = torch.stack([torch.diag(torch.tensor([3.0, 1.0, 0.5])), torch.tensor([[1.0, 2, 0], [0, 1, 0], [0, 0, 0.1]])])
    batched = lambda v: torch.einsum("bij,bj->bi", mats, v)  # noqa: E731
    sigma = jacobian_norms(batched, torch.zeros(2, 3), n_iter=100, generator=torch.Generator().manual_seed(0))
    assert sigma.numpy() == pytest.approx([np.linalg.norm(m.numpy(), 2) for m in mats], abs=1e-4)


def test_closer_guess_gets_a_smaller_start_step() -> None:
    ab = DiffusionPolicy(tiny_config()).noise_scheduler.alphas_cumprod
    g = torch.Generator().manual_seed(0)
    target = torch.rand(64, 16, 2, generator=g) * 2 - 1
    direction = torch.randn(64, 16, 2, generator=g)
    ks = list(range(21))
    chosen = []
    for distance in (0.03, 0.15):
        _, ndev = deviation_scores(target + distance * direction, target, ab, ks)
        chosen.append(choose_k(ks, ndev, tolerance=1.0))
    (k_close, met_close), (k_far, met_far) = chosen
    assert met_close and met_far and k_close < k_far


def test_choose_k_takes_the_smallest_passing_else_the_best() -> None:
    assert choose_k([3, 0, 1, 2], [0.2, 5.0, 0.9, 0.1], 1.0) == (1, True)
    assert choose_k([0, 1, 2], [5.0, 3.0, 4.0], 1.0) == (1, False)
    assert choose_k([0, 1], [float("nan"), float("nan")], 1.0) == (1, False)


def test_consecutive_pairs_skip_padding_and_episode_edges() -> None:
    ds = synthetic_dataset()
    pairs = consecutive_pairs(ds.train_windows)
    assert len(pairs) > 0
    assert (ds.train_windows[pairs + 1] - ds.train_windows[pairs] == 1).all()
    w = torch.tensor([[0, 0, 1], [0, 1, 2], [1, 2, 3], [2, 3, 3], [10, 10, 11]])
    assert consecutive_pairs(w).tolist() == [1]


def result(steps: list[int]) -> TuneResult:
    row = KRow(k=steps[0], lipschitz_max=1.0, lipschitz_mean=0.5, step_factor=1.1, cumulative_factor=1.2, map_factor=0.9, map_cum=0.8,
               deviation=0.1, norm_deviation=0.7, start_gap=0.1, bound_error=0.12, local_error=0.08,
               empirical_error=float("nan"))
    return TuneResult(steps, 1.0, "deviation", True, 0.05, 8, 100, [row])


def test_steps_file_round_trip(tmp_path) -> None:
    path = tmp_path / "sub" / "steps.json"
    save_steps(result([3, 2, 1, 0]), path)
    assert load_steps(path) == [3, 2, 1, 0]
    data = json.loads(path.read_text())
    assert data["criterion"] == "deviation" and data["tolerance"] == 1.0
    assert data["table"][0]["empirical_error"] is None and data["table"][0]["k"] == 3


@pytest.mark.parametrize(
    "text, match",
    [
        (None, "not found"),
        ("{not json", "not valid JSON"),
        ('{"steps": [1, 0]}', "rti_steps"),
        ('{"rti_steps": [0, 1]}', "descending"),
        ('{"rti_steps": [2, 1]}', "end at 0"),
        ('{"rti_steps": [true, 0]}', "rti_steps"),
        ('{"rti_steps": [120, 0], "num_train_timesteps": 100}', r"\[0, 100\)"),
        ("[2, 1, 0]", "JSON object"),
    ],
)
def test_malformed_steps_file_is_a_clear_error(tmp_path, text, match) -> None:
    path = tmp_path / "steps.json"
    if text is not None:
        path.write_text(text)
    with pytest.raises(StepsFileError, match=match):
        load_steps(path)


def test_tune_k_runs_on_a_tiny_policy(tmp_path) -> None:
    torch.manual_seed(0)
    ds = synthetic_dataset()
    policy = DiffusionPolicy(dataclasses.replace(tiny_config(), noise=NoiseConfig(num_train_timesteps=10)))
    policy.set_normalizers(ds.obs, ds.action)
    res = tune_k(policy, ds, tolerance=1.0, candidates=[0, 1, 3], n_pairs=4, n_iter=2, n_lipschitz=2,
                 spec=SamplerSpec.paper())
    assert [r.k for r in res.table] == [0, 1, 3]
    assert res.rti_steps == list(range(res.k, -1, -1)) and res.k in (0, 1, 3)
    assert res.n_pairs == 4 and res.noise_floor > 0 and res.num_train_timesteps == 10
    for r in res.table:
        assert all(math.isfinite(v) for v in dataclasses.astuple(r))
        assert r.step_factor >= 1 and r.bound_error >= r.start_gap
    assert [r.cumulative_factor for r in res.table] == sorted(r.cumulative_factor for r in res.table)
    assert "*" in format_table(res)
    save_steps(res, tmp_path / "k.json")
    assert load_steps(tmp_path / "k.json") == res.rti_steps
    again = tune_k(policy, ds, tolerance=1.0, candidates=[0, 1, 3], n_pairs=4, n_iter=2, n_lipschitz=2,
                   spec=SamplerSpec.paper())
    assert again.table == res.table  # seeded: the same table twice
    assert load_spec(tmp_path / "k.json") == (dataclasses.replace(SamplerSpec.paper(), rti_steps=tuple(res.rti_steps)), None)
    # nothing said: the default preset's re-noised warm start; same guess and contraction figures, another
    # empirical error wherever K' > 0; the file runs that warm start with the chosen list, one action per prediction
    rn = tune_k(policy, ds, tolerance=1.0, candidates=[0, 1, 3], n_pairs=4, n_iter=2, n_lipschitz=2)
    assert rn.table[0] == res.table[0] and rn.table[2].start_gap == res.table[2].start_gap
    assert rn.table[2].empirical_error != res.table[2].empirical_error
    save_steps(rn, tmp_path / "rn.json")
    want = dataclasses.replace(SamplerSpec.default(), rti_steps=tuple(rn.rti_steps), execute="one")
    assert load_spec(tmp_path / "rn.json") == (want, None) and load_method(tmp_path / "rn.json")["guess"] == "renoise"
