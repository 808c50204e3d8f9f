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
    """AgileRL's ``AsyncPettingZooVecEnv`` of PETIC ParallelEnvs.

    Parameters
    ----------
    num_envs : int
        Envs, each in its own subprocess.
    **config : Any
        Arguments of :func:`petic_env.parallel_env`, the same for every env.

    Returns
    -------
    agilerl.vector.pz_async_vec_env.AsyncPettingZooVecEnv
        The vectorised env (``reset(seed=s)`` seeds worker ``i`` with ``s + i``).
    """
    from agilerl.vector.pz_async_vec_env import AsyncPettingZooVecEnv

    from petic_env.envs import parallel_env

    return AsyncPettingZooVecEnv([lambda: parallel_env(**config) for _ in range(num_envs)])


def vec_states(vec_env: Any) -> np.ndarray:
    """The global state of every env of an AgileRL vectorised env.

    Parameters
    ----------
    vec_env : Any
        An AgileRL PettingZoo vector env whose envs have ``state()`` (:func:`make_vec_env`).

    Returns
    -------
    numpy.ndarray
        ``np.stack(vec_env.call("state"))``, shape ``(num_envs, state_dim)``.
    """
    return np.stack(vec_env.call("state"))


def train_ippo(num_envs: int = 2, max_steps: int = 300, seed: int = 0, hidden: int = 32,
               **config: Any) -> tuple[list, list]:
    """AgileRL's IPPO on :func:`make_vec_env` for ``max_steps`` steps (one agent, no evolution).

    The population comes from ``IPPO.population`` (AgileRL 2.58's replacement of the deprecated
    ``agilerl.utils.utils.create_population``), trained by ``train_multi_agent_on_policy``.

    Parameters
    ----------
    num_envs : int
        Envs of the vectorised env, each in its own subprocess.
    max_steps : int
        Env steps to train for (over all envs); an evolution step every ``max_steps // 2``.
    seed : int
        Seed of torch and of the envs' reset.
    hidden : int
        Width of the encoder's and the heads' hidden layer.
    **config : Any
        Arguments of :func:`petic_env.parallel_env`.

    Returns
    -------
    tuple[list, list]
        ``(population, fitnesses)`` as ``train_multi_agent_on_policy`` returns them.
    """
    import torch
    from agilerl.algorithms import IPPO
    from agilerl.training.train_multi_agent_on_policy import train_multi_agent_on_policy

    torch.manual_seed(seed)
    env = make_vec_env(num_envs, **config)
    try:
        env.reset(seed=seed)
        agents = list(env.possible_agents)
        net = {"latent_dim": 16, "encoder_config": {"hidden_size": [hidden]}, "head_config": {"hidden_size": [hidden]}}
        pop = IPPO.population(size=1, observation_space=[env.single_observation_space(a) for a in agents],
                              action_space=[env.single_action_space(a) for a in agents], agent_ids=agents,
                              net_config=net, batch_size=32, learn_step=64, lr=1e-3, gamma=0.99, gae_lambda=0.95,
                              action_std_init=0.6, clip_coef=0.2, ent_coef=0.01, vf_coef=0.5, max_grad_norm=0.5,
                              target_kl=None, update_epochs=2)
        return train_multi_agent_on_policy(env, "petic", "IPPO", pop, max_steps=max_steps, evo_steps=max_steps // 2,
                                           eval_loop=1, verbose=False, sum_scores=True)
    finally:
        env.close()
