"""LeRobot image Diffusion Policies (one camera, `observation.image`, as gym-pusht's `pixels_agent_pos`) on rtidp's
image encoder.

LeRobot 0.4.4's DiffusionRgbEncoder is torchvision's ResNet-18 without its pooling and classifier, BatchNorm replaced
by GroupNorm (channels // 16 groups) when `use_group_norm`, a centre crop to `crop_shape` at evaluation, a
SpatialSoftmax to `spatial_softmax_num_keypoints` (x, y) keypoints and a linear layer to 2 x keypoints features
followed by a ReLU. That is rtidp's `resnet18_gn` trunk (rtidp.model.vision) with `num_kp` keypoints and `out_relu`;
this module maps LeRobot's config onto a VisionConfig and its parameter names onto rtidp's. LeRobot conditions each
observation step on [state, image features], rtidp's ObsEncoder order [low-dim values, image features].
"""

from __future__ import annotations

import re

import torch

from rtidp.config import VisionConfig
from rtidp.interop.fields import Fields
from rtidp.model.checkpoint import CheckpointError

IMAGE = "observation.image"
NORM_EPS = 1e-8  # LeRobot's normalizer eps
ENCODER_PREFIXES = ("diffusion.rgb_encoder.0.", "diffusion.rgb_encoder.")  # per-camera (a ModuleList of one) / shared
RESNET_STAGES = 4  # torchvision's layer1..layer4 are backbone.4..7, two BasicBlocks each (rtidp: trunk.4..11, flat)


class UnsupportedImagePolicy(CheckpointError):
    """An image folder whose encoder rtidp does not reproduce (named in the message)."""


def vision_config(f: Fields, lowdim_dim: int, image_shape: tuple[int, int, int]) -> VisionConfig:
    """rtidp's VisionConfig for a LeRobot DiffusionConfig (fields read from config.json, each named in errors)."""
    where = f.where
    backbone = f.str("vision_backbone", "resnet18")
    if backbone != "resnet18":
        raise UnsupportedImagePolicy(f"{where}: config field 'vision_backbone' is {backbone!r}; rtidp has LeRobot's "
                                     "'resnet18' encoder only")
    if not f.bool("use_group_norm", True):
        raise UnsupportedImagePolicy(f"{where}: config field 'use_group_norm' is false; rtidp's ResNet-18 has GroupNorm "
                                     "only (LeRobot's default, and its diffusion_pusht)")
    if f.d.get("resize_shape") is not None:
        raise UnsupportedImagePolicy(f"{where}: config field 'resize_shape' is set; rtidp does not resize images")
    _, h, w = image_shape
    crop = f.d.get("crop_shape")
    if crop is None:
        if h != w:
            raise UnsupportedImagePolicy(f"{where}: images {h}x{w} without a crop_shape; rtidp's encoder takes square ones")
        side = h
    else:
        crop = f.ints("crop_shape")
        if len(crop) != 2 or crop[0] != crop[1] or not 8 <= crop[0] <= min(h, w) or (h - crop[0]) % 2 or (w - crop[1]) % 2:
            raise UnsupportedImagePolicy(f"{where}: config field 'crop_shape' {list(crop)} must be square, fit the "
                                         f"{h}x{w} image and leave an even margin (torchvision's and rtidp's centre "
                                         "crops then agree)")
        side = crop[0]
    kp = f.int("spatial_softmax_num_keypoints", 32)
    return VisionConfig(encoder="resnet18_gn", lowdim_dim=lowdim_dim, image_shape=image_shape, crop=side,
                        feature_dim=2 * kp, num_kp=kp, out_relu=True)


def encoder_key(key: str) -> str | None:
    """rtidp's ObsEncoder name of a LeRobot `diffusion.rgb_encoder.*` parameter; None for the SpatialSoftmax's
    coordinate grid (a buffer LeRobot stores, which rtidp computes: the same [-1, 1] grid)."""
    prefix = next(p for p in ENCODER_PREFIXES if key.startswith(p))
    k = key[len(prefix):]
    if k == "pool.pos_grid":
        return None
    m = re.fullmatch(r"backbone\.(\d+)\.(\d+)\.(.+)", k)
    if m and 4 <= int(m.group(1)) < 4 + RESNET_STAGES:
        k = f"backbone.{4 + 2 * (int(m.group(1)) - 4) + int(m.group(2))}.{m.group(3)}"
    k = re.sub(r"^backbone\.", "trunk.", k)
    return "encoder." + re.sub(r"^out\.", "linear.", k)


def encoder_weights(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The image encoder's weights of a LeRobot model.safetensors under rtidp's ObsEncoder names."""
    named = {encoder_key(k): v for k, v in tensors.items() if k.startswith(ENCODER_PREFIXES[1])}
    return {k: v for k, v in named.items() if k is not None}


def image_affine(stats: dict[str, dict[str, torch.Tensor]], mode: str, image_shape: tuple[int, int, int],
                 path: object) -> tuple[torch.Tensor, torch.Tensor]:
    """(scale, offset) over the flat (C*H*W) image equal to LeRobot's per-channel normalisation of `observation.image`
    (statistics of shape (C, 1, 1) or (C,)); no statistics or IDENTITY: unchanged pixels in [0, 1]."""
    c, h, w = image_shape
    s = stats.get(IMAGE)
    if mode == "IDENTITY" or not s:
        return torch.ones(c * h * w), torch.zeros(c * h * w)
    need = {"MEAN_STD": ("mean", "std"), "MIN_MAX": ("min", "max")}.get(mode)
    if need is None:
        raise UnsupportedImagePolicy(f"{path}: normalisation mode {mode!r} of {IMAGE!r} is not supported")
    if any(k not in s or s[k].numel() != c for k in need):
        raise CheckpointError(f"{path}: {mode} normalisation of {IMAGE!r} needs per-channel {' and '.join(need)} "
                              f"statistics ({c} values each), got {({k: tuple(v.shape) for k, v in s.items()})}")
    a, b = (s[k].reshape(c, 1).float() for k in need)
    if mode == "MEAN_STD":
        scale, offset = 1.0 / (b + NORM_EPS), -a / (b + NORM_EPS)
    else:
        rng = b - a
        scale = 2.0 / torch.where(rng == 0, torch.full_like(rng, NORM_EPS), rng)
        offset = -a * scale - 1.0
    return scale.expand(c, h * w).reshape(-1), offset.expand(c, h * w).reshape(-1)
