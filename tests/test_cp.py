"""Consistency Policy: the CTM student's parameterisation, its warm start from the teacher, and its defining property
(one step lands where the teacher's many-step ODE solve lands, closer than the teacher's own one-step DDIM)."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from diffusers import DDIMScheduler

from conftest import started_from_tiny_dp, synthetic_dataset, tiny_config, tiny_policy
from tolerances import assert_float32_close, layer_depth
from rtidp.config import ConfigError, NoiseConfig, PolicyConfig
from rtidp.kinds.cp import ConsistencyConfig
from rtidp.control.controller import RTIController
from rtidp.sampling.consistency import CLEAN, ConsistencySampler, Levels, boundary_scalings, ctm_g, student_grid
from rtidp.sampling.factory import SamplerSpec
from rtidp.sampling.full import FullSampler
from rtidp.kinds.ctm import CTMObjective

pytestmark = pytest.mark.usefixtures("one_thread")


def cp_config(teacher: str | None = None, **train: object) -> PolicyConfig:
    return dataclasses.replace(tiny_config(**train), method="cp", section=ConsistencyConfig(teacher=teacher))


def full(k: int, b: int) -> torch.Tensor:
    return torch.full((b,), k, dtype=torch.long)


def test_jump_is_diffusers_ddim_step():
    """G's jump from t to s given a clean estimate is DDIM's (eta 0) deterministic step."""
    lv = Levels(NoiseConfig())
    sched = DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                          set_alpha_to_one=True, timestep_spacing="trailing")
    sched.set_timesteps(5)  # trailing: 99, 79, 59, 39, 19 -> steps of 20
    g = torch.Generator().manual_seed(0)
    x, eps = torch.randn(3, 16, 2, generator=g), torch.randn(3, 16, 2, generator=g)
    for t in (99, 59, 19):
        tt, ss = full(t, 3), full(t - 20 if t > 19 else CLEAN, 3)
        assert torch.allclose(lv.ddim_step(x, eps, tt, ss), sched.step(eps, t, x).prev_sample, atol=1e-5), t
        x0 = lv.clean_estimate(x, eps, tt, clip=True)
        ref = sched.step(eps, t, x, use_clipped_model_output=True).prev_sample  # noise re-derived from clipped x0
        assert torch.allclose(lv.jump(x, x0, tt, ss), ref, atol=1e-5), t
    assert torch.equal(lv.jump(x, x, full(40, 3), full(40, 3)), x)  # s = t: no move


def test_boundary_scalings_and_grid():
    c_skip, c_out = boundary_scalings(torch.tensor([0.0, 0.5, 2029.0]))
    assert c_skip[0] == 1 and c_out[0] == 0  # g = y at sigma 0 (the boundary condition)
    assert abs(float(c_skip[1]) - 0.5) < 1e-6 and float(c_skip[2]) < 1e-6 and abs(float(c_out[2]) - 0.5) < 1e-6
    assert student_grid(100, 5).tolist() == list(range(99, -1, -5)) + [CLEAN]


def test_student_starts_as_teacher_and_takes_any_stop_time():
    teacher, student, x, cond = started_from_tiny_dp(cp_config(), 4)
    t = torch.tensor([0, 5, 30, 99])
    with torch.no_grad():
        for s in (torch.full((4,), CLEAN), torch.tensor([0, 1, 2, 3])):
            # the teacher's function through a wider conditioning layer (the stop time's embedding, zero weights)
            assert_float32_close(student.eps(x, t, cond, s), -teacher.eps(x, t, cond), layer_depth(student.model),
                                 what="student at start")
    with pytest.raises(ValueError, match="stop time"):
        student.model(x, t, cond)


@pytest.fixture(scope="module")
def distilled(tmp_path_factory):
    """A tiny teacher trained on synthetic windows and its student distilled by CTM (seconds each)."""
    from rtidp.model.checkpoint import load_policy
    from rtidp.train.loop import Trainer

    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("cp")
    data = synthetic_dataset()
    Trainer(tiny_config(max_steps=200, batch_size=32, lr=1e-3), tmp / "teacher", data).run(progress=False)
    teacher_file = str(tmp / "teacher" / "policy.safetensors")
    cfg = cp_config(teacher_file, max_steps=80, batch_size=32, lr=1e-3, init_from=teacher_file)
    Trainer(cfg, tmp / "student", data).run(progress=False)
    return load_policy(teacher_file), load_policy(tmp / "student" / "policy.safetensors"), data


def test_one_step_student_lands_nearer_the_teachers_many_step_output_than_one_ddim_step(distilled):
    teacher, student, data = distilled
    g = torch.Generator().manual_seed(1)
    obs, _ = data.batch(data.train_windows, torch.randint(len(data.train_windows), (64,), generator=g))
    cond = teacher.window_cond(obs)
    x = torch.randn(64, 16, 2, generator=g)
    lv = Levels(teacher.cfg.noise)
    with torch.no_grad():
        ddim = FullSampler(teacher.cfg.noise, "ddim", 100)
        many = ddim.denoise(teacher.eps, x, cond, ddim.scheduler.timesteps)  # the teacher's 100-step ODE solve
        t99 = full(99, 64)
        teacher_one = lv.clean_estimate(x, teacher.eps(x, t99, cond), t99, clip=True)  # DDIM in one step
        student_one = ctm_g(student.eps, lv, x, t99, full(CLEAN, 64), cond, clip=True)
    err_student = (student_one - many).pow(2).mean().sqrt()
    err_teacher = (teacher_one - many).pow(2).mean().sqrt()
    assert err_student < 0.75 * err_teacher, (float(err_student), float(err_teacher))


def test_cp_controller_runs_its_chain_and_refuses_other_samplers(distilled):
    _, student, data = distilled
    for n in (1, 3):
        ctl = RTIController.from_policy(student, SamplerSpec("cp", n), generator=torch.Generator().manual_seed(0))
        a = ctl.select_action(data.obs[:2])
        assert a.shape == (2, 2) and torch.isfinite(a).all() and ctl.last_nfe == n and ctl.n_action_steps == 8
    assert ConsistencySampler(NoiseConfig(), (99, 94, 44)).nfe == 3
    with pytest.raises(ValueError, match="does not run CP policies"):
        RTIController.from_policy(student, SamplerSpec("ddpm"))
    with pytest.raises(ValueError, match="has 3 levels"):
        RTIController.from_policy(student, SamplerSpec("cp", 4))


def test_ctm_objective_checks_its_pair():
    teacher = tiny_policy()
    with pytest.raises(ValueError, match="distils a DP teacher"):
        CTMObjective(teacher, teacher)
    other = tiny_policy(cp_config(), obs=torch.rand(100, 20) * 100)  # other normalisers
    with pytest.raises(ValueError, match="obs_normalizer differs"):
        CTMObjective(other, teacher)
    with pytest.raises(ConfigError, match="cp.chain"):
        PolicyConfig(method="cp", section=ConsistencyConfig(chain=(100,)))
    with pytest.raises(ConfigError, match="section must be null for a dp policy"):
        PolicyConfig(section=ConsistencyConfig())  # a DP has no section of its own
    old = PolicyConfig().to_dict() | {"sdp": {"constant_weight": 0.2, "chunk_weight": 0.8}, "cp": {"chain": [100]}}
    assert PolicyConfig.from_dict(old) == PolicyConfig()  # files from before kinds had sections: other kinds' dropped
    cp = PolicyConfig.from_dict({**old, "method": "cp", "cp": {"teacher": "t.safetensors"}})
    assert cp.section == ConsistencyConfig(teacher="t.safetensors") and "sdp" not in cp.to_dict()


def test_bench_times_the_student(distilled):
    from rtidp.evaluate.bench import bench

    _, student, _ = distilled
    rows = bench(student, [SamplerSpec("cp", 1), SamplerSpec("cp", 3)], batches=(1,), n_calls=5, warmup=1)
    assert [r["nfe"] for r in rows] == [1, 3] and [r["sampler"] for r in rows] == ["cp-1", "cp-3"]


def test_half_precision_copy_loads_as_float32_and_predicts_alike(distilled, tmp_path):
    from rtidp.model.checkpoint import CheckpointError, atomic_save, half_precision_copy, load_policy, save_policy

    _, student, data = distilled
    src = tmp_path / "full.safetensors"
    save_policy(src, student)
    half_precision_copy(src, tmp_path / "half.safetensors")
    half = load_policy(tmp_path / "half.safetensors")
    assert next(half.model.parameters()).dtype == torch.float32 and half.info["weights_stored_as"] == "float16"
    assert (tmp_path / "half.safetensors").stat().st_size < 0.6 * src.stat().st_size
    x, cond, t = torch.randn(2, 16, 2), student.global_cond(data.obs[:4].reshape(2, 2, 20)), torch.tensor([10, 90])
    with torch.no_grad():
        a, b = student.eps(x, t, cond, t - 5), half.eps(x, t, cond, t - 5)
    assert torch.allclose(a, b, atol=2e-2) and not torch.equal(a, b)
    atomic_save({"x": torch.zeros(1)}, {"format": "rtidp-checkpoint", "version": 1, "kind": "train"}, tmp_path / "t.safetensors")
    with pytest.raises(CheckpointError, match="only policy files"):
        half_precision_copy(tmp_path / "t.safetensors", tmp_path / "u.safetensors")


def test_cp_config_checks_chain_and_conditioning():
    with pytest.raises(ConfigError, match="must start at the top level 99"):
        PolicyConfig(method="cp", section=ConsistencyConfig(chain=(94, 99)))
    with pytest.raises(ConfigError, match="obs_as_global_cond"):
        PolicyConfig(method="cp", model=dataclasses.replace(tiny_config().model, obs_as_global_cond=False))
