"""The function every sampler calls: the epsilon network."""

from __future__ import annotations

from typing import Callable

import torch

EpsFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
"""eps(sample (B, T, A), timestep (scalar long tensor), global_cond (B, C)) -> predicted noise (B, T, A)."""
