"""Push-T image frames as the policies take them: DP's (3, 96, 96) in [0, 1], and the flat observation layout."""

from __future__ import annotations

import numpy as np

IMAGE_SIZE = 96


def dataset_image(img: np.ndarray) -> np.ndarray:
    """A `data/img` frame (96, 96, 3) in 0..255 as the policy's image (3, 96, 96) in [0, 1] (DP's conversion)."""
    img = np.asarray(img, dtype=np.float32)
    if img.shape[-3:] != (IMAGE_SIZE, IMAGE_SIZE, 3):
        raise ValueError(f"expected frames (..., {IMAGE_SIZE}, {IMAGE_SIZE}, 3), got {img.shape}")
    return np.moveaxis(img, -1, -3) / 255.0


def flat_image_obs(img: np.ndarray, agent_pos: np.ndarray) -> np.ndarray:
    """Frames (N, 96, 96, 3) in 0..255 and positions (N, 2) as the policies' flat observation (N, 2 + 3*96*96):
    the agent position first, then the image in [0, 1] (channels first), float32. Written in slices to keep the
    dataset's peak memory near its float32 size."""
    out = np.empty((len(img), agent_pos.shape[-1] + 3 * IMAGE_SIZE * IMAGE_SIZE), dtype=np.float32)
    out[:, : agent_pos.shape[-1]] = agent_pos
    for i in range(0, len(img), 4096):
        out[i : i + 4096, agent_pos.shape[-1] :] = dataset_image(img[i : i + 4096]).reshape(len(img[i : i + 4096]), -1)
    return out
