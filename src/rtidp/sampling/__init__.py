"""How an action chunk is denoised: cold (FullSampler) or warm-started from the previous chunk (WarmStart).

Both are stateless; the closed-loop state (previous chunk, executed actions, resets) lives in
rtidp.control.RTIController. The offline analyses in rtidp.theory step the same schedulers directly.
"""

from rtidp.sampling.base import EpsFn
from rtidp.sampling.full import FullSampler
from rtidp.sampling.rti import WarmStart

__all__ = ["EpsFn", "FullSampler", "WarmStart"]
