"""skrl: the PETIC ParallelEnv through skrl's PettingZoo wrapper, for its multi-agent IPPO and MAPPO.

.. code-block:: python

    import petic_env
    from skrl.envs.wrappers.torch import wrap_env

    env = wrap_env(petic_env.parallel_env(action_mode="threshold", action_clipping=True), wrapper="pettingzoo")
    # env.observation_spaces / env.action_spaces / env.state_spaces: dicts by agent, as skrl's agents take them

skrl reads the ParallelEnv's ``observation_spaces`` / ``action_spaces`` dicts and
``state()`` (MAPPO's shared critic). It does not clip Box actions to the action
space by default, so the Box modes (``threshold``, ``gain``) take
``action_clipping=True`` (NaN is still rejected). :func:`train_ippo_mappo`
runs either algorithm for a few hundred steps (``tests/test_integrations_skrl.py``).
Needs the ``[skrl]`` extra.
"""

from __future__ import annotations

from typing import Any

__all__ = ["make_parallel_env", "train_ippo_mappo"]


def make_parallel_env(**config: Any):  # noqa: ANN201 - skrl MultiAgentEnvWrapper
    """skrl's ``wrap_env(petic_env.parallel_env(**config), wrapper="pettingzoo")``; Box modes clip by default."""
    from skrl.envs.wrappers.torch import wrap_env

    from petic_env.envs import parallel_env

    if config.get("action_mode", "trigger") != "trigger":
        config.setdefault("action_clipping", True)
    return wrap_env(parallel_env(**config), wrapper="pettingzoo")


def train_ippo_mappo(algorithm: str = "mappo", timesteps: int = 300, seed: int = 0, hidden: int = 32,
                     rollouts: int = 64, **config: Any) -> dict[str, Any]:
    """Train skrl's ``IPPO`` or ``MAPPO`` for ``timesteps`` env steps with its ``SequentialTrainer``
    (shared-architecture Gaussian or categorical policies and a value net per agent; ``config``: env arguments).

    Returns ``{"agent", "env", "timesteps", "models", "initial_policy"}`` (the policies' parameters before training).
    """
    import torch
    from skrl.memories.torch import RandomMemory
    from skrl.models.torch import CategoricalMixin, DeterministicMixin, GaussianMixin, Model
    from skrl.multi_agents.torch.ippo import IPPO, IPPO_CFG
    from skrl.multi_agents.torch.mappo import MAPPO, MAPPO_CFG
    from skrl.trainers.torch import SequentialTrainer
    from skrl.utils import set_seed

    if algorithm not in ("ippo", "mappo"):
        from petic_env.errors import ConfigError

        raise ConfigError("algorithm", f"expected 'ippo' or 'mappo', got {algorithm!r}")
    set_seed(seed)
    env = make_parallel_env(**config)
    discrete = config.get("action_mode", "trigger") == "trigger"

    def mlp(n_in: int, n_out: int) -> torch.nn.Module:
        return torch.nn.Sequential(torch.nn.Linear(n_in, hidden), torch.nn.Tanh(), torch.nn.Linear(hidden, n_out))

    class Policy(CategoricalMixin if discrete else GaussianMixin, Model):
        def __init__(self, observation_space, action_space, device):  # noqa: ANN001
            Model.__init__(self, observation_space=observation_space, action_space=action_space, device=device)
            if discrete:
                CategoricalMixin.__init__(self, unnormalized_log_prob=True)
            else:
                GaussianMixin.__init__(self, clip_actions=False, clip_log_std=True, min_log_std=-5.0, max_log_std=1.0)
                self.log_std = torch.nn.Parameter(torch.zeros(self.num_actions))
            self.net = mlp(self.num_observations, self.num_actions)

        def compute(self, inputs, role):  # noqa: ANN001, ANN201
            out = self.net(inputs["observations"])
            return (out, {}) if discrete else (out, {"log_std": self.log_std})

    class Value(DeterministicMixin, Model):
        """MAPPO: a centralised critic of the global state; IPPO: each agent's own observation."""

        def __init__(self, observation_space, action_space, device):  # noqa: ANN001
            Model.__init__(self, observation_space=observation_space, action_space=action_space, device=device)
            DeterministicMixin.__init__(self)
            self.net = mlp(self.num_observations, 1)

        def compute(self, inputs, role):  # noqa: ANN001, ANN201
            return self.net(inputs["states"] if algorithm == "mappo" else inputs["observations"]), {}

    agents = env.possible_agents
    memories = {a: RandomMemory(memory_size=rollouts, num_envs=env.num_envs, device=env.device) for a in agents}
    if algorithm == "mappo":
        cfg = MAPPO_CFG()
        state_space = env.state_spaces
        models = {a: {"policy": Policy(env.observation_spaces[a], env.action_spaces[a], env.device),
                      "value": Value(state_space[a], env.action_spaces[a], env.device)} for a in agents}
    else:
        cfg = IPPO_CFG()
        models = {a: {"policy": Policy(env.observation_spaces[a], env.action_spaces[a], env.device),
                      "value": Value(env.observation_spaces[a], env.action_spaces[a], env.device)} for a in agents}
    cfg.rollouts = rollouts
    cfg.learning_epochs = 2
    cfg.mini_batches = 2
    cfg.experiment.write_interval = 0  # no TensorBoard writer or checkpoints for the short runs
    cfg.experiment.checkpoint_interval = 0
    _per_agent_empty_dicts(cfg, agents)
    kw = dict(possible_agents=agents, models=models, memories=memories, observation_spaces=env.observation_spaces,
              action_spaces=env.action_spaces, device=env.device, cfg=cfg)
    agent = (MAPPO if algorithm == "mappo" else IPPO)(state_spaces=env.state_spaces, **kw)
    initial = {a: [p.detach().clone() for p in models[a]["policy"].parameters()] for a in agents}
    trainer = SequentialTrainer(env=env, agents=agent, cfg={"timesteps": timesteps, "headless": True,
                                                            "disable_progressbar": True,
                                                            "close_environment_at_exit": False})
    trainer.train()
    return {"agent": agent, "env": env, "timesteps": timesteps, "initial_policy": initial, "models": models}


def _per_agent_empty_dicts(cfg: Any, agents: list[str]) -> None:
    """skrl 2.1's ``expand`` takes an empty dict field (its defaults for the ``*_kwargs`` fields) for a
    per-agent dict that misses every agent and raises; give each agent its own empty dict instead."""
    import dataclasses

    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if isinstance(value, dict) and not value:
            setattr(cfg, f.name, {a: {} for a in agents})
