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
runs either algorithm for a few hundred steps (``tests/test_integrations_skrl.py``);
``train/skrl_marl.py`` (the suite's ``ippo-threshold`` / ``mappo-threshold``) trains the
same models (:func:`build_agent`) on :func:`make_parallel_env`'s learning view
(:class:`LearningView`: symlog observations and state, Box actions in :math:`[-1, 1]`).
Needs the ``[skrl]`` extra.
"""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np

__all__ = ["LearningView", "build_agent", "make_parallel_env", "model_classes", "policy_model", "train_ippo_mappo"]

ALGORITHMS = ("ippo", "mappo")


def _symlog(x: Any) -> np.ndarray:
    return (np.sign(x) * np.log1p(np.abs(x))).astype(np.float32)


class LearningView:
    """A PettingZoo ParallelEnv around :class:`~petic_env.envs.parallel.PeticParallelEnv` for learning, outside
    the env itself (as ``train/common.py`` does for SB3): observations and ``state()`` through
    :math:`\\mathrm{sign}(x)\\log(1 + |x|)` (``symlog``), and, with ``action_rescale``, Box actions in
    :math:`[-1, 1]^d` reaching the env as :math:`\\ell + (\\mathrm{clip}(a, -1, 1) + 1)(h - \\ell)/2` (a Gaussian
    policy then starts at the box's middle). ``episodes`` collects ``(timesteps, return, length)`` of every
    finished episode (the return of the first agent's reward: the team's with ``team_reward``); ``timesteps``
    counts the steps taken (settable, for a resumed run)."""

    metadata = {"name": "petic_learning_view"}

    def __init__(self, env: Any, symlog: bool = True, action_rescale: bool = False) -> None:
        from gymnasium import spaces

        self.env, self.symlog, self.action_rescale = env, symlog, action_rescale
        self.possible_agents = list(env.possible_agents)
        self.observation_spaces = dict(env.observation_spaces)
        self.state_space = env.state_space
        self.boxes: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        if action_rescale:
            self.action_spaces = {}
            for a in self.possible_agents:
                box = env.action_spaces[a]
                if not isinstance(box, spaces.Box) or not (np.all(np.isfinite(box.low))
                                                           and np.all(np.isfinite(box.high))):
                    from petic_env.errors import ConfigError

                    raise ConfigError("action_rescale", f"expected bounded Box actions (threshold, gain), got {box}")
                self.boxes[a] = (np.asarray(box.low, np.float64), np.asarray(box.high, np.float64))
                self.action_spaces[a] = spaces.Box(-1.0, 1.0, box.shape, np.float32)
        else:
            self.action_spaces = dict(env.action_spaces)
        self.timesteps = 0
        self.episodes: list[tuple[int, float, int]] = []
        self._ret, self._len = 0.0, 0

    @property
    def unwrapped(self) -> LearningView:
        return self  # skrl reads the spaces of ``env.unwrapped``: this view's, not the env's

    @property
    def agents(self) -> list[str]:
        return self.env.agents

    def observation_space(self, agent: str) -> Any:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> Any:
        return self.action_spaces[agent]

    def _obs(self, obs: dict[str, Any]) -> dict[str, Any]:
        return {a: _symlog(v) for a, v in obs.items()} if self.symlog else obs

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        obs, infos = self.env.reset(seed=seed, options=options)
        self._ret, self._len = 0.0, 0
        return self._obs(obs), infos

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if self.action_rescale:
            actions = {a: self._to_box(a, v) for a, v in actions.items()}
        obs, rew, term, trunc, infos = self.env.step(actions)
        self.timesteps += 1
        self._ret += float(rew[self.possible_agents[0]]) if rew else 0.0
        self._len += 1
        if any(term.values()) or any(trunc.values()) or not self.env.agents:
            self.episodes.append((self.timesteps, self._ret, self._len))
            self._ret, self._len = 0.0, 0
        return self._obs(obs), rew, term, trunc, infos

    def _to_box(self, agent: str, a: Any) -> np.ndarray:
        low, high = self.boxes[agent]
        x = np.clip(np.asarray(a, np.float64).reshape(low.shape), -1.0, 1.0)
        return np.clip(low + (x + 1.0) * 0.5 * (high - low), low, high).astype(np.float32)

    def state(self) -> np.ndarray:
        s = self.env.state()
        return _symlog(s) if self.symlog else s

    def render(self) -> Any:
        return self.env.render()

    def close(self) -> None:
        self.env.close()


def make_parallel_env(symlog: bool = False, action_rescale: bool = False, **config: Any):  # noqa: ANN201
    """skrl's ``wrap_env(petic_env.parallel_env(**config), wrapper="pettingzoo")``; Box modes clip by default.
    With ``symlog`` or ``action_rescale`` the env is seen through :class:`LearningView` (``wrapped._env``)."""
    from skrl.envs.wrappers.torch import wrap_env

    from petic_env.envs import parallel_env

    if config.get("action_mode", "trigger") != "trigger":
        config.setdefault("action_clipping", True)
    env = parallel_env(**config)
    if symlog or action_rescale:
        env = LearningView(env, symlog=symlog, action_rescale=action_rescale)
    return wrap_env(env, wrapper="pettingzoo")


@cache
def model_classes() -> tuple[type, type, type]:
    """``(GaussianPolicy, CategoricalPolicy, Value)``: skrl models of one hidden layer of ``hidden`` tanh units.

    ``GaussianPolicy(observation_space, action_space, device, hidden=32)``: the mean from the agent's observation
    and a state-free ``log_std`` per action, no clipping by skrl (the env or :class:`LearningView` clips);
    ``CategoricalPolicy``: the logits (trigger mode). ``Value(observation_space, action_space, device, hidden=32,
    centralised=False)``: a value net of the agent's own observation (IPPO) or, ``centralised``, of the global
    ``state()`` (MAPPO's critic). :func:`policy_model` picks the policy for an action space."""
    import torch
    from skrl.models.torch import CategoricalMixin, DeterministicMixin, GaussianMixin, Model

    def mlp(n_in: int, n_out: int, hidden: int) -> torch.nn.Module:
        return torch.nn.Sequential(torch.nn.Linear(n_in, hidden), torch.nn.Tanh(), torch.nn.Linear(hidden, n_out))

    class GaussianPolicy(GaussianMixin, Model):
        def __init__(self, observation_space, action_space, device, hidden: int = 32) -> None:  # noqa: ANN001
            Model.__init__(self, observation_space=observation_space, action_space=action_space, device=device)
            GaussianMixin.__init__(self, clip_actions=False, clip_log_std=True, min_log_std=-5.0, max_log_std=1.0)
            self.log_std = torch.nn.Parameter(torch.zeros(self.num_actions))
            self.net = mlp(self.num_observations, self.num_actions, hidden)

        def compute(self, inputs, role=""):  # noqa: ANN001, ANN201
            return self.net(inputs["observations"]), {"log_std": self.log_std}

    class CategoricalPolicy(CategoricalMixin, Model):
        def __init__(self, observation_space, action_space, device, hidden: int = 32) -> None:  # noqa: ANN001
            Model.__init__(self, observation_space=observation_space, action_space=action_space, device=device)
            CategoricalMixin.__init__(self, unnormalized_log_prob=True)
            self.net = mlp(self.num_observations, self.num_actions, hidden)

        def compute(self, inputs, role=""):  # noqa: ANN001, ANN201
            return self.net(inputs["observations"]), {}

    class Value(DeterministicMixin, Model):
        """MAPPO: a centralised critic of the global state; IPPO: each agent's own observation."""

        def __init__(self, observation_space, action_space, device, hidden: int = 32,  # noqa: ANN001
                     centralised: bool = False) -> None:
            Model.__init__(self, observation_space=observation_space, action_space=action_space, device=device)
            DeterministicMixin.__init__(self)
            self.centralised = centralised
            self.net = mlp(self.num_observations, 1, hidden)

        def compute(self, inputs, role=""):  # noqa: ANN001, ANN201
            return self.net(inputs["states"] if self.centralised else inputs["observations"]), {}

    return GaussianPolicy, CategoricalPolicy, Value


def policy_model(observation_space: Any, action_space: Any, device: Any = "cpu", hidden: int = 32) -> Any:
    """The policy of :func:`model_classes` for ``action_space``: categorical for ``Discrete``, else Gaussian."""
    from gymnasium import spaces

    gaussian, categorical, _ = model_classes()
    cls = categorical if isinstance(action_space, spaces.Discrete) else gaussian
    return cls(observation_space, action_space, device, hidden)


def build_agent(algorithm: str, env: Any, hidden: int = 32, rollouts: int = 64, learning_epochs: int = 2,
                mini_batches: int = 2, discount_factor: float | None = None, learning_rate: float | None = None,
                scale_values: bool = False, directory: str = "") -> tuple[Any, dict[str, dict[str, Any]]]:
    """skrl's ``IPPO`` or ``MAPPO`` on the wrapped env ``env``: a policy and a value net per agent
    (:func:`model_classes`; MAPPO's value nets read ``state()``), a rollout memory of ``rollouts`` steps per agent,
    ``learning_epochs`` x ``mini_batches`` updates per rollout; ``discount_factor`` and ``learning_rate`` (``None``:
    skrl's defaults), ``scale_values`` (skrl's ``RunningStandardScaler`` on the values: returns of very different
    scales), no TensorBoard writer and no checkpoints of skrl's own (``directory``: its experiment folder).
    Returns ``(agent, models)``; ``models[agent]`` is ``{"policy", "value"}``."""
    from skrl.memories.torch import RandomMemory
    from skrl.multi_agents.torch.ippo import IPPO, IPPO_CFG
    from skrl.multi_agents.torch.mappo import MAPPO, MAPPO_CFG

    if algorithm not in ALGORITHMS:
        from petic_env.errors import ConfigError

        raise ConfigError("algorithm", f"expected 'ippo' or 'mappo', got {algorithm!r}")
    Value = model_classes()[2]
    agents = env.possible_agents
    mappo = algorithm == "mappo"
    models = {}
    for a in agents:
        models[a] = {"policy": policy_model(env.observation_spaces[a], env.action_spaces[a], env.device, hidden),
                     "value": Value(env.state_spaces[a] if mappo else env.observation_spaces[a],
                                    env.action_spaces[a], env.device, hidden, mappo)}
    memories = {a: RandomMemory(memory_size=rollouts, num_envs=env.num_envs, device=env.device) for a in agents}
    cfg = MAPPO_CFG() if mappo else IPPO_CFG()
    cfg.rollouts = rollouts
    cfg.learning_epochs = learning_epochs
    cfg.mini_batches = mini_batches
    if discount_factor is not None:
        cfg.discount_factor = discount_factor
    if learning_rate is not None:
        cfg.learning_rate = learning_rate
    if scale_values:
        from skrl.resources.preprocessors.torch import RunningStandardScaler

        cfg.value_preprocessor = RunningStandardScaler
        cfg.value_preprocessor_kwargs = {a: {"size": 1, "device": env.device} for a in agents}
    cfg.experiment.write_interval = 0  # no TensorBoard writer or checkpoints of skrl's own
    cfg.experiment.checkpoint_interval = 0
    if directory:
        cfg.experiment.directory = directory
    _per_agent_empty_dicts(cfg, agents)
    kw = dict(possible_agents=agents, models=models, memories=memories, observation_spaces=env.observation_spaces,
              action_spaces=env.action_spaces, device=env.device, cfg=cfg)
    agent = (MAPPO if mappo else IPPO)(state_spaces=env.state_spaces, **kw)
    return agent, models


def train_ippo_mappo(algorithm: str = "mappo", timesteps: int = 300, seed: int = 0, hidden: int = 32,
                     rollouts: int = 64, **config: Any) -> dict[str, Any]:
    """Train skrl's ``IPPO`` or ``MAPPO`` for ``timesteps`` env steps with its ``SequentialTrainer``
    (:func:`build_agent`: Gaussian or categorical policies and a value net per agent; ``config``: env arguments).

    Returns ``{"agent", "env", "timesteps", "models", "initial_policy"}`` (the policies' parameters before training).
    """
    from skrl.trainers.torch import SequentialTrainer
    from skrl.utils import set_seed

    if algorithm not in ALGORITHMS:
        from petic_env.errors import ConfigError

        raise ConfigError("algorithm", f"expected 'ippo' or 'mappo', got {algorithm!r}")
    set_seed(seed)
    env = make_parallel_env(**config)
    agent, models = build_agent(algorithm, env, hidden=hidden, rollouts=rollouts)
    agents = env.possible_agents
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
