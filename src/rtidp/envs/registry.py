"""Map a policy's task name to the simulator that evaluates it."""

from __future__ import annotations

import gymnasium as gym

from rtidp.tasks import PUSHT_MAX_STEPS, available_tasks, default_max_steps  # noqa: F401 (re-exported)


def make_env(task: str, start: str = "dp", max_episode_steps: int | None = None) -> gym.Env:
    """The task's gymnasium env; `start` only applies to Push-T (DP's or gym-pusht's start states)."""
    if task not in available_tasks():
        raise ValueError(f"no simulator for task {task!r}; available: {available_tasks()}")
    steps = max_episode_steps or default_max_steps(task)
    if task == "pusht_state":
        from rtidp.envs.pusht import PushTKeypointsEnv

        return PushTKeypointsEnv(start=start, max_episode_steps=steps)  # type: ignore[arg-type]
    if task == "pusht_image":
        from rtidp.envs.pusht_image import FlatPushTImageEnv, PushTImageEnv

        return FlatPushTImageEnv(PushTImageEnv(start=start, max_episode_steps=steps))  # type: ignore[arg-type]
    from rtidp.envs.robosuite_lowdim import RobosuiteLowdimEnv

    return RobosuiteLowdimEnv(task, max_episode_steps=steps)
