"""Environment contenders: the ParallelEnv against PettingZoo MPE ``simple_spread``, the batched vector env,
and stable-baselines3 PPO on the batched VecEnv against ``DummyVecEnv`` of single envs."""

from __future__ import annotations

import numpy as np

__all__ = ["mpe_module", "mpe_stepper", "parallel_stepper", "ppo_runner", "vector_stepper"]

#: Where MPE's ``simple_spread`` lives, newest layout first: mpe2 1.2 renamed it ``simple_spread_v4``
#: (same world, rewards and defaults as v3; new optional partial-observability arguments), mpe2 1.1
#: has ``simple_spread_v3``, PettingZoo < 1.25 shipped it as ``pettingzoo.mpe``.
MPE_CANDIDATES = ("mpe2.simple_spread_v4", "mpe2.simple_spread_v3", "pettingzoo.mpe.simple_spread_v3")


def mpe_module():  # noqa: ANN201
    """The ``simple_spread`` module of the installed MPE (:data:`MPE_CANDIDATES`, first importable).

    Raises
    ------
    ImportError
        Naming every place tried and the install command, when none imports.
    """
    import importlib

    errors = []
    for name in MPE_CANDIDATES:
        try:
            return importlib.import_module(name)
        except ImportError as exc:
            errors.append(f"{name}: {exc}")
    raise ImportError("MPE simple_spread is not installed (pip install -e \".[bench]\" torch==2.13.0 installs "
                      "mpe2); tried " + "; ".join(errors))


def parallel_stepper(actions: str, n_steps: int = 500, backend: str = "numba"):  # noqa: ANN201
    """``step()`` calls per run of the PETIC ParallelEnv (4 agents): ``fixed`` valid actions, ``sampled``
    from the action spaces, or the ``reference`` PETM policy from the observations; ``backend`` of the core
    (``numba``: the compiled chunked step with one env)."""
    import petic_env
    from agents import make_reference_policy

    env = petic_env.parallel_env(action_mode="trigger", backend=backend)
    obs, _ = env.reset(seed=0)
    policy = make_reference_policy("petm", env)
    fixed = {a: 1 for a in env.possible_agents}
    state = {"obs": obs}

    def run() -> float:
        for _ in range(n_steps):
            if not env.agents:
                state["obs"], _ = env.reset()
            if actions == "fixed":
                act = fixed
            elif actions == "sampled":
                act = {a: env.action_space(a).sample() for a in env.agents}
            else:
                act = policy.compute_action(state["obs"])
            state["obs"], *_ = env.step(act)
        return n_steps
    return run


def mpe_stepper(actions: str, n_steps: int = 500, n_agents: int = 4):  # noqa: ANN201
    """``step()`` calls per run of MPE ``simple_spread`` (``n_agents`` agents, parallel API; :func:`mpe_module`)."""
    env = mpe_module().parallel_env(N=n_agents, max_cycles=25, continuous_actions=False)
    env.reset(seed=0)
    for a in env.possible_agents:
        env.action_space(a).seed(0)
    fixed = {a: 0 for a in env.possible_agents}

    def run() -> float:
        for _ in range(n_steps):
            if not env.agents:
                env.reset()
            act = fixed if actions == "fixed" else {a: env.action_space(a).sample() for a in env.agents}
            env.step(act)
        return n_steps
    return run


def vector_stepper(B: int, n_steps: int | None = None, episodes: int | None = None,  # noqa: ANN201
                   backend: str = "numba"):
    """Agent-steps (``B * N`` per ``step()``) of the batched vector env, fixed valid actions (every agent
    fires every period); a run is ``n_steps`` steps, or ``episodes`` whole episodes (the envs run in
    lock-step and autoreset together, so every run then covers the same phases of an episode)."""
    from petic_env.envs import PeticVectorEnv

    if (n_steps is None) == (episodes is None):
        raise ValueError("give exactly one of n_steps and episodes")
    # same-step autoreset: `episodes * n_instants` steps then cover whole episodes, with no reset steps
    v = PeticVectorEnv(num_envs=B, view="agent_trigger", backend=backend, autoreset_mode="SameStep")
    v.reset(seed=0)
    if episodes is not None:
        n_steps = episodes * v.core.n_instants
    act = np.ones((B, v.core.N), dtype=np.int8)

    def run() -> float:
        for _ in range(n_steps):
            v.step(act)
        return n_steps * B * v.core.N
    return run


def null_vec_env(like):  # noqa: ANN001, ANN201 - SB3 VecEnv
    """A stable-baselines3 ``VecEnv`` with the spaces of ``like`` whose ``step`` costs nothing: constant
    observations, zero rewards, no episode end. PPO on it measures SB3's own per-step cost (policy forward,
    rollout buffer, callbacks), the ceiling of any environment's rollout rate."""
    from stable_baselines3.common.vec_env import VecEnv

    class NullVecEnv(VecEnv):
        def __init__(self) -> None:
            super().__init__(like.num_envs, like.observation_space, like.action_space)
            self.render_mode = None
            self._obs = np.zeros((like.num_envs, *like.observation_space.shape), like.observation_space.dtype)
            self._rew = np.zeros(like.num_envs, np.float32)
            self._done = np.zeros(like.num_envs, bool)

        def reset(self) -> np.ndarray:
            return self._obs.copy()

        def step_async(self, actions: np.ndarray) -> None:
            pass

        def step_wait(self):  # noqa: ANN202
            return self._obs.copy(), self._rew.copy(), self._done.copy(), [{} for _ in range(self.num_envs)]

        def close(self) -> None:
            pass

        def get_attr(self, attr_name: str, indices=None) -> list:  # noqa: ANN001
            return [getattr(self, attr_name)] * self.num_envs

        def set_attr(self, attr_name: str, value, indices=None) -> None:  # noqa: ANN001
            setattr(self, attr_name, value)

        def env_method(self, method_name: str, *args, indices=None, **kwargs) -> list:  # noqa: ANN001, ANN002, ANN003
            return [None] * self.num_envs

        def env_is_wrapped(self, wrapper_class, indices=None) -> list:  # noqa: ANN001
            return [False] * self.num_envs

    like.close()
    return NullVecEnv()


def ppo_runner(kind: str, n_envs: int, phase: str, n_steps: int = 64, iterations: int = 2):  # noqa: ANN201
    """SB3 PPO timesteps per run: ``phase="rollout"`` (``collect_rollouts`` only) or ``"train"`` (``learn``);
    ``kind`` ``batched`` (the batched VecEnv), ``dummy`` (``DummyVecEnv`` of single envs) or ``null``
    (:func:`null_vec_env`)."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    import petic_env  # noqa: F401 - registers the ids
    from petic_env.envs import make_sb3_vec_env

    torch.set_num_threads(1)
    if kind == "batched":
        venv = make_sb3_vec_env(n_envs, view="trigger")
    elif kind == "null":
        venv = null_vec_env(make_sb3_vec_env(n_envs, view="trigger"))
    else:
        venv = DummyVecEnv([lambda: gym.make("petic_env/PETIC-Trigger-v0") for _ in range(n_envs)])
    venv.seed(0)
    model = PPO("MlpPolicy", venv, n_steps=n_steps, batch_size=n_steps * n_envs // 4, n_epochs=2, seed=0,
                device="cpu", verbose=0)
    total = n_steps * n_envs * iterations

    def run() -> float:
        if phase == "train":
            model.learn(total_timesteps=total, reset_num_timesteps=False)
            return total
        _, callback = model._setup_learn(total, None, reset_num_timesteps=False)
        callback.on_training_start(locals(), globals())
        for _ in range(iterations):
            model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=n_steps)
        return total
    return run
