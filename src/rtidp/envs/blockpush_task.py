"""BlockPush's observation layout, its in-target test and the mode-switch measure: plain numpy, no pybullet.

Mode switches: how often the executed motion leaves one block for the other unfinished. The effector is
*engaged* with a block while its centre is within ENGAGE of the block's centre (about 2 cm from a face: touching
or about to push it). Each time the engaged block changes to the other one while the block left behind is not
inside a target, that is one mode switch. Moving on after a delivery (the task's second half) is not a switch;
dithering between the blocks, or abandoning one half-pushed, is. It needs only the 16-d observations, so a
recorded rollout or demonstration can be measured again (`count_switches`).
"""

from __future__ import annotations

import numpy as np

# the 16-d observation's fields, in Diffusion Policy's order
OBS_FIELDS = (("block_translation", 2), ("block_orientation", 1), ("block2_translation", 2), ("block2_orientation", 1),
              ("effector_translation", 2), ("effector_target_translation", 2), ("target_translation", 2),
              ("target_orientation", 1), ("target2_translation", 2), ("target2_orientation", 1))
BLOCK_XY, TARGET_XY = (slice(0, 2), slice(3, 5)), (slice(10, 12), slice(13, 15))
EFFECTOR_XY, EFFECTOR_TARGET_XY = slice(6, 8), slice(8, 10)
GOAL_TOLERANCE = 0.05  # block centre to target centre, metres (DP's multimodal goal_dist_tolerance)
ENGAGE = 0.045  # metres, effector centre to block centre
PYBULLET_MISSING = "task blockpush needs pybullet, which is not installed; install the optional extra: " \
                   "pip install -e \".[blockpush]\""


def in_target(obs: np.ndarray) -> list[int]:
    """For each block, the target within GOAL_TOLERANCE of it (the nearer one), or -1."""
    obs = np.asarray(obs, dtype=np.float64)
    out = []
    for b in BLOCK_XY:
        d = [float(np.linalg.norm(obs[b] - obs[t])) for t in TARGET_XY]
        out.append(int(np.argmin(d)) if min(d) < GOAL_TOLERANCE else -1)
    return out


class ModeTracker:
    """Feed it each observation; `switches` is the count so far, `sequence` the engaged blocks in order."""

    def __init__(self) -> None:
        self.engaged: int | None = None
        self.switches = 0
        self.sequence: list[int] = []

    def update(self, obs: np.ndarray) -> None:
        obs = np.asarray(obs, dtype=np.float64)
        dists = [float(np.linalg.norm(obs[b] - obs[EFFECTOR_XY])) for b in BLOCK_XY]
        near = int(np.argmin(dists))
        if dists[near] >= ENGAGE or near == self.engaged:
            return
        if self.engaged is not None and in_target(obs)[self.engaged] < 0:
            self.switches += 1
        self.engaged = near
        self.sequence.append(near)


def count_switches(observations: np.ndarray) -> int:
    """Mode switches of one episode's observations (T, 16)."""
    tracker = ModeTracker()
    for obs in observations:
        tracker.update(obs)
    return tracker.switches
