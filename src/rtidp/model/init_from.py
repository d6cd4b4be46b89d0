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
    """The DP's state dict mapped onto `student`'s network (method dp, sdp or cp; same sizes otherwise)."""
    src = dp.model.state_dict()
    if dp.method != "dp":
        raise ValueError(f"networks start from a DP checkpoint, got method {dp.method!r}")
    if student.cfg.vision.encoder or dp.cfg.vision.encoder:
        raise ValueError("starting an SDP/CP network from a DP is built for low-dimensional policies only (an image "
                         "policy's encoder is not carried over)")
    if (dp.cfg.model, dp.cfg.noise) != (student.cfg.model, student.cfg.noise):
        raise ValueError("the DP checkpoint's model or noise config differs from the new policy's")
    method = student.method
    out: dict[str, torch.Tensor] = {}
    dsed = student.cfg.model.diffusion_step_embed_dim
    for k, v in src.items():
        if method == "sdp" and k.startswith("diffusion_step_encoder."):
            i, rest = k.split(".")[1:]
            if i == "1" and rest == "weight":
                v = (v / student.horizon).repeat(1, student.horizon)
            k = f"diffusion_step_encoder.{int(i) + 2}.{rest}"
        elif method == "cp" and k.endswith("cond_encoder.1.weight"):
            v = torch.cat([v[:, :dsed], torch.zeros(v.shape[0], dsed, dtype=v.dtype), v[:, dsed:]], dim=1)
        elif method == "cp" and k.startswith(f"final_conv.{len(student.model.final_conv) - 1}."):
            v = -v  # F = -eps: the student's clean estimate is the teacher's at small sigma
        out[k] = v
    return out


def init_from_dp(student: DiffusionPolicy, dp: DiffusionPolicy) -> None:
    """Load the DP's network (mapped) and normalisers into `student`."""
    student.model.load_state_dict(dp_weights_for(student, dp))
    student.obs_normalizer.load_state_dict(dp.obs_normalizer.state_dict())
    student.action_normalizer.load_state_dict(dp.action_normalizer.state_dict())
