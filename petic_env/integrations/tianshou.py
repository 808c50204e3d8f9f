"""tianshou: DQN and PPO on a registered Gymnasium id through tianshou's high-level experiment builders.

.. code-block:: python

    from tianshou.highlevel.env import EnvFactoryRegistered, VectorEnvType
    import petic_env  # registers the ids

    env_factory = EnvFactoryRegistered(task="petic_env/PETIC-Trigger-v0", venv_type=VectorEnvType.DUMMY)
    # then DQNExperimentBuilder(env_factory, ExperimentConfig(...), OffPolicyTrainingConfig(...)).build().run()

tianshou stores every info entry in its replay buffer and refuses a buffer with
NaN (``MalformedBufferError``): the views' infos hold numbers and arrays only, the
same keys at reset and at every step. Its PPO needs squashed observations (``symlog``
below): an observation entry reaches :math:`10^{30}` after a jump to zero. :func:`train` runs DQN (``trigger``,
``agent_trigger`` ids are discrete; DQN takes ``Discrete`` only) or PPO for a few
hundred steps (``tests/test_integrations_tianshou.py``). Needs the ``[tianshou]`` extra.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["train"]


def _symlog(x: np.ndarray) -> np.ndarray:
    return (np.sign(x) * np.log1p(np.abs(x))).astype(np.float32)


def train(env_id: str = "petic_env/PETIC-Trigger-v0", algorithm: str = "dqn", steps: int = 300, seed: int = 0,
          hidden: int = 32, symlog: bool = True, **env_kwargs: Any) -> Any:
    """Train tianshou's ``dqn`` or ``ppo`` on ``env_id`` for one epoch of ``steps`` env steps (one training
    env, one test episode, nothing written to disk); ``env_kwargs`` go to ``gymnasium.make``.

    ``symlog`` squashes the observations with :math:`\\mathrm{sign}(x)\\log(1 + |x|)` (Gymnasium's
    ``TransformObservation``): the ratio entry :math:`W/W(t_s)` is clipped at :math:`10^{30}` after a jump
    of the reset form (15) to zero, and such inputs make a PPO policy's outputs NaN in its first update.

    Returns the experiment's result (``.trainer_result`` holds tianshou's ``InfoStats``).
    """
    import torch  # noqa: F401  (tianshou's networks)
    from tianshou.highlevel.config import OffPolicyTrainingConfig, OnPolicyTrainingConfig
    from tianshou.highlevel.env import EnvFactoryRegistered, VectorEnvType
    from tianshou.highlevel.experiment import DQNExperimentBuilder, ExperimentConfig, PPOExperimentBuilder

    import petic_env  # noqa: F401  (registers the ids)
    from petic_env.errors import ConfigError

    if algorithm not in ("dqn", "ppo"):
        raise ConfigError("algorithm", f"expected 'dqn' or 'ppo', got {algorithm!r}")
    class SymlogEnvFactory(EnvFactoryRegistered):
        """The registered id with symlog observations (a learning signal outside the env, as in ``train/``)."""

        def _create_env(self, mode: Any) -> Any:
            import gymnasium as gym

            env = super()._create_env(mode)
            space = gym.spaces.Box(-np.inf, np.inf, env.observation_space.shape, np.float32)
            return gym.wrappers.TransformObservation(env, _symlog, space)

    factory = (SymlogEnvFactory if symlog else EnvFactoryRegistered)(task=env_id, venv_type=VectorEnvType.DUMMY,
                                                                    **env_kwargs)
    exp_cfg = ExperimentConfig(seed=seed, device="cpu", persistence_enabled=False, log_file_enabled=False,
                               watch=False)
    common = dict(max_epochs=1, epoch_num_steps=steps, num_training_envs=1, num_test_envs=1,
                  test_step_num_episodes=1, buffer_size=max(steps, 64), collection_step_num_env_steps=32)
    if algorithm == "dqn":
        builder = DQNExperimentBuilder(factory, exp_cfg, OffPolicyTrainingConfig(batch_size=32, **common))
        builder = builder.with_model_factory_default(hidden_sizes=(hidden,))
    else:
        from tianshou.highlevel.params.algorithm_params import PPOParams

        builder = PPOExperimentBuilder(factory, exp_cfg, OnPolicyTrainingConfig(batch_size=32, **common))
        # the step rewards are tens to hundreds in magnitude: scale the returns and clip the gradients
        # (tianshou's defaults do neither, and the first update then makes the policy's outputs NaN)
        builder = builder.with_ppo_params(PPOParams(return_scaling=True, max_grad_norm=0.5, lr=3e-4))
        builder = builder.with_actor_factory_default(hidden_sizes=(hidden,)).with_critic_factory_default(
            hidden_sizes=(hidden,))
    return builder.build().run()
