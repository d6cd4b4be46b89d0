"""How an action chunk is denoised: cold (FullSampler) or warm-started from the previous chunk (WarmStart).

Both are stateless; the closed-loop state (previous chunk, executed actions, resets) lives in
rtidp.control.RTIController. The offline analyses in rtidp.theory step the same schedulers directly.
The package imports its modules on first use, so `rtidp.sampling.names` (plain data) stays light.
"""

from __future__ import annotations

from typing import Any

__all__ = ["EpsFn", "FullSampler", "WarmStart"]
_LAZY = {"EpsFn": "rtidp.sampling.base", "FullSampler": "rtidp.sampling.full", "WarmStart": "rtidp.sampling.rti"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'rtidp.sampling' has no attribute {name!r}")
