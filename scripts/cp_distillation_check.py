"""How close a Consistency Policy student's one step lands to its teacher's many-step DDIM solve, on training windows,
against the teacher's own one-step DDIM (the property tests/test_cp.py checks on a tiny model), and the 3-step chain.

    python scripts/cp_distillation_check.py [--student checkpoints/pusht_state_cp.safetensors] [--n 256] [--json OUT]
"""

from __future__ import annotations

import argparse
import json

import torch

from rtidp.checkout import set_checkout_defaults
from rtidp.data.dataset import build_dataset
from rtidp.model.checkpoint import load_policy
from rtidp.sampling.consistency import CLEAN, ConsistencySampler, Levels, ctm_g
from rtidp.sampling.full import FullSampler


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--student", default="checkpoints/pusht_state_cp.safetensors")
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    args = ap.parse_args()
    set_checkout_defaults()
    torch.set_num_threads(2)
    student = load_policy(args.student)
    teacher = load_policy(student.cfg.cp.teacher)
    data = build_dataset(teacher.cfg)
    g = torch.Generator().manual_seed(args.seed)
    obs, action = data.batch(data.train_windows, torch.randint(len(data.train_windows), (args.n,), generator=g))
    cond = teacher.window_cond(obs)
    shape = (args.n, teacher.horizon, teacher.sample_dim)
    x = torch.randn(shape, generator=g)
    lv = Levels(teacher.cfg.noise)
    top = torch.full((args.n,), teacher.cfg.noise.num_train_timesteps - 1)
    rms = lambda a, b: float((a - b).pow(2).mean().sqrt())  # noqa: E731
    out: dict[str, float] = {}
    with torch.no_grad():
        ddim = FullSampler(teacher.cfg.noise, "ddim", 100)
        many = ddim.denoise(teacher.eps, x, cond, ddim.scheduler.timesteps)
        one_ddim = lv.clean_estimate(x, teacher.eps(x, top, cond), top, clip=True)
        one = ctm_g(student.eps, lv, x, top, torch.full_like(top, CLEAN), cond, clip=True)
        three = ConsistencySampler(student.cfg.noise, student.cfg.cp.chain).sample(student.eps, cond, shape, g)
        data_x = teacher.to_model_space(action)
        out = {"student_1step_vs_teacher_ddim100": rms(one, many), "teacher_ddim1_vs_teacher_ddim100": rms(one_ddim, many),
               "student_3step_vs_teacher_ddim100 (other noise)": rms(three, many),
               "teacher_ddim100_vs_data": rms(many, data_x), "student_1step_vs_data": rms(one, data_x), "n": args.n}
    for k, v in out.items():
        print(f"{k}: {v:.4f}" if isinstance(v, float) else f"{k}: {v}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
