"""How the executed actions move: per-step change and jerk, over the episode and near the goal.

A diagnostic of fine alignment (why an episode stops at 0.90-0.95 coverage): a policy that replans every
step can dither between predictions, which shows as a large per-step change of the executed action
(|a_t - a_{t-1}|) and jerk (|a_t - 2 a_{t-1} + a_{t-2}|) where a smooth plan would have little of either.
"Near goal": the steps after the reward first reached NEAR_GOAL (Push-T: coverage 0.9 x 0.95).
"""

from __future__ import annotations

from typing import Any

import numpy as np

NEAR_GOAL = 0.9


class MotionTrace:
    """An EpisodeObserver recording each episode's executed actions and rewards."""

    def __init__(self, n: int) -> None:
        self.actions: list[list[np.ndarray]] = [[] for _ in range(n)]
        self.rewards: list[list[float]] = [[] for _ in range(n)]

    def start(self, i: int, obs: np.ndarray) -> None:
        self.actions[i], self.rewards[i] = [], []

    def step(self, i: int, action: np.ndarray, obs: np.ndarray, reward: float = 0.0) -> None:
        self.actions[i].append(np.asarray(action, dtype=np.float64).copy())
        self.rewards[i].append(float(reward))

    def finish(self, i: int, env: Any) -> None:
        pass

    def episode(self, i: int) -> dict[str, float | None]:
        """Mean per-step change and jerk (action units) over the episode and after the reward first hit NEAR_GOAL."""
        a = np.asarray(self.actions[i])
        r = np.asarray(self.rewards[i])
        out: dict[str, float | None] = {"change": None, "jerk": None, "near_change": None, "near_jerk": None,
                                        "near_steps": 0}
        if len(a) < 3:
            return out
        d1 = np.linalg.norm(np.diff(a, axis=0), axis=1)
        d2 = np.linalg.norm(np.diff(a, n=2, axis=0), axis=1)
        out["change"], out["jerk"] = float(d1.mean()), float(d2.mean())
        hit = np.nonzero(r >= NEAR_GOAL)[0]
        if len(hit) and len(a) - hit[0] >= 3:
            s = int(hit[0])
            out["near_change"] = float(d1[s:].mean())
            out["near_jerk"] = float(d2[s:].mean())
            out["near_steps"] = int(len(a) - s)
        return out


def summarise_motion(per_episode: list[dict[str, Any]]) -> dict[str, float | None]:
    """Means over the episodes that have each figure."""
    out: dict[str, float | None] = {}
    for k in ("change", "jerk", "near_change", "near_jerk", "near_steps"):
        v = [e[k] for e in per_episode if e.get(k) is not None]
        out[k] = float(np.mean(v)) if v else None
    return out
