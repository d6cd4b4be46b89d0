"""Diffusion Policy's CNN noise-prediction network (Chi et al., ConditionalUnet1D).

Module and parameter names follow diffusion_policy's state dict exactly, so its checkpoints map onto
this module one to one.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from rtidp.config import ModelConfig


FINAL_GROUPS = 8  # GroupNorm groups of the final conv block in Chi et al.'s code (its Conv1dBlock default)


class SinusoidalPosEmb(nn.Module):
    """Transformer-style sinusoidal embedding of the diffusion step."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=x.device) * -(math.log(10000) / (half - 1)))
        emb = x[:, None].to(freqs.dtype) * freqs[None, :]
        return torch.cat((emb.sin(), emb.cos()), dim=-1)


class _FlattenSteps(nn.Module):
    """(B, T) per-position steps -> (B*T,); stands where SDP's code has einops' Rearrange('b t -> (b t)')."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.reshape(-1)


class _JoinPositions(nn.Module):
    """(B*T, D) -> (B, T*D); SDP's Rearrange('(b t) d -> b (t d)')."""

    def __init__(self, horizon: int) -> None:
        super().__init__()
        self.horizon = horizon

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.reshape(-1, self.horizon * x.shape[-1])


TIME_CONDS = ("step", "per_position", "step_stop")
"""How the network sees diffusion time. step: one timestep per sample (Chi et al.); per_position: one per horizon
position, embedded and flattened into one vector (Streaming Diffusion Policy's network); step_stop: a timestep and
a stop time, both embedded by the one encoder and concatenated (Consistency Policy's CTM student)."""


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int = 8) -> None:
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_channels),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class _Unsqueeze(nn.Module):
    """(B, C) -> (B, C, 1); stands where diffusion_policy has einops' Rearrange (no parameters)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.unsqueeze(-1)


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks with FiLM conditioning in between and a residual connection."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        cond_dim: int,
        kernel_size: int = 3,
        n_groups: int = 8,
        cond_predict_scale: bool = True,
    ) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(
            [
                Conv1dBlock(in_channels, out_channels, kernel_size, n_groups),
                Conv1dBlock(out_channels, out_channels, kernel_size, n_groups),
            ]
        )
        self.cond_predict_scale = cond_predict_scale
        self.out_channels = out_channels
        cond_channels = out_channels * 2 if cond_predict_scale else out_channels
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, cond_channels), _Unsqueeze())
        self.residual_conv = (
            nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()
        )

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.blocks[0](x)
        embed = self.cond_encoder(cond)
        if self.cond_predict_scale:
            embed = embed.reshape(embed.shape[0], 2, self.out_channels, 1)
            out = embed[:, 0] * out + embed[:, 1]
        else:
            out = out + embed
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class Downsample1d(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.conv = nn.Conv1d(dim, dim, 3, 2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class Upsample1d(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.conv = nn.ConvTranspose1d(dim, dim, 4, 2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class ConditionalUnet1D(nn.Module):
    """eps(sample (B, T, action_dim), timestep (B,) or scalar, global_cond (B, cond)) -> (B, T, action_dim)."""

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        diffusion_step_embed_dim: int = 256,
        down_dims: tuple[int, ...] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        cond_predict_scale: bool = True,
        time_cond: str = "step",
        horizon: int | None = None,
    ) -> None:
        super().__init__()
        if time_cond not in TIME_CONDS:
            raise ValueError(f"time_cond must be one of {TIME_CONDS}, got {time_cond!r}")
        if time_cond == "per_position" and not horizon:
            raise ValueError("time_cond 'per_position' needs the horizon (the flattened embedding's length)")
        self.time_cond = time_cond
        all_dims = [input_dim, *down_dims]
        start_dim = down_dims[0]
        dsed = diffusion_step_embed_dim
        if time_cond == "per_position":  # module indices as SDP's code, so its state dicts map one to one
            self.diffusion_step_encoder = nn.Sequential(
                _FlattenSteps(), SinusoidalPosEmb(dsed), _JoinPositions(int(horizon)),  # type: ignore[arg-type]
                nn.Linear(int(horizon) * dsed, dsed * 4), nn.Mish(), nn.Linear(dsed * 4, dsed),  # type: ignore[arg-type]
            )
        else:
            self.diffusion_step_encoder = nn.Sequential(
                SinusoidalPosEmb(dsed), nn.Linear(dsed, dsed * 4), nn.Mish(), nn.Linear(dsed * 4, dsed)
            )
        cond_dim = dsed * (2 if time_cond == "step_stop" else 1) + global_cond_dim
        in_out = list(zip(all_dims[:-1], all_dims[1:]))

        def block(a: int, b: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(a, b, cond_dim, kernel_size, n_groups, cond_predict_scale)

        mid = all_dims[-1]
        self.mid_modules = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.down_modules = nn.ModuleList()
        for i, (d_in, d_out) in enumerate(in_out):
            last = i >= len(in_out) - 1
            self.down_modules.append(
                nn.ModuleList([block(d_in, d_out), block(d_out, d_out), nn.Identity() if last else Downsample1d(d_out)])
            )
        self.up_modules = nn.ModuleList()
        for d_in, d_out in reversed(in_out[1:]):
            self.up_modules.append(nn.ModuleList([block(d_out * 2, d_in), block(d_in, d_in), Upsample1d(d_in)]))
        self.final_conv = nn.Sequential(  # 8 groups whatever n_groups says, as diffusion_policy and LeRobot build it
            Conv1dBlock(start_dim, start_dim, kernel_size, FINAL_GROUPS), nn.Conv1d(start_dim, input_dim, 1)
        )

    @classmethod
    def from_config(cls, cfg: ModelConfig, n_obs_steps: int, time_cond: str = "step",
                    horizon: int | None = None, cond_dim_per_step: int | None = None) -> "ConditionalUnet1D":
        """The network of `cfg`; `cond_dim_per_step` (default obs_dim) is what each observed step contributes to the
        global conditioning (an image policy's low-dim values + image features)."""
        inpaint = not cfg.obs_as_global_cond
        return cls(
            time_cond=time_cond,
            horizon=horizon,
            input_dim=cfg.action_dim + cfg.obs_dim if inpaint else cfg.action_dim,
            global_cond_dim=0 if inpaint else (cond_dim_per_step or cfg.obs_dim) * n_obs_steps,
            diffusion_step_embed_dim=cfg.diffusion_step_embed_dim,
            down_dims=tuple(cfg.down_dims),
            kernel_size=cfg.kernel_size,
            n_groups=cfg.n_groups,
            cond_predict_scale=cfg.cond_predict_scale,
        )

    def _embed(self, timestep: torch.Tensor | int, sample: torch.Tensor) -> torch.Tensor:
        """The time embedding (B, dsed): of one step per sample, or of a (B, T) step per position (per_position)."""
        enc = self.diffusion_step_encoder  # the sinusoidal embedding is float32; the layers after it take the sample's dtype
        if self.time_cond == "per_position":
            t = torch.as_tensor(timestep, device=sample.device)
            if t.ndim < 2:
                t = t.reshape(-1, 1).expand(sample.shape[0], sample.shape[1])
            return enc[3:](enc[2](enc[1](enc[0](t))).to(sample.dtype))
        if not torch.is_tensor(timestep):
            timestep = torch.tensor([timestep], dtype=torch.long, device=sample.device)
        elif timestep.ndim == 0:
            timestep = timestep[None].to(sample.device)
        timestep = timestep.expand(sample.shape[0])
        return enc[1:](enc[0](timestep).to(sample.dtype))

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor | int, global_cond: torch.Tensor | None = None,
                stop: torch.Tensor | int | None = None) -> torch.Tensor:
        """stop: the CTM student's stop time (time_cond 'step_stop' only)."""
        x = sample.transpose(1, 2)
        feature = self._embed(timestep, sample)
        if self.time_cond == "step_stop":
            if stop is None:
                raise ValueError("a 'step_stop' network needs the stop time")
            feature = torch.cat([feature, self._embed(stop, sample)], dim=-1)
        if global_cond is not None:
            feature = torch.cat([feature, global_cond], dim=-1)
        skips = []
        for resnet, resnet2, down in self.down_modules:
            x = resnet2(resnet(x, feature), feature)
            skips.append(x)
            x = down(x)
        for m in self.mid_modules:
            x = m(x, feature)
        for resnet, resnet2, up in self.up_modules:
            x = torch.cat((x, skips.pop()), dim=1)
            x = up(resnet2(resnet(x, feature), feature))
        return self.final_conv(x).transpose(1, 2)
