"""TorchRL: the PETIC ParallelEnv through ``PettingZooWrapper`` (groups ``uav`` and ``ugv``), a registered id
through ``GymEnv``, and the batched vector env through ``GymWrapper``.

.. code-block:: python

    from torchrl.envs import PettingZooWrapper, GymEnv
    import petic_env

    env = PettingZooWrapper(env=petic_env.parallel_env(infos="lean"), return_state=True)  # = make_parallel_env()
    env.rollout(100)                      # td["uav", "observation"]: (2, 16), td["state"]: (65,)
    GymEnv("petic_env/PETIC-Trigger-v0")  # a registered id, as any Gymnasium env

TorchRL groups agents named ``<group>_<int>`` by the prefix, so UAVs and UGVs
are two groups of two; every info entry becomes a spec entry that the wrapper
converts on every step (``infos="lean"`` keeps one; ``docs/integrations.md``
gives the steps/s of both). ``GymEnv`` first tries ``frameskip=`` and, on the
env's :class:`~petic_env.errors.UnknownArgumentError` (a ``TypeError`` worded as
Python's), applies the frame skip itself. Needs the ``[torchrl]`` extra.
"""

from __future__ import annotations

from typing import Any

__all__ = ["make_gym_env", "make_parallel_env", "make_vector_env"]


def make_parallel_env(*, return_state: bool = True, device: str = "cpu", seed: int | None = None,
                      **config: Any):  # noqa: ANN201 - torchrl PettingZooWrapper
    """``PettingZooWrapper`` over :func:`petic_env.parallel_env` (``config``: its arguments), one group per
    agent kind and the global state as ``"state"``."""
    from torchrl.envs import PettingZooWrapper

    from petic_env.envs import parallel_env

    return PettingZooWrapper(env=parallel_env(**config), return_state=return_state, device=device, seed=seed,
                             categorical_actions=True)


def make_gym_env(env_id: str = "petic_env/PETIC-Trigger-v0", **kwargs: Any):  # noqa: ANN201 - torchrl GymEnv
    """TorchRL's ``GymEnv`` on a registered id (``kwargs`` go to ``GymEnv``, env arguments among them)."""
    from torchrl.envs import GymEnv

    import petic_env  # noqa: F401  (registers the ids)

    return GymEnv(env_id, **kwargs)


def make_vector_env(num_envs: int = 8, view: str = "trigger", device: str = "cpu",
                    **config: Any):  # noqa: ANN201 - torchrl GymWrapper
    """TorchRL's ``GymWrapper`` over :class:`~petic_env.envs.vector.PeticVectorEnv` with
    ``autoreset_mode=DISABLED`` (TorchRL resets the ended envs through ``reset_mask``, its preferred mode)."""
    from gymnasium.vector import AutoresetMode
    from torchrl.envs import GymWrapper

    from petic_env.envs import PeticVectorEnv

    return GymWrapper(PeticVectorEnv(num_envs, view, autoreset_mode=AutoresetMode.DISABLED, **config), device=device)
