"""Policy kinds by registry (rtidp.kinds.base): Diffusion Policy, Streaming Diffusion Policy, Consistency Policy,
flow matching."""

from rtidp.kinds.base import KINDS, PolicyKind, get_kind, kind_of, register_kind, sampler_kinds
from rtidp.kinds import cp, dp, flow, sdp  # noqa: F401  (each registers itself)

__all__ = ["KINDS", "PolicyKind", "get_kind", "kind_of", "register_kind", "sampler_kinds"]
