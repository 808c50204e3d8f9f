"""Batched vector envs: ``B`` centralised views stepped as one simulation.

:class:`PeticVectorEnv` is a :class:`gymnasium.vector.VectorEnv` with
same-step autoreset (``metadata["autoreset_mode"] = SAME_STEP``): an env that
ends is reset inside the same ``step``, its last observation goes to
``infos["final_obs"]`` (mask ``infos["_final_obs"]``). Environment ``b``
seeded with ``s`` equals a single :class:`~petic_env.envs.gym_view.PeticGymEnv`
seeded with ``s``. :func:`make_sb3_vec_env` adapts it to stable-baselines3's
``VecEnv`` (``terminal_observation`` and ``TimeLimit.truncated`` in infos).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from petic_env.envs.core import PeticCore
from petic_env.envs.gym_view import actions_to_matrix, gym_spaces, view_config
from petic_env.errors import ConfigError

__all__ = ["PeticVectorEnv", "make_sb3_vec_env"]


class PeticVectorEnv(VectorEnv):
    """``num_envs`` PETIC views as one batched simulation (no per-env Python loop per step).

    Parameters
    ----------
    num_envs
        ``B``.
    view
        ``trigger``, ``agent_trigger``, ``threshold`` or ``gain`` (see :mod:`petic_env.envs.gym_view`).
    **config
        Arguments of :class:`~petic_env.envs.core.EnvConfig`.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 8, view: str = "trigger", **config: Any) -> None:
        if not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise ConfigError("num_envs", f"expected a positive integer, got {num_envs!r}")
        self.num_envs = int(num_envs)
        self.view = view
        self.config = view_config(view, config)
        self.core = PeticCore(self.config, num_envs=self.num_envs)
        self.single_observation_space, self.single_action_space = gym_spaces(view, self.core)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._rngs: list[np.random.Generator] = [seeding.np_random(None)[0] for _ in range(self.num_envs)]
        self._started = False

    def reset(self, *, seed: int | Sequence[int | None] | None = None,
              options: dict | None = None) -> tuple[np.ndarray, dict]:
        B = self.num_envs
        if seed is None:
            seeds: list[int | None] = [None] * B
        elif isinstance(seed, int | np.integer):
            seeds = [int(seed) + b for b in range(B)]
        else:
            seeds = list(seed)
            if len(seeds) != B:
                raise ConfigError("seed", f"expected {B} seeds, got {len(seeds)}")
        for b, s in enumerate(seeds):
            if s is not None or not self._started:
                self._rngs[b] = seeding.np_random(s)[0]
        self._started = True
        self.core.reset(np.ones(B, dtype=bool), self._rngs)
        return self.core.global_state(), self._infos(None)

    def _infos(self, out: dict[str, np.ndarray] | None) -> dict[str, Any]:
        core = self.core
        if out is None:
            return {"updates": core.total_updates.copy(), "messages": core.total_messages.copy(),
                    "W": core.W(), "t": core.loop.t.copy(), "diverged": ~core.loop.alive}
        return {"updates": out["updates"], "messages": out["messages"], "W": core.W(), "t": out["t"],
                "diverged": out["diverged"], "fired": out["fired"], "step_messages": out["step_messages"]}

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        out, obs, truncated, ended = self._advance(actions)
        infos = self._infos(out)
        if ended:
            infos["final_obs"] = obs.copy()
            infos["_final_obs"] = truncated.copy()
            infos["final_info"] = {k: np.copy(v) for k, v in infos.items() if k not in ("final_obs", "_final_obs")}
            obs = self._autoreset(obs, truncated)
        return obs, out["env_reward"], np.zeros(self.num_envs, dtype=bool), truncated, infos

    def _advance(self, actions: Any) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, bool]:
        """One step of every env, before autoreset: the core's outputs, the observation, ``truncated``
        (a copy) and whether any env ended."""
        matrix = actions_to_matrix(self.view, np.asarray(actions), self.num_envs, self.core.N)
        out = self.core.step(self.core.check_action(matrix, "actions"), "actions")
        truncated = out["truncated"].copy()
        return out, self.core.global_state(), truncated, bool(truncated.any())

    def _autoreset(self, obs: np.ndarray, truncated: np.ndarray) -> np.ndarray:
        """Reset the ``truncated`` envs (same step) and return the observation with their first one."""
        self.core.reset(truncated)
        return np.where(truncated[:, None], self.core.global_state(), obs)

    def close_extras(self, **kwargs: Any) -> None:
        pass


def make_sb3_vec_env(num_envs: int = 16, view: str = "trigger", **config: Any):  # noqa: ANN201 - SB3 VecEnv
    """An SB3 ``VecEnv`` of ``num_envs`` batched PETIC views (needs the ``train`` extra)."""
    from stable_baselines3.common.vec_env import VecEnv

    class _SB3VecEnv(VecEnv):
        def __init__(self) -> None:
            self.venv = PeticVectorEnv(num_envs, view, **config)
            self.render_mode = None
            super().__init__(num_envs, self.venv.single_observation_space, self.venv.single_action_space)
            self._actions: np.ndarray | None = None
            # the compiled step's action matrix, filled in place from SB3's actions (the kernel only reads it)
            N = self.venv.core.N
            self._matrix = np.empty((num_envs, N))
            scalar = view == "trigger"
            self._fast_shape = (num_envs,) if scalar else (num_envs, N)
            self._fill_shape = (num_envs, 1) if scalar else (num_envs, N)

        def reset(self) -> np.ndarray:
            seeds = [s for s in self._seeds] if any(s is not None for s in self._seeds) else None
            obs, _ = self.venv.reset(seed=seeds)
            self._reset_seeds()
            return obs

        def step_async(self, actions: np.ndarray) -> None:
            self._actions = actions

        def step_wait(self):  # noqa: ANN202
            venv, core = self.venv, self.venv.core
            if core.kernel is None:  # no Gymnasium infos dict: SB3 wants a list
                out, obs, trunc, ended = venv._advance(self._actions)
                diverged, reward, updates = out["diverged"], out["env_reward"], out["updates"]
            else:  # the compiled step's arrays as they come (SB3 reads three of them): no per-step dict
                a = self._actions
                if type(a) is np.ndarray and a.shape == self._fast_shape and a.dtype.kind in "biuf":
                    matrix = self._matrix
                    matrix[...] = a.reshape(self._fill_shape)  # values are checked in the compiled step
                else:  # shapes and types named in the error
                    matrix = core.check_action(actions_to_matrix(venv.view, a, self.num_envs, core.N), "actions")
                # scratch: the kernel's own info arrays, read (or copied) below before the next step
                _, _, out_i, out_b, obs, _, out_e = core.step_arrays(matrix, "actions", scratch=True)
                trunc, diverged, reward, updates = out_b[:, 0].copy(), out_b[:, 1], out_e[:, 0], out_i[:, 4]
                ended = bool(trunc.any())
            infos: list[dict[str, Any]] = [{"diverged": d} for d in diverged.tolist()]
            if ended:  # the episode's end is a time limit (or divergence): truncated, never terminated
                final = obs.copy()
                total = updates.sum(axis=1)
                for b in np.flatnonzero(trunc):
                    infos[b].update({"terminal_observation": final[b], "TimeLimit.truncated": True,
                                     "updates": int(total[b])})
                obs = venv._autoreset(obs, trunc)
            return obs, reward.astype(np.float32), trunc, infos

        def close(self) -> None:
            self.venv.close()

        def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
            target = self if attr_name == "render_mode" else self.venv
            return [getattr(target, attr_name)] * len(self._indices(indices))

        def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
            setattr(self.venv, attr_name, value)

        def env_method(self, method_name: str, *args: Any, indices: Any = None, **kwargs: Any) -> list[Any]:
            return [getattr(self.venv, method_name)(*args, **kwargs)] * len(self._indices(indices))

        def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
            return [False] * len(self._indices(indices))

        def _indices(self, indices: Any) -> Iterable[int]:
            if indices is None:
                return range(self.num_envs)
            if isinstance(indices, int):
                return [indices]
            return indices

    _SB3VecEnv.__name__ = _SB3VecEnv.__qualname__ = "PeticSB3VecEnv"
    return _SB3VecEnv()
