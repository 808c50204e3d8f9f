"""Gymnasium registration of the centralised views under the ``petic_env/`` namespace.

Registered when :mod:`petic_env.envs` is imported, which :mod:`petic_env` does as soon as both it and
Gymnasium are imported (in either order), so from a fresh interpreter
``gymnasium.make("petic_env:petic_env/PETIC-Trigger-v0")`` works (Gymnasium 1.x
imports the module named before the colon), and so does ``import petic_env`` then
``gymnasium.make("petic_env/PETIC-Trigger-v0")``.

Every id carries ``spec.max_episode_steps``: the env's own episode length under
the id's arguments (:attr:`~petic_env.envs.core.EnvConfig.episode_steps`, e.g.
555 steps for the ``certified`` preset's :math:`\\Delta = 0.009` s over 5 s).
The env truncates itself at that step, so the ``TimeLimit`` wrapper that
:func:`gymnasium.make` adds from it truncates at the same step and changes no
episode; :func:`gymnasium.make_vec` passes it to :class:`~petic_env.envs.vector.PeticVectorEnv`
as ``max_episode_steps`` (a cap, like ``max_cycles``). Arguments that lengthen
the episode (a longer ``horizon``, a shorter sampling period) need
``max_episode_steps=`` (the new length, or ``-1`` for no ``TimeLimit``) in the same
``gymnasium.make`` call, as for any registered id; shorter episodes need nothing.
"""

from __future__ import annotations

import gymnasium as gym

__all__ = ["GYM_IDS", "TASK_IDS", "register_envs", "task_ids"]

#: id -> (view, reference preset or None for the default)
GYM_IDS: dict[str, tuple[str, str | None]] = {
    "petic_env/PETIC-Trigger-v0": ("trigger", None),
    "petic_env/PETIC-AgentTrigger-v0": ("agent_trigger", None),
    "petic_env/PETIC-Threshold-v0": ("threshold", None),
    "petic_env/PETIC-Gain-v0": ("gain", None),
    "petic_env/PETIC-Impulse-v0": ("impulse", None),
    "petic_env/PETIC-Delay-Trigger-v0": ("trigger", "certified-delay"),
    "petic_env/PETIC-Delay-Threshold-v0": ("threshold", "certified-delay"),
}


def task_ids() -> dict[str, tuple[str, str]]:
    """id -> (task, view) of every task of :data:`petic_env.tasks.TASKS` under each of its views:
    ``petic_env/<Task>-<View>-v0`` (:func:`petic_env.tasks.gym_id`)."""
    from petic_env.tasks import TASKS, gym_id

    return {gym_id(name, view): (name, view) for name, task in TASKS.items() for view in task.views}


#: id -> (task, view) of the task suite's ids (:func:`task_ids`)
TASK_IDS: dict[str, tuple[str, str]] = task_ids()


def register_envs() -> None:
    """Register every id of :data:`GYM_IDS` and :data:`TASK_IDS` (idempotent), each with its
    ``max_episode_steps`` (a task's declared :attr:`~petic_env.tasks.Task.episode_steps`: registering builds
    no task scenario)."""
    from petic_env.envs.gym_view import view_config
    from petic_env.scenarios import load_scenario

    scenario = None
    for env_id, (view, preset) in GYM_IDS.items():
        if env_id in gym.registry:
            continue
        kwargs: dict = {"view": view}
        if preset is not None:
            kwargs["controller"] = preset
        scenario = scenario or load_scenario("uav_ugv")  # the default scenario, loaded once
        steps = view_config(view, {"scenario": scenario, **{k: v for k, v in kwargs.items() if k != "view"}}).episode_steps
        gym.register(id=env_id, entry_point="petic_env.envs.gym_view:PeticGymEnv", kwargs=kwargs,
                     vector_entry_point="petic_env.envs.vector:PeticVectorEnv", max_episode_steps=steps)
    from petic_env.tasks import TASKS

    for env_id, (task, view) in TASK_IDS.items():
        if env_id in gym.registry:
            continue
        gym.register(id=env_id, entry_point="petic_env.envs.gym_view:PeticGymEnv", kwargs={"view": view, "task": task},
                     vector_entry_point="petic_env.envs.vector:PeticVectorEnv",
                     max_episode_steps=TASKS[task].episode_steps)
