"""One rule for what "rti" runs (rtidp.sampling.factory's docstring), checked at every entry point: nothing said is
the default preset, an explicit step list changes only the steps, a steps file runs what it stores, and a policy with
raw discrete dims gets RTI-clip (the study's factor, or the one its checkpoint declares)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import pytest

from conftest import lift_config, tiny_config, tiny_policy
from rtidp.config import DiscreteConfig, NoiseConfig
from rtidp.control.controller import RTIController
from rtidp.sampling.factory import PRESETS, STUDY_CLIP_FACTOR, SamplerSpec

STEPS = (2, 1, 0)


def _gripper_policy(clip: float | None = None):
    cfg = lift_config("unused.hdf5")
    cfg = dataclasses.replace(cfg, discrete=DiscreteConfig((6,), None, clip))
    return tiny_policy(cfg)


def _expected(asked: str, clip: float | None) -> SamplerSpec:
    spec = SamplerSpec.default() if asked == "nothing" else dataclasses.replace(SamplerSpec.default(), rti_steps=STEPS)
    return dataclasses.replace(spec, clip_factor=clip)


def _asked(asked: str) -> SamplerSpec | None:
    return None if asked == "nothing" else SamplerSpec("rti", rti_steps=STEPS)


def via_constructor(policy, asked):
    """The low-level constructor: a network, a schedule and the discrete dims (taken as raw-trained)."""
    ctl = RTIController(policy.eps, policy.cfg.noise, 2, 16, policy.sample_dim, _asked(asked), policy_n_action_steps=8,
                        discrete_dims=policy.cfg.discrete.dims)
    return ctl.spec


def via_from_policy(policy, asked):
    return RTIController.from_policy(policy, _asked(asked), backend="eager").spec


def via_dp_wrapper(policy, asked):
    """diffusion_policy's live policy object: it declares no discrete dims, so no clip is expected of it."""
    from test_interop_diffusion_policy import _DPPolicy

    from rtidp.interop.diffusion_policy import DPPolicyRTI

    wrapped = _DPPolicy(tiny_policy())
    wrapped.action_dim = 2
    return DPPolicyRTI(wrapped, _asked(asked)).spec


def via_cli(policy, asked, tmp_path):
    from rtidp.cli import build_parser, sampler_spec

    argv = ["eval", "--sampler", "rti"] + ([] if asked == "nothing" else ["--rti-steps", "2,1,0"])
    spec, n = sampler_spec(build_parser().parse_args(argv))
    assert n is None
    return spec.for_policy(policy.cfg)


def via_steps_file(policy, asked, tmp_path):
    """A file written for the spec (as tune-k and search-steps write them), read back by the CLI."""
    from rtidp.cli import build_parser, sampler_spec
    from rtidp.sampling.specfile import save_spec

    path = tmp_path / "steps.json"
    save_spec(path, _asked(asked) or SamplerSpec.default())
    spec, _ = sampler_spec(build_parser().parse_args(["eval", "--sampler", "rti", "--rti-steps-file", str(path)]))
    return spec.for_policy(policy.cfg)


def via_export(policy, asked, tmp_path):
    """What the onnxruntime-only runner runs: the spec its policy.json records (written once: an export unrolls every
    train step; the step-list case checks the same binding, exportable_spec, without writing)."""
    pytest.importorskip("onnxruntime")
    from rtidp.deploy.export import export_policy, exportable_spec

    if asked != "nothing":
        return exportable_spec(policy, _asked(asked))
    meta = export_policy(policy, tmp_path / "exp", _asked(asked))
    stored = json.loads((tmp_path / "exp" / "policy.json").read_text())["spec"]
    assert stored == meta["spec"] and meta["n_action_steps"] == 8
    return SamplerSpec.from_dict(stored)


ENTRIES = {"constructor": via_constructor, "from_policy": via_from_policy, "DPPolicyRTI": via_dp_wrapper,
           "cli": via_cli, "steps file": via_steps_file, "export": via_export}


@pytest.mark.parametrize("asked", ["nothing", "steps 2,1,0"])
@pytest.mark.parametrize("entry", list(ENTRIES))
def test_every_entry_point_resolves_rti_by_the_one_rule(entry, asked, tmp_path, one_thread):
    policy = _gripper_policy()
    if entry == "export":  # the export unrolls every train step: a short schedule that still holds K' = 30
        policy = tiny_policy(dataclasses.replace(policy.cfg, noise=NoiseConfig(num_train_timesteps=31)))
    fn = ENTRIES[entry]
    got = fn(policy, asked) if fn.__code__.co_argcount == 2 else fn(policy, asked, tmp_path)
    clip = None if entry == "DPPolicyRTI" else STUDY_CLIP_FACTOR
    assert got == _expected(asked, clip), entry


def test_the_checkpoint_declares_its_clip_and_scaled_policies_get_none():
    assert RTIController.from_policy(_gripper_policy(4.0), backend="eager").spec.clip_factor == 4.0
    scaled = tiny_policy(lift_config("unused.hdf5", scale=10.0))
    assert RTIController.from_policy(scaled, backend="eager").spec == SamplerSpec.default()
    assert RTIController.from_policy(tiny_policy(tiny_config()), backend="eager").spec == SamplerSpec.default()
    # an explicit factor wins over the checkpoint's
    assert SamplerSpec("rti", clip_factor=2.0).for_policy(_gripper_policy(4.0).cfg).clip_factor == 2.0


def test_presets_and_fields():
    assert SamplerSpec("rti") == SamplerSpec.default() == PRESETS["default"]()
    assert SamplerSpec.default().label == "rti[30,15,7,3,0]-renoise,chunk"
    assert SamplerSpec.paper().label == "rti[2,1,0]-raw" and SamplerSpec.paper().default_n_action_steps(8) == 1
    assert SamplerSpec.closed_loop().refresh == 16 and PRESETS["closed"]() == SamplerSpec.closed_loop()
    assert SamplerSpec.default().default_n_action_steps(8) == 8
    with pytest.raises(ValueError, match="only apply to the rti sampler"):
        SamplerSpec("ddpm", guess="raw")
    assert SamplerSpec.from_dict(SamplerSpec("ddim", 3).to_dict()) == SamplerSpec("ddim", 3)
    old = {"kind": "ddpm", "rti_steps": [2, 1, 0], "guess": "raw", "execute": "one"}  # a record from before
    assert SamplerSpec.from_dict(old) == SamplerSpec("ddpm")
    with pytest.raises(ValueError, match="unknown sampler field"):
        SamplerSpec.from_dict({"kind": "rti", "temperature": 1})


def test_eval_prints_the_resolved_label_with_the_clip(tmp_path):
    from rtidp.model.checkpoint import save_policy

    ckpt = tmp_path / "grip.safetensors"
    save_policy(ckpt, _gripper_policy())
    out = subprocess.run([sys.executable, "-m", "rtidp.cli", "eval", "--checkpoint", str(ckpt), "--sampler", "rti",
                          "--episodes", "1", "--workers", "1", "--max-steps", "2"], capture_output=True, text=True)
    assert "sampler: rti[30,15,7,3,0]-renoise,clip10,chunk" in out.stdout, out.stdout + out.stderr
