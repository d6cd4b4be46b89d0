"""Map a policy's task name to the simulator that evaluates it."""

from __future__ import annotations

import gymnasium as gym

from rtidp.tasks import BLOCKPUSH, PUSHT_MAX_STEPS, TASKS, available_tasks, default_max_steps  # noqa: F401 (re-exported)


def check_simulator(task: str) -> None:
    """The task's simulator is installed (robosuite tasks and BlockPush need optional extras), else a ValueError saying
    how to install it: checked in the parent before any worker process starts, without importing the simulator."""
    import importlib.util

    if task not in available_tasks():
        raise ValueError(f"no simulator for task {task!r}; available: {available_tasks()}")
    if task in TASKS and importlib.util.find_spec("robosuite") is None:
        raise ValueError(f"task {task} needs robosuite, which is not installed; install the optional extra: "
                         "pip install -e \".[robosuite]\" (robosuite==1.5.2, mujoco==3.3.7)")
    if task == BLOCKPUSH and importlib.util.find_spec("pybullet") is None:
        from rtidp.envs.blockpush_task import PYBULLET_MISSING

        raise ValueError(PYBULLET_MISSING)


def make_env(task: str, start: str = "dp", max_episode_steps: int | None = None) -> gym.Env:
    """The task's gymnasium env; `start` only applies to Push-T (DP's or gym-pusht's start states)."""
    if task not in available_tasks():
        raise ValueError(f"no simulator for task {task!r}; available: {available_tasks()}")
    steps = max_episode_steps or default_max_steps(task)
    if task == "pusht_state":
        from rtidp.envs.pusht import PushTKeypointsEnv

        return PushTKeypointsEnv(start=start, max_episode_steps=steps)  # type: ignore[arg-type]
    if task in ("pusht_image", "gym_pusht_image"):  # gym-pusht's pixels_agent_pos is this frame and agent position
        from rtidp.envs.pusht_image import FlatPushTImageEnv, PushTImageEnv

        return FlatPushTImageEnv(PushTImageEnv(start=start, max_episode_steps=steps))  # type: ignore[arg-type]
    if task == "gym_pusht_state":
        from rtidp.envs.gym_pusht import GymPushTStateEnv

        return GymPushTStateEnv(start=start, max_episode_steps=steps)  # type: ignore[arg-type]
    if task == BLOCKPUSH:
        from rtidp.envs.blockpush import BlockPushEnv

        return BlockPushEnv(max_episode_steps=steps)
    from rtidp.envs.robosuite_lowdim import RobosuiteLowdimEnv

    return RobosuiteLowdimEnv(task, max_episode_steps=steps)
