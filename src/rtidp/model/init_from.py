"""Start an SDP or CP network from a trained DP's weights, so that it computes exactly the DP where the new time
inputs carry no new information.

SDP: the per-position embedding's first layer (horizon * dsed inputs) gets the DP's layer divided by the horizon in
every position's block, so a uniform level gives the DP's embedding. CP (CP's own warm start from its teacher): every
FiLM layer gets zero columns for the stop-time embedding, so the student starts as the teacher for any stop time.
"""

from __future__ import annotations

import torch

from rtidp.model.policy import DiffusionPolicy


def dp_weights_for(student: DiffusionPolicy, dp: DiffusionPolicy) -> dict[str, torch.Tensor]:
    """The DP's state dict mapped onto `student`'s network by its kind (PolicyKind.dp_weight; same sizes otherwise)."""
    src = dp.model.state_dict()
    if dp.kind.time_cond != "step" or dp.kind.embed_horizon(dp.cfg) is not None:
        raise ValueError(f"networks start from a DP checkpoint, got a {dp.method!r} policy")
    if student.cfg.vision.encoder or dp.cfg.vision.encoder:
        raise ValueError("starting an SDP/CP network from a DP is built for low-dimensional policies only (an image "
                         "policy's encoder is not carried over)")
    if (dp.cfg.model, dp.cfg.noise) != (student.cfg.model, student.cfg.noise):
        raise ValueError("the DP checkpoint's model or noise config differs from the new policy's")
    out: dict[str, torch.Tensor] = {}
    for k, v in src.items():
        k, v = student.kind.dp_weight(k, v, student)
        out[k] = v
    return out


def init_from_dp(student: DiffusionPolicy, dp: DiffusionPolicy) -> None:
    """Load the DP's network (mapped) and normalisers into `student`."""
    student.model.load_state_dict(dp_weights_for(student, dp))
    student.obs_normalizer.load_state_dict(dp.obs_normalizer.state_dict())
    student.action_normalizer.load_state_dict(dp.action_normalizer.state_dict())
