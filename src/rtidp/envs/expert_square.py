"""The scripted NutAssemblySquare expert: grasp the nut's handle, turn it level over the peg, lower and release."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from rtidp.envs.experts import CLOSED, OPEN, ScriptedExpert, Style


@dataclass(frozen=True)
class SquareStyle(Style):
    """A Square demonstration: the shared style plus the grasp point, the turning speed and the hover height."""

    handle_offset: float  # grasp point along the handle, outwards from its site (m): the fingers clear the ring
    turn_rate: float  # cap on the gripper's turn about world z (rad per step)
    turn_height: float  # nut's height above the table before it starts turning in the hand (m)
    hover_height: float  # nut's underside above the peg's top while lining up (m)

    @staticmethod
    def draw(rng: np.random.Generator) -> "SquareStyle":
        base = asdict(Style.draw(rng))
        # the nut is 2 cm thick and lies flat: grasp just above its mid-plane, where the fingertips clear the table;
        # the fingers take about 10 steps to close on the handle; lift_height: the nut's underside above the peg's
        # top while carrying; no bin, so release_height is unused
        base["grasp_offset"] = float(rng.uniform(0.004, 0.008))
        base["close_steps"] = int(rng.integers(11, 15))
        base["lift_height"] = float(rng.uniform(0.02, 0.05))
        return SquareStyle(**base, handle_offset=float(rng.uniform(0.003, 0.01)),
                           turn_rate=float(rng.uniform(0.03, 0.05)), turn_height=float(rng.uniform(0.02, 0.05)),
                           hover_height=float(rng.uniform(0.01, 0.03)))


def wrap(angle: float, period: float) -> float:
    """`angle` shifted by a multiple of `period` into [-period/2, period/2)."""
    return float((angle + period / 2) % period - period / 2)


def yaw_of(quat_xyzw: np.ndarray) -> float:
    """Heading about world z of a frame's x axis, projected on the horizontal plane."""
    from scipy.spatial.transform import Rotation

    v = Rotation.from_quat(quat_xyzw).as_matrix()[:, 0]
    return float(np.arctan2(v[1], v[0]))


def level_turned(quat_xyzw: np.ndarray, turn: float) -> np.ndarray:
    """`quat_xyzw` with its z axis pointed straight down, then turned by `turn` about world z."""
    from scipy.spatial.transform import Rotation

    yaw = yaw_of(quat_xyzw) + turn
    x, z = np.array([np.cos(yaw), np.sin(yaw), 0.0]), np.array([0.0, 0.0, -1.0])
    return Rotation.from_matrix(np.stack([x, np.cross(z, x), z], axis=1)).as_quat()


WRIST_SIGN = -1.0  # Panda pointing down: a turn of +a about world z moves joint 7 by -a
WRIST_MARGIN = 0.5  # rad a plan keeps clear of joint 7's limits (the other joints take up some of a turn too)
WRIST_GUARD = 0.1  # rad from a limit at which a turn onto the handle is given up for the other way round
TURN_LEAD = 0.3  # rad the commanded turn may run ahead of the gripper's


class SquareExpert(ScriptedExpert):
    """Grasp the square nut's handle with the fingers across it, lift, turn the nut in the hand so its sides run
    parallel to the square peg's with the handle towards the robot, carry its hole over the peg, lower it down
    the peg (the episode succeeds, and ends, once the nut is down); open and retreat upwards if it is not.

    The gripper is held level (pointing straight down) and turned about world z only, at a capped rate, so the
    target never jumps and turns beyond half a revolution stay unambiguous. The handle ends up towards the robot
    because with the peg near the edge of the Panda's reach the gripper cannot be held level beyond the nut. The
    two turns (onto the handle, then the nut's) are planned together: the smallest total that keeps joint 7 in
    range; should the wrist still run out of travel on the way to the handle, it turns the other way round. While
    carrying, the gripper is steered so that the nut's centre, not the gripper, ends up over the peg.
    """

    style: SquareStyle
    rot_limit = 0.5  # turns of up to a half revolution at about 1 rad/s

    def __init__(self, env: Any, rng: np.random.Generator, style: SquareStyle | None = None) -> None:
        super().__init__(env, rng, style or SquareStyle.draw(rng))
        sim_env, model, data = env.sim_env, env.sim_env.sim.model, env.sim_env.sim.data
        nut = sim_env.nuts[sim_env.nut_id]
        self._nut_key = nut.name
        self._handle_site = model.site_name2id(nut.important_sites["handle"])
        gripper = sim_env.robots[0].gripper["right"]
        self._pads = [model.geom_name2id(gripper.important_geoms[k][0]) for k in ("left_fingerpad", "right_fingerpad")]
        peg = sim_env.peg1_body_id if sim_env.nut_id == 0 else sim_env.peg2_body_id  # as on_peg pairs them
        self._peg = np.array(data.body_xpos[peg], dtype=np.float64)
        self._peg_yaw = yaw_of(np.roll(data.body_xquat[peg], -1))  # MuJoCo's (w, x, y, z) -> (x, y, z, w)
        peg_geoms = np.flatnonzero(model.geom_bodyid == peg)
        self._peg_top = float(max(data.geom_xpos[g][2] + model.geom_size[g][2] for g in peg_geoms))
        self._table_z = float(sim_env.table_offset[2])
        wrist = model.joint_name2id(sim_env.robots[0].robot_joints[-1])
        self._wrist_qpos = int(model.jnt_qposadr[wrist])
        self._wrist_range = np.array(model.jnt_range[wrist], dtype=np.float64)
        self._base = np.asarray(sim_env.robots[0].base_pos[:2], dtype=np.float64)
        # the handle's final heading: the quarter turn of the peg's that points most towards the robot
        to_robot = self._base - self._peg[:2]
        self._handle_goal = max((self._peg_yaw + k * np.pi / 2 for k in range(4)),
                                key=lambda a: float(np.dot([np.cos(a), np.sin(a)], to_robot)))
        self._q0 = np.asarray(env.raw_obs["robot0_eef_quat"], dtype=np.float64).copy()
        self._yaw_cmd = 0.0  # commanded turn from the start heading (unwrapped)
        self._yaw_now, self._last_yaw = 0.0, yaw_of(self._q0)  # the gripper's actual turn so far (unwrapped)
        self._yaw_goal = self._plan_turns()[0]
        self._turning_nut = False

    # -- state --
    @property
    def nut(self) -> np.ndarray:
        return np.asarray(self.env.raw_obs[f"{self._nut_key}_pos"], dtype=np.float64)

    @property
    def nut_yaw(self) -> float:
        """Heading of the nut's handle (its x axis)."""
        return yaw_of(np.asarray(self.env.raw_obs[f"{self._nut_key}_quat"]))

    @property
    def finger_yaw(self) -> float:
        """Heading of the line through the finger pads (the fingers close along it)."""
        d = self.env.sim_env.sim.data.geom_xpos
        v = d[self._pads[0]] - d[self._pads[1]]
        return float(np.arctan2(v[1], v[0]))

    def _across_handle(self) -> float:
        """Turn that puts the finger line across the handle (along the nut's y), either way round."""
        return wrap(self.nut_yaw + np.pi / 2 - self.finger_yaw, np.pi)

    @property
    def wrist(self) -> float:
        return float(self.env.sim_env.sim.data.qpos[self._wrist_qpos])

    def _bearing(self, xy: np.ndarray) -> float:
        """Heading of `xy` seen from the robot's base."""
        d = np.asarray(xy, dtype=np.float64)[:2] - self._base
        return float(np.arctan2(d[1], d[0]))

    def _wrist_ok(self, turn: float, to_xy: np.ndarray) -> bool:
        """Whether joint 7 stays clear of its limits after turning by `turn` from here and moving over `to_xy`.

        The shoulder (joint 1) swings the gripper's heading with the bearing of the target from the robot's base,
        and the wrist takes that up: it is as much of joint 7's travel as the turn itself.
        """
        q = self.wrist + wrap(self._bearing(to_xy) - self._bearing(self.eef[:2]), 2 * np.pi) + WRIST_SIGN * turn
        lo, hi = self._wrist_range
        return bool(lo + WRIST_MARGIN < q < hi - WRIST_MARGIN)

    def _plan_turns(self) -> tuple[float, float]:
        """(turn onto the handle, turn of the nut in the hand) with the least total rotation the wrist allows."""
        g0, n0 = self._across_handle(), self._handle_error()
        plans = [(g0 + i * np.pi, n0 + j * 2 * np.pi) for i in (-1, 0, 1) for j in (-1, 0, 1)]
        grasp = self._grasp_point()[:2]
        ok = [p for p in plans if self._wrist_ok(p[0], grasp) and self._wrist_ok(p[0] + p[1], self._peg[:2])]
        return min(ok or plans, key=lambda p: abs(p[0]) + abs(p[1]))

    def _wrist_running_out(self) -> bool:
        """Whether joint 7 is near a limit and the turn under way drives it further in."""
        lo, hi = self._wrist_range
        towards = WRIST_SIGN * (self._yaw_goal - self._yaw_now)  # > 0: joint 7 is being driven up
        return bool((self.wrist > hi - WRIST_GUARD and towards > 0) or (self.wrist < lo + WRIST_GUARD and towards < 0))

    def _plan_nut_turn(self) -> float:
        """The smallest turn of the nut in the hand that lines it up and that the wrist allows from here."""
        turns = sorted((self._handle_error() + j * 2 * np.pi for j in (-1, 0, 1)), key=abs)
        return next((n for n in turns if self._wrist_ok(n, self._peg[:2])), turns[0])

    def _steer(self, nut_target: np.ndarray) -> np.ndarray:
        """Gripper target that puts the nut's centre at `nut_target` with the handle at its goal heading.

        The nut hangs rigidly from the fingers: the gripper's offset from the nut's centre turns with it. While the
        nut still turns this aims at where the gripper will have to be, not where the nut is now: steering by the
        nut mid-turn would swing the gripper out past the nut towards the edge of the arm's reach.
        """
        offset = self.eef - self.nut
        c, s = np.cos(self._handle_error()), np.sin(self._handle_error())
        return nut_target + [c * offset[0] - s * offset[1], s * offset[0] + c * offset[1], offset[2]]

    def _grasp_point(self) -> np.ndarray:
        """On the handle, `handle_offset` outwards from its site, at the nut's mid-plane."""
        site = np.asarray(self.env.sim_env.sim.data.site_xpos[self._handle_site], dtype=np.float64)
        out = (site - self.nut) * [1.0, 1.0, 0.0]
        point = site + self.style.handle_offset * out / max(float(np.linalg.norm(out)), 1e-9)
        point[2] = self.nut[2]
        return point

    def _turn(self) -> None:
        """Track the gripper's turn; move the commanded one towards its goal by at most `turn_rate`."""
        yaw = yaw_of(np.asarray(self.env.raw_obs["robot0_eef_quat"]))
        self._yaw_now += wrap(yaw - self._last_yaw, 2 * np.pi)
        self._last_yaw = yaw
        if self._turning_nut and abs(self._handle_error()) < 0.2:
            # nearly there: aim from where the gripper is, so that a slip of the nut in the hand is trimmed too
            self._yaw_goal = self._yaw_now + self._handle_error()
        self._yaw_cmd += float(np.clip(self._yaw_goal - self._yaw_cmd, -self.style.turn_rate, self.style.turn_rate))
        # never far ahead of the gripper: the rotation error stays small, so it always turns the planned way round
        self._yaw_cmd = float(np.clip(self._yaw_cmd, self._yaw_now - TURN_LEAD, self._yaw_now + TURN_LEAD))
        self._target_quat = level_turned(self._q0, self._yaw_cmd)

    def _handle_error(self) -> float:
        """The handle's heading from its goal."""
        return wrap(self._handle_goal - self.nut_yaw, 2 * np.pi)

    def _act(self) -> np.ndarray:
        s = self.style
        self._turn()
        above = self._grasp_point() + [0.0, 0.0, s.approach_height]
        if self.phase == "approach" and self._wrist_running_out():
            # out of wrist travel before the fingers got across the handle: go round the other way instead
            self._yaw_goal = self._yaw_now + self._across_handle() - np.sign(self._across_handle()) * np.pi
        if self.phase == "approach" and (abs(self._across_handle()) > 0.05 or not self.near(above, 0.004)):
            return self._action(above, OPEN)  # turned and right above the handle before going down
        action = self._grasp(self._grasp_point(), lift=0.0, tol=0.005, timeout=30)
        if action is not None:
            return action
        clear_z = self._peg_top + 0.01  # nut's centre when its underside is level with the peg's top
        carry = np.array([*self._peg[:2], clear_z + s.lift_height])
        if self.phase == "lift":
            if not self._turning_nut and self.nut[2] > self._table_z + 0.01 + s.turn_height:
                # clear of the table: turn the nut square to the peg, with the handle towards the robot
                self._yaw_goal, self._turning_nut = self._yaw_now + self._plan_nut_turn(), True
            if self.nut[2] > carry[2] - 0.02:
                self._set_phase("carry")
            return self._action(np.array([*self._grasp_xy, self.eef[2] + carry[2] - self.nut[2]]), CLOSED, speed=0.7)
        if self.phase == "carry":
            over = np.linalg.norm(carry[:2] - self.nut[:2]) < 0.01 and abs(self._handle_error()) < 0.05
            if over or self.phase_steps > 150:
                self._set_phase("align")
            return self._action(self._steer(carry), CLOSED, speed=0.8)
        hover = np.array([*self._peg[:2], clear_z + s.hover_height])
        if self.phase == "align":
            lined_up = np.linalg.norm(hover - self.nut) < 0.005 and abs(self._handle_error()) < 0.04
            if lined_up or self.phase_steps > 60:
                self._set_phase("lower")
            return self._action(self._steer(hover), CLOSED, speed=0.5)
        if self.phase == "lower":
            if self.phase_steps > 30 and self.nut[2] > clear_z - 0.01:  # resting on the peg's top: line up again
                self._set_phase("align")
            elif self.phase_steps > 80:
                self._set_phase("release")
            return self._action(self._steer(np.array([*self._peg[:2], self._table_z])), CLOSED, speed=0.4)
        if self.phase == "release":
            if self.phase_steps >= s.close_steps:
                self._set_phase("retreat")
            return self._action(self.eef, OPEN, speed=0.3)
        return self._action(np.array([*self.eef[:2], self._peg_top + 0.1]), OPEN, speed=0.8)
