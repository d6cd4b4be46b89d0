"""Where compiled artefacts and measured choices are kept, and the digest of a policy's weights that keys them."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from rtidp.model.policy import DiffusionPolicy
    from rtidp.sampling.flow import FlowWarm
    from rtidp.sampling.rti import WarmStart

CACHE_ENV = "RTIDP_CACHE"


def cache_dir() -> Path:
    """Where compiled graphs are kept: $RTIDP_CACHE, else ~/.cache/rtidp/compiled."""
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "rtidp" / "compiled")


_DIGESTS: dict[int, tuple[tuple[tuple[int, int], ...], str]] = {}


def weights_digest(policy: "DiffusionPolicy") -> str:
    """A digest of the policy's weights and buffers (names and bytes); remembered per policy until a tensor changes
    (its storage or its in-place version counter), so the backends built at start-up hash the weights once."""
    state = sorted(policy.state_dict().items())
    seen = tuple((t.data_ptr(), t._version) for _, t in state)
    if (hit := _DIGESTS.get(id(policy))) is not None and hit[0] == seen:
        return hit[1]
    h = hashlib.sha256()
    for name, t in state:
        h.update(name.encode())
        h.update(t.detach().contiguous().cpu().numpy().tobytes())
    _DIGESTS[id(policy)] = (seen, h.hexdigest())
    return h.hexdigest()


def cache_key(weights: str, policy: "DiffusionPolicy", what: dict[str, Any]) -> str:
    """A digest of the weights' digest, the noise schedule, what is compiled and the torch version."""
    text = json.dumps({"weights": weights, "noise": repr(policy.cfg.noise), "torch": torch.__version__, **what},
                      sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def warm_fields(warm: "WarmStart | FlowWarm") -> dict[str, Any]:
    """What a compiled warm step depends on besides the weights and the schedule."""
    fields = {"steps": warm.steps, "guess": warm.guess_mode, "tail": warm.tail, "clip": warm.clip_factor,
              "dims": warm.discrete_dims}
    solver = getattr(warm, "solver", None)  # RTI-flow's ODE solver (a DDPM warm start has none: its keys unchanged)
    return fields if solver is None else {**fields, "solver": solver}
