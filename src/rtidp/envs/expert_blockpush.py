"""A scripted multimodal oracle for BlockPush: both blocks pushed into the two targets, one after the other.

Each episode draws, from its own generator, which block goes first and which target each block goes to (the
four combinations equally likely, as DP's oracle draws them), and a `PushStyle` (speed, push offset, smooth
action noise) so demonstrations differ. It acts on the 16-d observation alone, steering the effector *target*
(what the delta action moves): around a block to a point behind it on the line from the target, then through
the block's centre towards the target, re-approaching whenever the block has slid off that line; after the
first delivery it backs away and goes for the second block.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rtidp.envs.blockpush_task import BLOCK_XY, EFFECTOR_TARGET_XY, TARGET_XY

CLEAR = 0.055  # effector-centre clearance kept from a block's centre while going around it (m)
BEHIND = 0.045  # the approach point's distance behind a block's centre (m)
DONE = 0.015  # a block this close to its target's centre is delivered (the env's tolerance is 0.05)
CONTROL_DT = 0.1


@dataclass(frozen=True)
class PushStyle:
    """How one demonstration is performed."""

    speed: float  # m/s while moving freely
    push_speed: float  # m/s while pushing
    lateral_gain: float  # how hard the push steers back onto the block's centre line
    noise: float  # std of the smoothed action noise (m per step)
    noise_smooth: float  # low-pass coefficient of that noise

    @staticmethod
    def draw(rng: np.random.Generator) -> "PushStyle":
        return PushStyle(speed=float(rng.uniform(0.22, 0.32)), push_speed=float(rng.uniform(0.1, 0.18)),
                         lateral_gain=float(rng.uniform(0.6, 1.0)), noise=float(rng.uniform(0.0, 0.004)),
                         noise_smooth=float(rng.uniform(0.5, 0.8)))


ORDERS = (((0, 0), (1, 1)), ((0, 1), (1, 0)), ((1, 0), (0, 1)), ((1, 1), (0, 0)))
"""(first block, its target), (second block, its target): DP's four modes."""


def crosses(start: np.ndarray, end: np.ndarray, centre: np.ndarray) -> bool:
    """The segment start -> end passes within CLEAR of `centre` before its end."""
    d = end - start
    n2 = float(d @ d)
    if n2 < 1e-12:
        return False
    s = float(np.clip((centre - start) @ d / n2, 0.0, 1.0))
    return s < 0.95 and float(np.linalg.norm(start + s * d - centre)) < CLEAR


def unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-9 else np.zeros_like(v)


class BlockPushOracle:
    """Call `act(obs)` once per step from the episode's first observation; `order` is the episode's mode."""

    def __init__(self, rng: np.random.Generator, style: PushStyle | None = None) -> None:
        self.rng = rng
        self.order = ORDERS[int(rng.integers(len(ORDERS)))]
        self.style = style or PushStyle.draw(rng)
        self.stage = 0  # index into order; 2: both delivered
        self.phase = "approach"
        self.retreat_steps = 0
        self._noise = np.zeros(2)

    def act(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        ee = obs[EFFECTOR_TARGET_XY]
        if self.stage < 2:
            block, target = self.order[self.stage]
            if np.linalg.norm(obs[BLOCK_XY[block]] - obs[TARGET_XY[target]]) < DONE:
                self.stage += 1
                self.phase, self.retreat_steps = "retreat", 0
        if self.stage >= 2:
            return self._move(ee, ee, 0.0)
        block, target = self.order[self.stage]
        b, t = obs[BLOCK_XY[block]], obs[TARGET_XY[target]]
        other = obs[BLOCK_XY[1 - block]]
        u = unit(t - b)
        if self.phase == "retreat":  # back away from the block just delivered
            self.retreat_steps += 1
            if self.retreat_steps >= 4:
                self.phase = "approach"
            done_block = obs[BLOCK_XY[self.order[self.stage - 1][0]]]
            return self._move(ee, ee + 0.05 * unit(ee - done_block), self.style.speed)
        rel = ee - b
        along, lateral = float(rel @ u), rel - float(rel @ u) * u
        if self.phase == "push":
            if along > -0.02 or np.linalg.norm(lateral) > 0.02:  # the block slid off the push line
                self.phase = "approach"
            else:
                speed = self.style.push_speed * (1.0 if np.linalg.norm(t - b) > 0.03 else 0.6)  # slower near the target
                goal = ee + u * speed * CONTROL_DT - self.style.lateral_gain * lateral
                return self._move(ee, goal, speed)
        behind = b - BEHIND * u
        if np.linalg.norm(ee - behind) < 0.008:
            self.phase = "push"
            return self._move(ee, ee + u * self.style.push_speed * CONTROL_DT, self.style.push_speed)
        return self._move(ee, self._waypoint(ee, b, u, other), self.style.speed)

    @staticmethod
    def _waypoint(ee: np.ndarray, block: np.ndarray, u: np.ndarray, other: np.ndarray) -> np.ndarray:
        """Where to head for the point behind `block` (against its push direction `u`): straight there, or round the
        block on a circle when the straight way would cross it, and beside `other` when the way passes it."""
        goal = block - BEHIND * u
        if crosses(ee, goal, block):
            r = ee - block
            here, there = np.arctan2(r[1], r[0]), np.arctan2(-u[1], -u[0])
            turn = (there - here + np.pi) % (2 * np.pi) - np.pi
            a = here + np.sign(turn) * min(abs(turn), 0.6)
            goal = block + (CLEAR + 0.01) * np.array([np.cos(a), np.sin(a)])
        if crosses(ee, goal, other):
            d = unit(goal - ee)
            perp = np.array([-d[1], d[0]])
            side = 1.0 if float((ee - other) @ perp) >= 0 else -1.0
            goal = other + side * (CLEAR + 0.015) * perp
        return goal

    def _move(self, ee: np.ndarray, goal: np.ndarray, speed: float) -> np.ndarray:
        s = self.style
        delta = goal - ee
        cap = speed * CONTROL_DT
        n = float(np.linalg.norm(delta))
        if n > cap:
            delta = delta * cap / n
        self._noise = s.noise_smooth * self._noise + (1 - s.noise_smooth) * self.rng.normal(0.0, s.noise, 2)
        return (delta + self._noise).astype(np.float32)
