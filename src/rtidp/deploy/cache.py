"""Where compiled artefacts and measured choices are kept, and the digest of a policy's weights that keys them."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rtidp.model.policy import DiffusionPolicy

CACHE_ENV = "RTIDP_CACHE"


def cache_dir() -> Path:
    """Where compiled graphs are kept: $RTIDP_CACHE, else ~/.cache/rtidp/compiled."""
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "rtidp" / "compiled")


def weights_digest(policy: "DiffusionPolicy") -> str:
    """A digest of the policy's weights and buffers (names and bytes)."""
    h = hashlib.sha256()
    for name, t in sorted(policy.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().contiguous().cpu().numpy().tobytes())
    return h.hexdigest()
