"""A clone with no Push-T demonstrations beside it: the main job's latency pass times on the simulator's own
observations, and the dataset tests skip with a reason that names the variable and the source (CI, which has the
data, fails instead of skipping)."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import torch

from conftest import tiny_policy
from rtidp.config import PUSHT_ZARR_ENV
from rtidp.data.pusht_download import PUSHT_URL
from rtidp.evaluate.observations import observation_sample

TESTS = Path(__file__).parent


def test_latency_observations_fall_back_to_the_simulator(monkeypatch, tmp_path, caplog):
    monkeypatch.setenv(PUSHT_ZARR_ENV, str(tmp_path / "absent.zarr"))
    policy = tiny_policy()
    with caplog.at_level(logging.INFO, logger="rtidp"):
        obs = observation_sample(policy, n=6, seed=1)
    assert obs.shape == (6, policy.n_obs_steps, 20) and torch.isfinite(obs).all()
    assert "from the pusht_state simulator" in caplog.text and "absent.zarr" in caplog.text
    assert torch.equal(obs, observation_sample(policy, n=6, seed=1))  # seeded
    assert float(obs[..., 18:].max()) <= 512 and float(obs.min()) >= 0  # agent and keypoints inside the workspace


def test_dataset_tests_skip_with_a_reason_outside_ci(tmp_path):
    env = {**os.environ, PUSHT_ZARR_ENV: str(tmp_path / "absent.zarr")}
    env.pop("CI", None)
    out = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-rs", "-vv", "--no-header",
                          str(TESTS / "test_data.py::test_reader_on_shared_dataset")],
                         capture_output=True, text=True, env=env, cwd=TESTS.parent)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "1 skipped" in out.stdout and PUSHT_ZARR_ENV in out.stdout and PUSHT_URL in out.stdout
    env["CI"] = "true"
    ci = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "--no-header",
                         str(TESTS / "test_data.py::test_reader_on_shared_dataset")],
                        capture_output=True, text=True, env=env, cwd=TESTS.parent)
    assert ci.returncode == 1 and "1 error" in ci.stdout  # the fixture fails: the test errors, never skips
