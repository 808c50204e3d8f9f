"""Gymnasium registration of the centralised views under the ``petic_env/`` namespace.

Registered when :mod:`petic_env` is imported, so from a fresh interpreter
``gymnasium.make("petic_env:petic_env/PETIC-Trigger-v0")`` works (Gymnasium 1.x
imports the module named before the colon).
"""

from __future__ import annotations

import gymnasium as gym

__all__ = ["GYM_IDS", "register_envs"]

#: id -> (view, reference preset or None for the default)
GYM_IDS: dict[str, tuple[str, str | None]] = {
    "petic_env/PETIC-Trigger-v0": ("trigger", None),
    "petic_env/PETIC-AgentTrigger-v0": ("agent_trigger", None),
    "petic_env/PETIC-Threshold-v0": ("threshold", None),
    "petic_env/PETIC-Gain-v0": ("gain", None),
    "petic_env/PETIC-Delay-Trigger-v0": ("trigger", "certified-delay"),
    "petic_env/PETIC-Delay-Threshold-v0": ("threshold", "certified-delay"),
}


def register_envs() -> None:
    """Register every id of :data:`GYM_IDS` (idempotent)."""
    for env_id, (view, preset) in GYM_IDS.items():
        if env_id in gym.registry:
            continue
        kwargs: dict = {"view": view}
        if preset is not None:
            kwargs["controller"] = preset
        gym.register(id=env_id, entry_point="petic_env.envs.gym_view:PeticGymEnv", kwargs=kwargs,
                     vector_entry_point="petic_env.envs.vector:PeticVectorEnv")
