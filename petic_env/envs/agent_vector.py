"""Parameter sharing without copies: every follower of every env as one slot of an SB3 ``VecEnv``.

``B`` PETIC environments with ``N`` followers become ``B*N`` slots: slot
``b*N + i`` is follower ``i`` of environment ``b``, with the per-agent
observation and action spaces of :class:`~petic_env.envs.parallel.PeticParallelEnv`.
One policy trained on it is shared by UAVs and UGVs (their observations live
in the same virtual space). This is what SuperSuit's
``pettingzoo_env_to_vec_env_v1`` + ``concat_vec_envs_v1`` produce from the
ParallelEnv, but stepped as one batched simulation.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding

from petic_env.envs.config import EnvConfig
from petic_env.envs.core import PeticCore
from petic_env.errors import ConfigError

__all__ = ["make_sb3_agent_vec_env"]


def make_sb3_agent_vec_env(num_envs: int = 8, **config: Any):  # noqa: ANN201 - SB3 VecEnv
    """SB3 ``VecEnv`` of ``num_envs * N`` follower slots (see module docstring).

    ``config``: arguments of :class:`~petic_env.envs.core.EnvConfig`
    (``action_mode``, ``coordination``, reward weights, ...).
    """
    from stable_baselines3.common.vec_env import VecEnv

    cfg = EnvConfig.from_kwargs(config, extra=("num_envs",))
    if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
        raise ConfigError("num_envs", f"expected a positive integer, got {num_envs!r}")

    class PeticAgentVecEnv(VecEnv):
        def __init__(self) -> None:
            self.core = PeticCore(cfg, num_envs=num_envs)
            self.config = cfg
            self.render_mode = None
            self.B, self.N = num_envs, self.core.N
            obs = spaces.Box(-np.inf, np.inf, (self.core.obs_dim,), np.float32)  # clipped at +-1e30 inside
            low, high = cfg.action_bounds
            self._low, self._high = np.array(low), np.array(high)
            if cfg.action_mode == "trigger":
                act: spaces.Space = spaces.Discrete(2)
            else:  # per follower: (1,), or [fire, k_i] for impulse
                act = spaces.Box(np.array(low, np.float32), np.array(high, np.float32), (len(low),), np.float32)
            super().__init__(self.B * self.N, obs, act)
            self._rngs = [seeding.np_random(None)[0] for _ in range(self.B)]
            self._actions: np.ndarray | None = None

        def reset(self) -> np.ndarray:
            if any(s is not None for s in self._seeds):
                base = [s for s in self._seeds[::self.N]]
                self._rngs = [seeding.np_random(s)[0] for s in base]
            self._reset_seeds()
            self.core.reset(np.ones(self.B, dtype=bool), self._rngs)
            return self.core.observations().reshape(self.B * self.N, -1)

        def seed(self, seed: int | None = None) -> list[int | None]:
            if seed is None:
                return [None] * self.num_envs
            # env b gets seed + b; its N slots share it
            self._seeds = [seed + b for b in range(self.B) for _ in range(self.N)]
            return self._seeds

        def step_async(self, actions: np.ndarray) -> None:
            self._actions = np.asarray(actions)

        def step_wait(self):  # noqa: ANN202
            w = self.config.action_width
            a = self._actions.reshape(self.B, self.N, w)
            if self.config.action_mode == "trigger":
                a = a.reshape(self.B, self.N).astype(np.int64)
            else:  # SB3 clips Box actions itself; the clip guards against float round-off (action_clipping)
                if self.config.action_clipping and np.isfinite(a).all():  # NaN and inf are refused by the step
                    a = np.clip(a, self._low, self._high)
                a = a.transpose(0, 2, 1).reshape(self.B, w * self.N)  # the core's row: entry-major
            out = self.core.step(self.core.check_action(a, "actions"), "actions")
            done_env = out["truncated"]
            obs = self.core.observations()
            infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
            if done_env.any():
                final = obs.copy()
                self.core.reset(done_env)
                obs = np.where(done_env[:, None, None], self.core.observations(), obs)
                for b in np.flatnonzero(done_env):
                    for i in range(self.N):  # once per finished episode, not per step
                        infos[b * self.N + i] = {"terminal_observation": final[b, i],
                                                 "TimeLimit.truncated": True,
                                                 "diverged": bool(out["diverged"][b])}
            dones = np.repeat(done_env, self.N)
            return (obs.reshape(self.num_envs, -1), out["reward"].reshape(-1).astype(np.float32), dones, infos)

        def close(self) -> None:
            pass

        def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
            return [getattr(self, attr_name)] * len(self._idx(indices))

        def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
            setattr(self, attr_name, value)

        def env_method(self, method_name: str, *args: Any, indices: Any = None, **kwargs: Any) -> list[Any]:
            return [getattr(self, method_name)(*args, **kwargs)] * len(self._idx(indices))

        def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
            return [False] * len(self._idx(indices))

        def _idx(self, indices: Any) -> list[int]:
            if indices is None:
                return list(range(self.num_envs))
            return [indices] if isinstance(indices, int) else list(indices)

    return PeticAgentVecEnv()
