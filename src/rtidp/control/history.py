"""Per-environment window of the last To observations, as Diffusion Policy's MultiStepWrapper keeps it."""

from __future__ import annotations

import torch


class ObsWindow:
    """A (B, To, O) window of recent observations; a reset environment's next observation fills its window."""

    def __init__(self, n_obs_steps: int) -> None:
        if isinstance(n_obs_steps, bool) or not isinstance(n_obs_steps, int) or n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be a positive integer, got {n_obs_steps!r}")
        self.n_obs_steps = n_obs_steps
        self.buf: torch.Tensor | None = None
        self.fill: torch.Tensor | None = None  # (B,) bool: the next observation fills the whole window

    @property
    def n_envs(self) -> int | None:
        return None if self.buf is None else self.buf.shape[0]

    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Forget every environment (mask None: the batch size may change too) or those where `mask` is True."""
        if mask is None or self.buf is None:
            self.buf = self.fill = None
        else:
            self.fill = self.fill | mask.to(self.fill.device)  # type: ignore[operator]

    def push(self, obs: torch.Tensor) -> torch.Tensor:
        """Append the newest (B, O) observation; returns the (B, To, O) window (a new tensor each call)."""
        if self.buf is None or self.fill is None:
            self.buf = obs[:, None].repeat(1, self.n_obs_steps, 1)
            self.fill = torch.zeros(obs.shape[0], dtype=torch.bool, device=obs.device)
            return self.buf
        if obs.shape != (self.buf.shape[0], self.buf.shape[2]):
            raise ValueError(
                f"observation batch has shape {tuple(obs.shape)} but the controller holds {self.buf.shape[0]} "
                f"environments of {self.buf.shape[2]} dims; call reset() without a mask to start a new batch"
            )
        buf = torch.cat([self.buf[:, 1:], obs[:, None].to(self.buf.dtype)], dim=1)
        if self.fill.any():
            buf[self.fill] = obs[self.fill][:, None].to(buf.dtype)
            self.fill = torch.zeros_like(self.fill)
        self.buf = buf
        return buf
