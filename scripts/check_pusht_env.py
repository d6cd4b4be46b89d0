"""Check the Push-T wrapper against the demonstrations it must reproduce.

(a) Keypoints: `world_keypoints(state)` against the dataset's `keypoint` for every row, and, for the rows that
    disagree, whether the recorded keypoints are still a rigid copy of `body_keypoints()` (fit residual) and
    how their pose relates to the recorded state and to the next one.
(b) Replay: reset each of the first N episodes to its first recorded state exactly, apply the recorded
    actions open loop and compare the simulated states with the recorded ones. Two alignments are tried:
    "before" (state t is recorded before action t is applied: sim(state t, action t) vs state t+1) and "after"
    (state t already includes action t: sim(state t, action t+1) vs state t+1). The state has no velocity,
    so the agent's initial velocity is a guess: zero against the finite difference of the first two recorded
    agent positions (x 10 Hz). Finally the coverage reached by the replay against the demo's final coverage.

Findings on pusht_cchi_v7_replay (all 206 episodes): the keypoints are exact rigid copies of body_keypoints()
but, in rows where the block moves fast (mostly the first steps of an episode), their pose leads the recorded
state by about one 0.01 s physics step (up to 2.2 px), as if computed after an extra physics step. The state
at t is recorded before action t ("before" replays to float32 precision; "after" is off by tens of px). Zero
initial agent velocity is exact: every episode starts at DP's reset for seed = episode index, agent at rest;
the finite-difference estimate adds errors of a few px. The demos end at a coverage of ~0.9, below 0.95.

Usage: python scripts/check_pusht_env.py [--episodes 20] [--zarr PATH]
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from rtidp.checkout import set_checkout_defaults
from rtidp.config import default_pusht_zarr
from rtidp.data.replay import ReplayBuffer
from rtidp.envs import PushTKeypointsEnv, body_keypoints, world_keypoints

CONTROL_HZ = 10
FIRST = 10  # "first steps" window


def wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi


def fit_pose(keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid pose (N, 3: x, y, angle) mapping body_keypoints() onto keypoints (N, 9, 2), and the
    largest per-row residual (N,)."""
    local = body_keypoints()
    p = local - local.mean(0)
    q = keypoints - keypoints.mean(1, keepdims=True)
    dot = (p[None, :, 0] * q[..., 0] + p[None, :, 1] * q[..., 1]).sum(1)
    cross = (p[None, :, 0] * q[..., 1] - p[None, :, 1] * q[..., 0]).sum(1)
    angle = np.arctan2(cross, dot)
    pose_state = np.zeros((len(keypoints), 5))
    pose_state[:, 4] = angle
    pose_state[:, 2:4] = keypoints.mean(1) - world_keypoints(pose_state).mean(1)
    residual = np.linalg.norm(world_keypoints(pose_state) - keypoints, axis=-1).max(1)
    return np.concatenate([pose_state[:, 2:4], angle[:, None] % (2 * np.pi)], 1), residual


def check_keypoints(buf: ReplayBuffer) -> None:
    state = buf.get("state").astype(np.float64)
    kps = buf.get("keypoint").astype(np.float64)
    err = np.linalg.norm(world_keypoints(state) - kps, axis=-1)  # (N, 9)
    row = err.max(1)
    print("(a) keypoints: world_keypoints(state) vs dataset keypoint, all "
          f"{len(state)} rows x 9 points (px)")
    print(f"    max {err.max():.4f}  mean {err.mean():.5f}  median {np.median(err):.2e}  "
          f"p99 {np.percentile(err, 99):.4f}")
    print(f"    rows with max error > 0.01 px: {(row > 0.01).sum()}, > 0.1 px: {(row > 0.1).sum()}, "
          f"> 1 px: {(row > 1).sum()}")

    pose, residual = fit_pose(kps)
    print(f"    rigid fit of body_keypoints() to each row's keypoints: max residual {residual.max():.2e} px "
          "(so the local points are right; only the pose differs)")
    t = np.arange(len(state)) - np.repeat(buf.episode_starts, np.diff(np.r_[0, buf.episode_ends]))
    bad = np.flatnonzero(row > 0.1)
    print(f"    rows > 0.1 px by step in episode: t=0: {(t[bad] == 0).sum()}, t=1..4: "
          f"{((t[bad] >= 1) & (t[bad] <= 4)).sum()}, later: {(t[bad] > 4).sum()} (of {len(bad)})")
    last = np.isin(np.arange(len(state)), buf.episode_ends - 1)
    bad = bad[~last[bad]]
    lead = pose[bad, :2] - state[bad, 2:4]
    step = state[bad + 1, 2:4] - state[bad, 2:4]
    frac = (lead * step).sum(1) / np.maximum((step * step).sum(1), 1e-12)
    cos = (lead * step).sum(1) / np.maximum(np.linalg.norm(lead, axis=1) * np.linalg.norm(step, axis=1), 1e-12)
    print(f"    there the keypoint pose leads the state along the block's motion: offset / (state t+1 - state t) "
          f"median {np.median(frac):.3f} [min {frac.min():.3f}, max {frac.max():.3f}], cosine median "
          f"{np.median(cos):.3f}; max angle offset {np.abs(wrap(pose[bad, 2] - state[bad, 4])).max():.4f} rad")


@dataclass
class Errors:
    """Per-step absolute errors of a simulated trajectory against the recorded one."""

    agent: np.ndarray
    block: np.ndarray
    angle: np.ndarray

    def summary(self, n: int | None = None) -> str:
        a, b, th = self.agent[:n], self.block[:n], self.angle[:n]
        return (f"agent {a.max():.1e}/{np.median(a):.1e}  block {b.max():.1e}/{np.median(b):.1e}  "
                f"angle {th.max():.1e}/{np.median(th):.1e}")


def errors(sim: np.ndarray, rec: np.ndarray) -> Errors:
    return Errors(np.linalg.norm(sim[:, :2] - rec[:, :2], axis=1),
                  np.linalg.norm(sim[:, 2:4] - rec[:, 2:4], axis=1),
                  np.abs(wrap(sim[:, 4] - rec[:, 4])))


def rollout(env: PushTKeypointsEnv, start: np.ndarray, actions: np.ndarray,
            agent_velocity: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """States (T, 5) and coverages (T,) after each action, from the exact start state."""
    env.reset(seed=0, options={"state": start, "agent_velocity": agent_velocity})
    states, coverages = [], []
    for a in actions:
        info = env.step(a)[-1]
        states.append(info["state"])
        coverages.append(info["coverage"])
    return np.array(states), np.array(coverages)


def coverage_of(env: PushTKeypointsEnv, state: np.ndarray) -> float:
    return env.reset(seed=0, options={"state": state})[1]["coverage"]


def check_replay(buf: ReplayBuffer, n_episodes: int) -> None:
    env = PushTKeypointsEnv(max_episode_steps=10**6)
    print(f"\n(b) replay of the first {n_episodes} episodes, open loop from the exact first state "
          "(errors: max/median; px for agent and block position, rad for angle)")
    before0, before_v, after0, whole, cov = [], [], [], [], []
    print(f"{'ep':>3} {'T':>4} | first {FIRST} steps, 'before', v0=0{'':30}| whole episode, 'before', v0=0"
          f"{'':33}| coverage at last recorded state sim / demo, sim after last action")
    for ep in range(n_episodes):
        s = buf.episode(ep, "state").astype(np.float64)
        a = buf.episode(ep, "action").astype(np.float64)
        sim, sim_cov = rollout(env, s[0], a)
        e = errors(sim[:-1], s[1:])
        v_est = (s[1, :2] - s[0, :2]) * CONTROL_HZ
        before0.append(errors(sim[:FIRST], s[1:FIRST + 1]))
        before_v.append(errors(rollout(env, s[0], a[:FIRST], v_est)[0], s[1:FIRST + 1]))
        after0.append(errors(rollout(env, s[0], a[1:FIRST + 1])[0], s[1:FIRST + 1]))
        whole.append(e)
        demo_cov = coverage_of(env, s[-1])
        cov.append((sim_cov[-2], demo_cov, sim_cov[-1]))
        print(f"{ep:3d} {len(s):4d} | {e.summary(FIRST)} | {e.summary()} | "
              f"{sim_cov[-2]:.3f} / {demo_cov:.3f}, {sim_cov[-1]:.3f}")

    def pooled(es: list[Errors]) -> Errors:
        return Errors(*(np.concatenate([getattr(x, f) for x in es]) for f in ("agent", "block", "angle")))

    print(f"\noverall, first {FIRST} steps:")
    print(f"  'before', v0 = 0              : {pooled(before0).summary()}")
    print(f"  'before', v0 = finite diff    : {pooled(before_v).summary()}")
    print(f"  'after',  v0 = 0              : {pooled(after0).summary()}")
    print(f"overall, whole episodes ('before', v0 = 0): {pooled(whole).summary()}")
    sims, demos, ends = np.array(cov).T
    print(f"coverage at the last recorded state: sim mean {sims.mean():.3f}, demo mean {demos.mean():.3f}, "
          f"max |diff| {np.abs(sims - demos).max():.3f}")
    print(f"coverage after the last recorded action: mean {ends.mean():.3f} [min {ends.min():.3f}, max "
          f"{ends.max():.3f}], > 0.95 (success) in {int((ends > 0.95).sum())}/{len(ends)} episodes")
    order = "BEFORE" if pooled(before0).agent.max() < pooled(after0).agent.max() else "AFTER"
    v0 = "zero" if pooled(before0).agent.max() < pooled(before_v).agent.max() else "finite-difference"
    print(f"verdict: state t is recorded {order} action t is applied; the better initial agent velocity is {v0}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--zarr", default=None, help="replay buffer (default: the shared Push-T dataset)")
    args = parser.parse_args()
    set_checkout_defaults()
    buf = ReplayBuffer(args.zarr or default_pusht_zarr())
    check_keypoints(buf)
    check_replay(buf, min(args.episodes, buf.n_episodes))


if __name__ == "__main__":
    main()
