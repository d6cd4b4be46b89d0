"""Scripted experts for robosuite Lift, PickPlaceCan and NutAssemblySquare, in place of robomimic's human demos.

Each expert is a small phase machine over the true object and gripper positions that emits OSC_POSE delta
actions. A per-episode `Style` (speed, approach and carry heights, grasp offset, gripper timing, smooth
action noise) is drawn from the episode's seed so demonstrations vary but stay smooth, as a careful
teleoperator's would. The gripper command is always exactly -1 (open) or +1 (closed).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

POS_SCALE = 0.05  # metres of set-point motion per unit of OSC position action (robosuite's output_max)
ROT_SCALE = 0.5  # radians per unit of OSC rotation action
OPEN, CLOSED = -1.0, 1.0


@dataclass(frozen=True)
class Style:
    """How one demonstration is performed."""

    gain: float  # proportional gain: position action per metre of error
    max_speed: float  # cap on the position action's norm
    approach_height: float  # above the object before descending (m)
    grasp_offset: float  # grasp height relative to the object's centre (m)
    close_steps: int  # steps to hold still while the fingers close
    lift_height: float  # Lift: target height above the table; Can: carry height above the bin (m)
    release_height: float  # Can: height above the bin floor at which to open (m)
    drop_frac: tuple[float, float]  # Can: where over the goal quadrant to release, as fractions of its x/y size
    noise: float  # std of the smoothed action noise
    noise_smooth: float  # low-pass coefficient of that noise (0: white, ->1: slow drift)

    @staticmethod
    def draw(rng: np.random.Generator) -> "Style":
        return Style(
            gain=float(rng.uniform(8.0, 14.0)),
            max_speed=float(rng.uniform(0.6, 1.0)),
            approach_height=float(rng.uniform(0.06, 0.14)),
            grasp_offset=float(rng.uniform(-0.01, 0.005)),
            close_steps=int(rng.integers(6, 12)),
            lift_height=float(rng.uniform(0.12, 0.2)),
            release_height=float(rng.uniform(0.12, 0.18)),
            drop_frac=(float(rng.uniform(0.3, 0.6)), float(rng.uniform(0.25, 0.45))),
            noise=float(rng.uniform(0.0, 0.08)),
            noise_smooth=float(rng.uniform(0.6, 0.9)),
        )


def quat_error_axis_angle(current_xyzw: np.ndarray, target_xyzw: np.ndarray) -> np.ndarray:
    """Axis-angle (3-d) rotating `current` onto `target`, both unit quaternions (x, y, z, w)."""
    from scipy.spatial.transform import Rotation

    r = Rotation.from_quat(target_xyzw) * Rotation.from_quat(current_xyzw).inv()
    return r.as_rotvec()


class ScriptedExpert:
    """Base phase machine: move the grip site to targets, keep the start orientation, command the gripper."""

    rot_limit = 0.3  # cap on each rotation action (the Lift/Can experts only hold an orientation)

    def __init__(self, env: Any, rng: np.random.Generator, style: Style | None = None) -> None:
        self.env = env
        self.rng = rng
        self.style = style or Style.draw(rng)
        self.phase = "approach"
        self.phase_steps = 0
        self._noise = np.zeros(3)
        self._target_quat = np.asarray(env.raw_obs["robot0_eef_quat"], dtype=np.float64).copy()

    # -- helpers --
    @property
    def eef(self) -> np.ndarray:
        return np.asarray(self.env.raw_obs["robot0_eef_pos"], dtype=np.float64)

    def _set_phase(self, phase: str) -> None:
        self.phase, self.phase_steps = phase, 0

    def _action(self, target: np.ndarray, gripper: float, speed: float = 1.0) -> np.ndarray:
        s = self.style
        pos = s.gain * (target - self.eef)  # gain: action units per metre of error
        norm = np.linalg.norm(pos)
        cap = s.max_speed * speed
        if norm > cap:
            pos = pos * cap / norm
        self._noise = s.noise_smooth * self._noise + (1 - s.noise_smooth) * self.rng.normal(0.0, s.noise, 3)
        rot = quat_error_axis_angle(np.asarray(self.env.raw_obs["robot0_eef_quat"]), self._target_quat) / ROT_SCALE
        rot = np.clip(2.0 * rot, -self.rot_limit, self.rot_limit)
        return np.concatenate([np.clip(pos + self._noise, -1, 1), rot, [gripper]])

    def near(self, target: np.ndarray, tol: float) -> bool:
        return bool(np.linalg.norm(target - self.eef) < tol)

    def act(self) -> np.ndarray:
        action = self._act()
        self.phase_steps += 1
        return action

    def _grasp(self, obj: np.ndarray, lift: float, tol: float, timeout: int) -> np.ndarray | None:
        """The shared opening: above the object, down to `lift` above the grasp height, close the fingers.

        Returns None once the fingers are closed (phase "lift"), with `_grasp_xy` set to where it grasped.
        """
        s = self.style
        grasp = obj + [0.0, 0.0, s.grasp_offset + lift]
        if self.phase == "approach":
            target = obj + [0.0, 0.0, s.approach_height]
            if self.near(target, 0.015):
                self._set_phase("descend")
            return self._action(target, OPEN)
        if self.phase == "descend":
            if self.near(grasp, tol) or self.phase_steps > timeout:
                self._set_phase("close")
            return self._action(grasp, OPEN, speed=0.6)
        if self.phase == "close":
            if self.phase_steps >= s.close_steps:
                self._set_phase("lift")
                self._grasp_xy = self.eef[:2].copy()
            return self._action(grasp, CLOSED, speed=0.3)
        return None

    def _act(self) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


class LiftExpert(ScriptedExpert):
    """Above the cube, down, close, lift straight up."""

    def _act(self) -> np.ndarray:
        s, cube = self.style, np.asarray(self.env.raw_obs["cube_pos"], dtype=np.float64)
        table_z = float(self.env.sim_env.model.mujoco_arena.table_offset[2])
        action = self._grasp(cube, lift=0.0, tol=0.008, timeout=60)
        if action is not None:
            return action
        target = np.array([*self._grasp_xy, table_z + s.lift_height])
        return self._action(target, CLOSED, speed=0.7)


def drop_point(env: Any, frac: tuple[float, float]) -> np.ndarray:
    """A point inside the object's goal quadrant of bin 2 (the region PickPlace's success check accepts)."""
    bin_id = env.object_to_id[env.obj_to_use.lower()]
    low = np.array(env.bin2_pos[:2], dtype=np.float64)
    half = np.array(env.bin_size[:2], dtype=np.float64) / 2
    if bin_id in (0, 2):
        low[0] -= half[0]
    if bin_id < 2:
        low[1] -= half[1]
    return low + np.asarray(frac) * half


class CanExpert(ScriptedExpert):
    """Above the can, down, close, lift, carry over the can's bin, lower, open, retreat upwards."""

    def _act(self) -> np.ndarray:
        s, env = self.style, self.env.sim_env
        can = np.asarray(self.env.raw_obs["Can_pos"], dtype=np.float64)
        goal = drop_point(env, self.style.drop_frac)
        floor_z = float(env.bin2_pos[2])
        action = self._grasp(can, lift=0.015, tol=0.012, timeout=30)  # lift: fingertips clear the bin floor
        if action is not None:
            return action
        carry_z = floor_z + s.lift_height + 0.1  # clear the wall between the bins
        if self.phase == "lift":
            target = np.array([*self._grasp_xy, carry_z])
            if self.eef[2] > carry_z - 0.03:
                self._set_phase("carry")
            return self._action(target, CLOSED, speed=0.8)
        if self.phase == "carry":
            target = np.array([*goal[:2], carry_z])
            if np.linalg.norm(target[:2] - self.eef[:2]) < 0.02 or self.phase_steps > 80:
                self._set_phase("lower")
            return self._action(target, CLOSED)
        if self.phase == "lower":
            target = np.array([*goal[:2], floor_z + s.release_height])
            if self.near(target, 0.015) or self.phase_steps > 40:
                self._set_phase("release")
            return self._action(target, CLOSED, speed=0.6)
        if self.phase == "release":
            target = np.array([*goal[:2], floor_z + s.release_height])
            if self.phase_steps >= s.close_steps:
                self._set_phase("retreat")
            return self._action(target, OPEN, speed=0.3)
        return self._action(np.array([*goal[:2], floor_z + s.release_height + 0.15]), OPEN, speed=0.8)
