"""rtidp: Real-Time Iteration for Diffusion Policy.

`from rtidp import RTIController, SamplerSpec, load_policy_any` are the entry points; they are imported on first use, so
`import rtidp` (and the CLI's --help) stays light. Importing the package registers the built-in policy kinds
(rtidp.kinds: light, no torch), so every config file's kind is known wherever one is read.
"""

from __future__ import annotations

from typing import Any

import rtidp.kinds  # noqa: F401  (registers dp, sdp, cp)

__version__ = "0.1.0"
__all__ = ["RTIController", "SamplerSpec", "load_policy", "load_policy_any", "PRESETS"]

_LAZY = {
    "RTIController": "rtidp.control.controller",
    "SamplerSpec": "rtidp.sampling.factory",
    "PRESETS": "rtidp.sampling.factory",
    "load_policy": "rtidp.model.checkpoint",
    "load_policy_any": "rtidp.interop",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'rtidp' has no attribute {name!r}")
