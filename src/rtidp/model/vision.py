"""Image encoders for image-based policies (Push-T image), trained from scratch: no downloadable weights here.

`resnet18_gn` is Diffusion Policy's recipe (robomimic's VisualCore: a ResNet-18 trunk, BatchNorm replaced by GroupNorm
with channels // 16 groups, spatial-softmax pooling to 32 keypoints, a linear layer to 64 features), on 84x84 crops
of the 96x96 frames; `small_cnn` is a four-layer stand-in for CPU budgets. Both map (N, 3, H, W) images to
(N, feature_dim). `scripts/image_encoder_timing.py` measures their training cost here. `ObsEncoder` turns a policy's
flat normalised observations (low-dim values, then the image in [-1, 1] as DP normalises it) into conditioning.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from rtidp.config import VisionConfig


def _gn(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(channels // 16, channels)


class BasicBlock(nn.Module):
    """ResNet's two 3x3 convolutions with a residual connection (GroupNorm in place of BatchNorm)."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = _gn(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = _gn(c_out)
        self.downsample = (nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _gn(c_out))
                           if stride != 1 or c_in != c_out else nn.Identity())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(out)) + self.downsample(x))


class SpatialSoftmax(nn.Module):
    """Expected 2-d position of each of `num_kp` learned keypoint maps (robomimic's SpatialSoftmax): (N, 2 num_kp)."""

    def __init__(self, channels: int, num_kp: int = 32) -> None:
        super().__init__()
        self.nets = nn.Conv2d(channels, num_kp, 1)
        self.num_kp = num_kp

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        att = torch.softmax(self.nets(x).flatten(2), dim=-1)  # (N, K, H*W)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h, device=x.device), torch.linspace(-1, 1, w, device=x.device),
                                indexing="ij")
        pos = torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1).to(att.dtype)  # (H*W, 2)
        return (att @ pos).flatten(1)


class ImageEncoder(nn.Module):
    """trunk -> spatial softmax -> linear (-> ReLU if out_relu, as LeRobot's DiffusionRgbEncoder):
    (N, 3, H, W) in [0, 1] -> (N, feature_dim)."""

    def __init__(self, trunk: nn.Module, trunk_channels: int, feature_dim: int = 64, num_kp: int = 32,
                 out_relu: bool = False) -> None:
        super().__init__()
        self.trunk = trunk
        self.pool = SpatialSoftmax(trunk_channels, num_kp)
        self.linear = nn.Linear(2 * num_kp, feature_dim)
        self.feature_dim = feature_dim
        self.out_relu = out_relu

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.ndim != 4 or image.shape[1] != 3:
            raise ValueError(f"images must be (N, 3, H, W), got {tuple(image.shape)}")
        out = self.linear(self.pool(self.trunk(image)))
        return F.relu(out) if self.out_relu else out


def resnet18_gn(feature_dim: int = 64, num_kp: int = 32, out_relu: bool = False) -> ImageEncoder:
    """Diffusion Policy's image encoder (ResNet-18 trunk with GroupNorm, spatial softmax, 64 features); LeRobot's
    (rtidp.interop.lerobot_image) is the same trunk, 2 num_kp features and a ReLU."""
    layers: list[nn.Module] = [nn.Conv2d(3, 64, 7, 2, 3, bias=False), _gn(64), nn.ReLU(), nn.MaxPool2d(3, 2, 1)]
    c = 64
    for c_out, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
        layers += [BasicBlock(c, c_out, stride), BasicBlock(c_out, c_out, 1)]
        c = c_out
    return ImageEncoder(nn.Sequential(*layers), 512, feature_dim, num_kp, out_relu)


def small_cnn(feature_dim: int = 64, width: int = 32, num_kp: int = 32, out_relu: bool = False) -> ImageEncoder:
    """Four 3x3 convolutions (stride 2, 1, 2, 1) with GroupNorm: a CPU-sized trunk under the same pooling."""
    w = width
    layers: list[nn.Module] = []
    for c_in, c_out, stride in ((3, w, 2), (w, w, 1), (w, 2 * w, 2), (2 * w, 2 * w, 1)):
        layers += [nn.Conv2d(c_in, c_out, 3, stride, 1), _gn(c_out), nn.ReLU()]
    return ImageEncoder(nn.Sequential(*layers), 2 * w, feature_dim, num_kp, out_relu)


def random_crop(image: torch.Tensor, size: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """One random size x size crop per image of (N, C, H, W) (training); `center_crop` at evaluation."""
    n, _, h, w = image.shape
    top = torch.randint(0, h - size + 1, (n,), generator=generator)
    left = torch.randint(0, w - size + 1, (n,), generator=generator)
    return torch.stack([image[i, :, t:t + size, l:l + size] for i, (t, l) in enumerate(zip(top.tolist(), left.tolist()))])


def center_crop(image: torch.Tensor, size: int) -> torch.Tensor:
    h, w = image.shape[-2:]
    t, l = (h - size) // 2, (w - size) // 2
    return image[..., t:t + size, l:l + size]


def make_encoder(cfg: VisionConfig) -> ImageEncoder:
    if cfg.encoder == "resnet18_gn":
        return resnet18_gn(cfg.feature_dim, cfg.num_kp, cfg.out_relu)
    if cfg.encoder == "small_cnn":
        return small_cnn(cfg.feature_dim, cfg.width, cfg.num_kp, cfg.out_relu)
    raise ValueError(f"unknown image encoder {cfg.encoder!r}")


class ObsEncoder(nn.Module):
    """Flat normalised observations (N, lowdim + C*H*W) -> (N, lowdim + feature_dim): the low-dim values as they
    are, beside the features of the image's crop (random in training when a generator-driven crop is asked for,
    centred otherwise, as DP's CropRandomizer)."""

    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = make_encoder(cfg)

    def forward(self, nobs: torch.Tensor, random: bool = False, generator: torch.Generator | None = None) -> torch.Tensor:
        c = self.cfg
        low, img = nobs[:, : c.lowdim_dim], nobs[:, c.lowdim_dim :].reshape(-1, *c.image_shape)
        img = random_crop(img, c.crop, generator) if random else center_crop(img, c.crop)
        return torch.cat([low, self.encoder(img)], dim=-1)
