"""Batched vector envs: ``B`` centralised views stepped as one simulation.

:class:`PeticVectorEnv` is a :class:`gymnasium.vector.VectorEnv`. Its default
autoreset mode is Gymnasium's own default, ``AutoresetMode.NEXT_STEP``: an env
that ends is reset by the next ``step``, which ignores its action and returns its
first observation with reward 0 and no truncation (as ``SyncVectorEnv`` does;
Gymnasium's vector wrappers, e.g. ``NormalizeObservation``, accept it). With
same-step autoreset (``autoreset_mode=AutoresetMode.SAME_STEP``) an env
that ends is reset inside the same ``step`` and its infos follow Gymnasium's own
same-step vector envs (``SyncVectorEnv``): every key of the single env's info as
a batched array with its ``_key`` mask, the last observation in
``infos["final_obs"]`` (an object array, ``None`` for envs that did not end;
mask ``infos["_final_obs"]``), the last step's infos in ``infos["final_info"]``
(mask ``infos["_final_info"]``), and the reset infos at the top level for the
envs that were reset (tested against ``SyncVectorEnv`` over single views). With
``autoreset_mode=AutoresetMode.DISABLED`` nothing is reset by ``step``: the
caller resets with ``reset(options={"reset_mask": mask})`` (what TorchRL prefers,
and what Gymnasium's vector observation wrappers accept; they refuse same-step
autoreset). Environment ``b`` seeded with ``s`` equals a single
:class:`~petic_env.envs.gym_view.PeticGymEnv` seeded with ``s``, and
``gymnasium.make_vec(id, num_envs=k, vectorization_mode="vector_entry_point")``
equals ``gymnasium.make(id)`` step for step (env 0; tested for every registered id).
:func:`make_sb3_vec_env` adapts it to stable-baselines3's ``VecEnv``, which resets
in the same step (SB3's semantics: ``terminal_observation`` and
``TimeLimit.truncated`` in infos).

Versions: after 0.2.0 the default autoreset mode became ``NEXT_STEP`` (it was
``SAME_STEP``; pass ``autoreset_mode="SameStep"`` for the old behaviour), and
``max_episode_steps`` became a time limit like Gymnasium's ``TimeLimit`` (it
shortened the horizon to that many sampling periods, so ``t/T`` differed from
``gymnasium.make``'s env).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from petic_env.envs.config import check_reset_options
from petic_env.envs.core import PeticCore
from petic_env.envs.gym_view import (
    actions_to_matrix,
    clip_actions,
    expected_action,
    gym_spaces,
    restate_action_error,
    view_config,
)
from petic_env.errors import ConfigError

__all__ = ["PeticVectorEnv", "make_sb3_vec_env"]

_MODES = (AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP, AutoresetMode.DISABLED)


class PeticVectorEnv(VectorEnv):
    """``num_envs`` PETIC views as one batched simulation (no per-env Python loop per step).

    Parameters
    ----------
    num_envs
        ``B``.
    view
        ``trigger``, ``agent_trigger``, ``threshold``, ``gain`` or ``impulse`` (see :mod:`petic_env.envs.gym_view`).
    autoreset_mode
        ``AutoresetMode.NEXT_STEP`` (default, Gymnasium's), ``AutoresetMode.SAME_STEP`` or
        ``AutoresetMode.DISABLED`` (or their string values); see the module docstring.
    max_episode_steps
        What :func:`gymnasium.make_vec` passes from the id's ``spec.max_episode_steps``: an env is truncated
        after this many steps of its episode, as Gymnasium's ``TimeLimit`` truncates the env of
        :func:`gymnasium.make` (the horizon, hence ``t/T``, is unchanged; the registered ids' value is
        their own episode length, so it changes nothing there). ``None``: no limit but the env's.
    **config
        Arguments of :class:`~petic_env.envs.core.EnvConfig` (an unknown one raises
        :class:`~petic_env.errors.UnknownArgumentError`, a ``TypeError``).

    Infos: the keys of :class:`~petic_env.envs.gym_view.PeticGymEnv`'s info (``infos="lean"``: only
    ``diverged``), each ``(B, ...)`` with an all-true ``_key`` mask. Observations are fresh arrays every step.
    Rewards: env ``b``'s is the single view's (within :math:`\\pm N \\cdot 10^6`,
    :math:`-N \\cdot 10^6` on the step its path diverges; :mod:`petic_env.laws.reward`). Box actions out
    of range are clipped by default (``action_clipping``); NaN and inf are refused naming the env.

    Reset options: ``None`` or a dict with the key ``reset_mask`` (a numpy bool array of shape ``(B,)``
    with at least one True: reset only those envs); another key raises
    :class:`~petic_env.errors.ConfigError` naming ``options.KEY``, another type one naming ``options``.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 8, view: str = "trigger",
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 max_episode_steps: int | None = None, **config: Any) -> None:
        if not isinstance(num_envs, int | np.integer) or isinstance(num_envs, bool) or num_envs < 1:
            raise ConfigError("num_envs", f"expected a positive integer, got {num_envs!r}")
        try:
            mode = AutoresetMode(autoreset_mode)
        except (ValueError, TypeError):
            mode = None
        if mode not in _MODES:
            raise ConfigError("autoreset_mode", f"expected an AutoresetMode (SAME_STEP, NEXT_STEP or DISABLED) "
                                                f"or its value, got {autoreset_mode!r}")
        if max_episode_steps is not None:
            if isinstance(max_episode_steps, bool | np.bool_) or not isinstance(max_episode_steps, int | np.integer) \
                    or max_episode_steps < 1:
                raise ConfigError("max_episode_steps", f"expected a positive integer or None, got "
                                                       f"{max_episode_steps!r}")
        self.num_envs = int(num_envs)
        self.view = view
        self.autoreset_mode = mode
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        self.config = view_config(view, config)
        self.core = PeticCore(self.config, num_envs=self.num_envs)
        #: the time limit, when shorter than the env's own episodes (else it never binds)
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self._limit = self.max_episode_steps if self.max_episode_steps is not None \
            and self.max_episode_steps < self.core.n_instants else None
        self._elapsed = np.zeros(self.num_envs, dtype=np.int64)  # steps of each env's episode (with a limit)
        self.single_observation_space, self.single_action_space = gym_spaces(view, self.core)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._rngs: list[np.random.Generator] = [seeding.np_random(None)[0] for _ in range(self.num_envs)]
        self._started = False
        self._lean = self.config.infos != "full"
        self._expected = expected_action(view, self.config, self.core.N)
        cmode = self.config.action_mode
        self._clip = None
        if cmode != "trigger" and self.config.action_clipping:
            low, high = self.config.action_bounds
            self._clip = (np.repeat(low, self.core.N), np.repeat(high, self.core.N))
        self._ended = np.zeros(self.num_envs, dtype=bool)  # NEXT_STEP, DISABLED: ended and not reset yet

    def reset(self, *, seed: int | Sequence[int | None] | None = None,
              options: dict | None = None) -> tuple[np.ndarray, dict]:
        B = self.num_envs
        mask = np.ones(B, dtype=bool)
        options = check_reset_options(options, ("reset_mask",))
        if "reset_mask" in options:
            mask = options["reset_mask"]
            if not (isinstance(mask, np.ndarray) and mask.shape == (B,) and mask.dtype == np.bool_ and mask.any()):
                raise ConfigError("options.reset_mask", f"expected a numpy bool array of shape ({B},) with at least "
                                                        f"one True, got {mask!r}")
            mask = mask.copy()
        if seed is None:
            seeds: list[int | None] = [None] * B
        elif isinstance(seed, int | np.integer) and not isinstance(seed, bool | np.bool_):
            seeds = [int(seed) + b for b in range(B)]
        elif isinstance(seed, list | tuple | np.ndarray):
            seeds = list(seed)
            if len(seeds) != B:
                raise ConfigError("seed", f"expected {B} seeds, got {len(seeds)}")
        else:
            raise ConfigError("seed", f"expected None, an integer or {B} seeds (integers or None), got {seed!r}")
        for b, s in enumerate(seeds):
            if mask[b] and (s is not None or not self._started):
                self._rngs[b] = seeding.np_random(s)[0]
        self._started = True
        self.core.reset(mask, self._rngs)
        self._ended &= ~mask
        self._elapsed[mask] = 0
        infos = self._infos(None)
        if not mask.all():
            for key in list(infos):
                if key.startswith("_"):
                    infos[key] = mask.copy()
        return self.core.global_state().copy(), infos

    def _infos(self, out: dict[str, np.ndarray] | None) -> dict[str, Any]:
        """The single view's info keys, batched, with Gymnasium's ``_key`` masks (all true)."""
        core, B = self.core, self.num_envs
        if self._lean:
            if self.config.infos == "none":
                return {}
            d = ~core.loop.alive if out is None else out["diverged"].copy()
            return {"diverged": d, "_diverged": np.ones(B, dtype=bool)}
        N = core.N
        if out is None:
            fired, step_messages = np.zeros((B, N), dtype=bool), np.zeros((B, N), dtype=np.int64)
            updates, messages, t = core.total_updates.copy(), core.total_messages.copy(), core.loop.t.copy()
            diverged, rewards = ~core.loop.alive, np.zeros((B, N))
        else:
            fired, step_messages = out["fired"], out["step_messages"].astype(np.int64, copy=False)
            updates, messages, t, diverged = out["updates"], out["messages"], out["t"], out["diverged"]
            rewards = out["reward"]
        # the weights after the step: the compiled step's own (out["weight"]), else the loop's
        weight = out["weight"] if out is not None and "weight" in out else core.loop.energy_weights()
        infos: dict[str, Any] = {"updates": updates, "messages": messages, "W": core.W().copy(), "t": t,
                                 "weight": weight, "diverged": diverged, "fired": fired,
                                 "step_messages": step_messages}
        if not self.config.team_reward:
            infos["agent_rewards"] = rewards
        if self.config.safe is not None:
            zeros = np.zeros((B, N), dtype=bool)
            infos["shield_fired"] = zeros if out is None else np.asarray(out["shield_fired"], dtype=bool)
            infos["gains_replaced"] = zeros.copy() if out is None else np.asarray(out["gains_replaced"], dtype=bool)
        for key in list(infos):
            infos["_" + key] = np.ones(B, dtype=bool)
        return infos

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        mode = self.autoreset_mode
        if mode == AutoresetMode.DISABLED and self._ended.any():
            raise RuntimeError(f"envs {np.flatnonzero(self._ended).tolist()} ended and were not reset; with "
                               f"autoreset_mode=DISABLED call reset(options={{'reset_mask': mask}}) first")
        hold = self._ended if mode == AutoresetMode.NEXT_STEP and self._ended.any() else None
        out, obs, truncated, ended = self._advance(actions, hold)
        rewards = out["env_reward"]
        infos = self._infos(out)
        if hold is not None:  # NEXT_STEP: the envs that ended last step are reset now; their actions are ignored
            obs = self._autoreset(obs, hold)
            self._merge_reset_infos(infos, hold)
            rewards = np.where(hold, 0.0, rewards)
            truncated &= ~hold
            ended = bool(truncated.any())
        if ended and mode == AutoresetMode.SAME_STEP:
            final_obs = np.full(self.num_envs, None, dtype=object)
            for b in np.flatnonzero(truncated):
                final_obs[b] = obs[b].copy()
            final_info = {k: (truncated.copy() if k.startswith("_") else np.copy(v)) for k, v in infos.items()}
            obs = self._autoreset(obs, truncated)
            self._merge_reset_infos(infos, truncated)
            infos.update({"final_obs": final_obs, "_final_obs": truncated.copy(), "final_info": final_info,
                          "_final_info": truncated.copy()})
        elif mode != AutoresetMode.SAME_STEP:
            self._ended = truncated.copy()
        return obs, rewards, np.zeros(self.num_envs, dtype=bool), truncated, infos

    def _merge_reset_infos(self, infos: dict[str, Any], mask: np.ndarray) -> None:
        """The ``mask`` envs, just reset, report their reset infos (as Gymnasium's ``SyncVectorEnv`` does)."""
        for k, v in self._infos(None).items():
            if not k.startswith("_"):
                infos[k] = np.where(mask.reshape((-1,) + (1,) * (v.ndim - 1)), v, infos[k])

    def _advance(self, actions: Any, hold: np.ndarray | None = None
                 ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, bool]:
        """One step of every env, before autoreset: the core's outputs, the observation, ``truncated``
        (a copy) and whether any env ended. The ``hold`` envs (ended, reset right after this step) are
        frozen for the step, as a diverged env is: they integrate nothing and draw no noise, whatever
        their action (replaced by a valid one)."""
        core = self.core
        matrix = actions_to_matrix(self.view, actions, self.num_envs, core.N)
        if self._clip is not None:
            matrix = clip_actions(matrix, self._clip)
        if hold is not None:
            matrix = np.array(matrix, dtype=np.float64)
            matrix[hold] = self._valid_row()
            core.loop.alive[hold] = False
        try:
            if core.kernel is None:
                out = core.step(core.check_action(matrix, "actions"), "actions")
            else:  # the compiled step's dict (PeticCore.step's), with the weights it computed for the infos
                arrays = core.step_arrays(core.check_action(matrix, "actions"), "actions")
                out = arrays.as_dict()
                out["weight"] = arrays.weight
        except ConfigError as exc:
            if hold is not None:
                core.loop.alive[hold] = True
            raise restate_action_error(self.view, self.config, actions, np.asarray(matrix, dtype=np.float64),
                                       False, self._expected, exc) from None
        truncated = self._time_limit(out["truncated"].copy())
        return out, core.global_state(), truncated, bool(truncated.any())

    def _time_limit(self, truncated: np.ndarray) -> np.ndarray:
        """``truncated`` (changed in place) with the envs at ``max_episode_steps`` steps of their episode."""
        if self._limit is not None:
            self._elapsed += 1
            truncated |= self._elapsed >= self._limit
        return truncated

    def _valid_row(self) -> np.ndarray:
        """A valid action row (each entry at its lower bound: 0 for the fire entries)."""
        return np.repeat(self.config.action_bounds[0], self.core.N)

    def _autoreset(self, obs: np.ndarray, truncated: np.ndarray) -> np.ndarray:
        """Reset the ``truncated`` envs (same step) and return the observation with their first one."""
        self.core.reset(truncated)
        self._elapsed[truncated] = 0
        return np.where(truncated[:, None], self.core.global_state(), obs)

    def close_extras(self, **kwargs: Any) -> None:
        pass


def make_sb3_vec_env(num_envs: int = 16, view: str = "trigger", **config: Any):  # noqa: ANN201 - SB3 VecEnv
    """An SB3 ``VecEnv`` of ``num_envs`` batched PETIC views (needs the ``train`` extra). It resets an env in
    the step it ends (SB3's semantics: ``terminal_observation`` and ``TimeLimit.truncated`` in its info), so
    ``autoreset_mode`` is not an argument; the others are :class:`PeticVectorEnv`'s."""
    from stable_baselines3.common.vec_env import VecEnv

    if "autoreset_mode" in config:
        raise ConfigError("autoreset_mode", "SB3's VecEnv resets an env in the step it ends (same-step autoreset); "
                                            "it takes no autoreset_mode")

    class _SB3VecEnv(VecEnv):
        def __init__(self) -> None:
            # SB3 semantics: the adapter resets ended envs in the same step itself (venv._autoreset)
            self.venv = PeticVectorEnv(num_envs, view, autoreset_mode=AutoresetMode.SAME_STEP, **config)
            self.render_mode = None
            super().__init__(num_envs, self.venv.single_observation_space, self.venv.single_action_space)
            self._actions: np.ndarray | None = None
            # the compiled step's action matrix, filled in place from SB3's actions (the kernel only reads it)
            N = self.venv.core.N
            W = N * self.venv.config.action_width
            self._matrix = np.empty((num_envs, W))
            scalar = view == "trigger"
            self._fast_shape = (num_envs,) if scalar else (num_envs, W)
            self._fill_shape = (num_envs, 1) if scalar else (num_envs, W)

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
                out = core.step_arrays(matrix, "actions", scratch=True)
                trunc, diverged, reward, updates = out.truncated.copy(), out.diverged, out.env_reward, out.updates
                obs = out.state
                trunc = venv._time_limit(trunc)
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
