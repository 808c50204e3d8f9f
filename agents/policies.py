"""Analytic reference policies acting from observations alone through ``compute_action(obs)``.

Every policy accepts what the environments give:

* a dict ``{agent: obs}`` from :class:`~petic_env.envs.parallel.PeticParallelEnv` -> dict of actions;
* per-agent rows ``(..., N, obs_dim)`` -> ``(..., N)`` actions (``(..., N, 1)`` for Box modes,
  ``(..., N, 2)`` ``[fire, k_i]`` for ``impulse``);
* the centralised state ``(..., N*obs_dim + 1)`` of the Gymnasium views -> that view's action
  (``impulse``: the fire entries, then the gains).

In the ``impulse`` mode every firing policy gives the preset's gains with its firing decision: the
PETM policy is then the PETIC itself.

The observation layout is the one of :class:`~petic_env.envs.core.PeticCore`:
``[y (m), e (m), weight, since, ratio, pending]``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from petic_env.envs.core import EnvConfig
from petic_env.errors import ConfigError, check_int

__all__ = ["REFERENCE_POLICIES", "AlwaysPolicy", "FixedPeriodPolicy", "NeverPolicy", "PETMPolicy",
           "ReferencePolicy", "make_reference_policy"]

REFERENCE_POLICIES = ("petm", "fixed", "always", "never")


@dataclass
class ReferencePolicy:
    """Base: converts between the env formats; subclasses implement :meth:`act_rows`.

    Parameters
    ----------
    mode
        ``trigger``, ``threshold``, ``gain`` or ``impulse`` (the env's ``action_mode``), or a
        Gymnasium view (``trigger``, ``agent_trigger``, ``threshold``, ``gain``, ``impulse``).
    num_agents, virtual_dim
        ``N`` and ``m``.
    agents
        Agent names in env order (for dict observations).
    gains
        The preset's :math:`k_i` (the ``gain`` and ``impulse`` modes).
    """

    mode: str
    num_agents: int
    virtual_dim: int
    agents: tuple[str, ...] = ()
    gains: tuple[float, ...] = ()

    @property
    def obs_dim(self) -> int:
        return 2 * self.virtual_dim + 4

    def act_rows(self, rows: np.ndarray) -> np.ndarray:
        """``(..., N, obs_dim)`` -> ``(..., N)`` per-agent actions (``impulse``: ``(..., N, 2)``)."""
        raise NotImplementedError

    def _impulse(self, fire: np.ndarray) -> np.ndarray:
        """``(..., N)`` firing decisions -> ``(..., N, 2)`` ``[fire, k_i]`` with the preset's gains."""
        k = np.broadcast_to(np.asarray(self.gains, dtype=np.float64), fire.shape)
        return np.stack([fire.astype(np.float64), k], axis=-1)

    def compute_action(self, obs: Any) -> Any:
        """Action(s) for ``obs`` in any of the env formats (module docstring)."""
        box = self.mode in ("threshold", "gain")
        impulse = self.mode == "impulse"
        if isinstance(obs, Mapping):
            names = list(obs) if not self.agents else [a for a in self.agents if a in obs]
            idx = [self.agents.index(a) if self.agents else k for k, a in enumerate(names)]
            rows = np.zeros((self.num_agents, self.obs_dim))
            for k, a in zip(idx, names, strict=True):
                rows[k] = obs[a]
            acts = self.act_rows(rows)
            if impulse:
                return {a: acts[k].astype(np.float32) for k, a in zip(idx, names, strict=True)}
            return {a: (np.array([acts[k]], dtype=np.float32) if box else int(acts[k]))
                    for k, a in zip(idx, names, strict=True)}
        x = np.asarray(obs, dtype=np.float64)
        N, d = self.num_agents, self.obs_dim
        if x.shape[-1] == N * d + 1:                        # centralised state
            rows = x[..., :N * d].reshape(*x.shape[:-1], N, d)
            acts = self.act_rows(rows)
            if self.mode == "trigger":
                return acts.any(axis=-1).astype(np.int64) if acts.ndim > 1 else int(acts.any())
            if self.mode == "agent_trigger":
                return acts.astype(np.int8)
            if impulse:  # (..., N, 2) -> the fire entries, then the gains
                return np.swapaxes(acts, -1, -2).reshape(*acts.shape[:-2], 2 * N).astype(np.float32)
            return acts.astype(np.float32)
        if x.shape[-1] == d and x.ndim >= 2 and x.shape[-2] == N:
            acts = self.act_rows(x)
            if impulse:
                return acts.astype(np.float32)
            return acts[..., None].astype(np.float32) if box else acts.astype(np.int64)
        raise ConfigError("obs", f"expected a dict of agent observations, (..., {N}, {d}) rows or a "
                          f"(..., {N * d + 1}) centralised state; got shape {x.shape}")

    # helpers on rows
    def _field(self, rows: np.ndarray, name: str) -> np.ndarray:
        """Field ``name`` of the observation rows (:func:`petic_env.laws.reward.observation_layout`)."""
        from petic_env.laws.reward import observation_layout

        return rows[..., observation_layout(self.virtual_dim)[name].start]

    def _ratio(self, rows: np.ndarray) -> np.ndarray:
        return self._field(rows, "ratio")

    def _pending(self, rows: np.ndarray) -> np.ndarray:
        return self._field(rows, "pending") > 0.5

    def _since(self, rows: np.ndarray) -> np.ndarray:
        return self._field(rows, "since")


@dataclass
class PETMPolicy(ReferencePolicy):
    """The paper's PETM (007)/(07) from observations.

    * trigger modes: fire iff :math:`W(y(t))/W(y(t_s)) > \\psi`, with
      :math:`\\psi = \\psi_1` before the agent's first update (``pending``) and
      :math:`\\psi_2` after;
    * ``threshold``: always :math:`\\psi_2`;
    * ``gain``: always the preset's :math:`k_i`;
    * ``impulse``: the trigger decision with the preset's :math:`k_i`: the PETIC itself.
    """

    psi1: float = 1.0
    psi2: float = 1.0

    def act_rows(self, rows: np.ndarray) -> np.ndarray:
        shape = rows.shape[:-1]
        if self.mode == "threshold":
            return np.full(shape, self.psi2)
        if self.mode == "gain":
            return np.broadcast_to(np.asarray(self.gains, dtype=np.float64), shape).copy()
        psi = np.where(self._pending(rows), self.psi1, self.psi2)
        fire = (self._ratio(rows) > psi).astype(np.int64)
        return self._impulse(fire) if self.mode == "impulse" else fire


@dataclass
class FixedPeriodPolicy(ReferencePolicy):
    """Fire every ``period`` sampling instants (``period = 1``: the paper's fixed-period control)."""

    period: int = 1
    sampling_period: float = 1.0

    def act_rows(self, rows: np.ndarray) -> np.ndarray:
        if self.mode in ("threshold", "gain"):
            raise ConfigError("policy", f"fixed-period firing has no meaning in {self.mode!r} mode")
        due = self.period * self.sampling_period - 0.5 * self.sampling_period
        fire = (self._since(rows) >= due).astype(np.int64)
        return self._impulse(fire) if self.mode == "impulse" else fire


@dataclass
class AlwaysPolicy(ReferencePolicy):
    """Fire at every sampling instant."""

    def act_rows(self, rows: np.ndarray) -> np.ndarray:
        if self.mode in ("threshold", "gain"):
            raise ConfigError("policy", f"'always' has no meaning in {self.mode!r} mode")
        fire = np.ones(rows.shape[:-1], dtype=np.int64)
        return self._impulse(fire) if self.mode == "impulse" else fire


@dataclass
class NeverPolicy(ReferencePolicy):
    """Never fire (no control)."""

    def act_rows(self, rows: np.ndarray) -> np.ndarray:
        if self.mode in ("threshold", "gain"):
            raise ConfigError("policy", f"'never' has no meaning in {self.mode!r} mode")
        fire = np.zeros(rows.shape[:-1], dtype=np.int64)
        return self._impulse(fire) if self.mode == "impulse" else fire


def make_reference_policy(name: str, env: Any, preset: str | None = None, period: int = 1) -> ReferencePolicy:
    """A reference policy for ``env`` (a PETIC parallel env, Gymnasium view or vector env).

    Parameters
    ----------
    name
        ``petm``, ``fixed``, ``always`` or ``never``.
    env
        Anything with a ``config`` (:class:`~petic_env.envs.core.EnvConfig`) attribute;
        Gymnasium views also carry ``view``.
    preset
        PETM parameters from this preset of the env's scenario (default: the env's reference).
    period
        For ``fixed``: fire every ``period`` sampling instants.
    """
    base = getattr(env, "unwrapped", env)
    config: EnvConfig = base.config
    sc = config.scenario
    mode = getattr(base, "view", config.action_mode)
    c = sc.controller(preset) if preset is not None else config.resolved
    common = {"mode": mode, "num_agents": sc.num_followers, "virtual_dim": sc.virtual_dim,
              "agents": tuple(sc.agent_names), "gains": tuple(float(k) for k in c.gains)}
    if name == "petm":
        return PETMPolicy(**common, psi1=c.initial_threshold, psi2=c.trigger_threshold)
    if name == "fixed":
        return FixedPeriodPolicy(**common, period=check_int(period, "period", 1),
                                 sampling_period=config.resolved.sampling_period)
    if name == "always":
        return AlwaysPolicy(**common)
    if name == "never":
        return NeverPolicy(**common)
    raise ConfigError("policy", f"expected one of {REFERENCE_POLICIES}, got {name!r}")
