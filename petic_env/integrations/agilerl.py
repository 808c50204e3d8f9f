"""AgileRL: the PETIC ParallelEnv in AgileRL's vectorised PettingZoo env, the global state, and IPPO.

.. code-block:: python

    from agilerl.vector.pz_async_vec_env import AsyncPettingZooVecEnv
    import petic_env

    env = AsyncPettingZooVecEnv([lambda: petic_env.parallel_env(infos="lean") for _ in range(4)])
    obs, info = env.reset(seed=0)
    states = vec_states(env)       # (4, N (2m + 4) + 1): np.stack(env.call("state"))

``AsyncPettingZooVecEnv`` runs each env in a subprocess and has no ``state()``
of its own; the envs' ``state()`` is reached through its ``call`` (one
round trip to every worker), as :func:`vec_states` does. :func:`train_ippo`
runs AgileRL's IPPO through ``train_multi_agent_on_policy`` for a few hundred
steps (``tests/test_integrations_agilerl.py``). Needs the ``[agilerl]`` extra
(AgileRL 2.58 pins PettingZoo 1.26.1: its own environment).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["make_vec_env", "train_ippo", "vec_states"]


def make_vec_env(num_envs: int = 2, **config: Any):  # noqa: ANN201 - agilerl AsyncPettingZooVecEnv
    """``AsyncPettingZooVecEnv`` of ``num_envs`` PETIC ParallelEnvs (``config``: their arguments)."""
    from agilerl.vector.pz_async_vec_env import AsyncPettingZooVecEnv

    from petic_env.envs import parallel_env

    return AsyncPettingZooVecEnv([lambda: parallel_env(**config) for _ in range(num_envs)])


def vec_states(vec_env: Any) -> np.ndarray:
    """The global state of every env of an AgileRL vectorised env, ``(num_envs, state_dim)``."""
    return np.stack(vec_env.call("state"))


def train_ippo(num_envs: int = 2, max_steps: int = 300, seed: int = 0, hidden: int = 32,
               **config: Any) -> tuple[list, list]:
    """AgileRL's IPPO on :func:`make_vec_env` for ``max_steps`` steps (one agent, no evolution);
    returns ``(population, fitnesses)`` of ``train_multi_agent_on_policy``."""
    import torch
    from agilerl.training.train_multi_agent_on_policy import train_multi_agent_on_policy
    from agilerl.utils.utils import create_population

    torch.manual_seed(seed)
    env = make_vec_env(num_envs, **config)
    try:
        env.reset(seed=seed)
        agents = list(env.possible_agents)
        init_hp = {"POPULATION_SIZE": 1, "BATCH_SIZE": 32, "LEARN_STEP": 64, "LR": 1e-3, "GAMMA": 0.99,
                   "GAE_LAMBDA": 0.95, "ACTION_STD_INIT": 0.6, "CLIP_COEF": 0.2, "ENT_COEF": 0.01, "VF_COEF": 0.5,
                   "MAX_GRAD_NORM": 0.5, "TARGET_KL": None, "UPDATE_EPOCHS": 2, "AGENT_IDS": agents}
        net = {"latent_dim": 16, "encoder_config": {"hidden_size": [hidden]}, "head_config": {"hidden_size": [hidden]}}
        pop = create_population("IPPO", net, init_hp, observation_space=[env.single_observation_space(a) for a in agents],
                                action_space=[env.single_action_space(a) for a in agents], population_size=1,
                                num_envs=num_envs)
        return train_multi_agent_on_policy(env, "petic", "IPPO", pop, max_steps=max_steps, evo_steps=max_steps // 2,
                                           eval_loop=1, verbose=False, sum_scores=True)
    finally:
        env.close()
