"""Push-T image frames as the policies take them: DP's (3, 96, 96) in [0, 1], and the flat observation layout."""

from __future__ import annotations

import numpy as np

IMAGE_SIZE = 96
AGENT_POS_DIM = 2
FLAT_OBS_DIM = AGENT_POS_DIM + 3 * IMAGE_SIZE * IMAGE_SIZE  # a pusht_image policy's model.obs_dim (27650)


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
    out = np.empty((len(img), FLAT_OBS_DIM), dtype=np.float32)
    out[:, :AGENT_POS_DIM] = agent_pos
    for i in range(0, len(img), 4096):
        chunk = img[i : i + 4096]
        out[i : i + len(chunk), AGENT_POS_DIM:] = dataset_image(chunk).reshape(len(chunk), -1)
    return out
