"""Analytic reference policies acting from observations alone through ``compute_action(obs)``.

Every policy accepts what the environments give:

* a dict ``{agent: obs}`` from :class:`~petic_env.envs.parallel.PeticParallelEnv` -> dict of actions;
* per-agent rows ``(..., N, obs_dim)`` -> ``(..., N)`` actions (``(..., N, 1)`` for Box modes,
  ``(..., N, 2)`` ``[fire, k_i]`` for ``impulse``);
* the centralised state ``(..., N*obs_dim + 1)`` of the Gymnasium views -> that view's action
  (``impulse``: the fire entries, then the gains).

In the ``impulse`` mode every firing policy gives the preset's gains with its firing decision: the
PETM policy is then the PETIC itself.

Policies (:data:`REFERENCE_POLICIES`, :func:`make_reference_policy`):

==============  ==========================================================================================
``petm``        the PETM (007)/(07): fire iff :math:`W(y(t)) > \\psi W(y(t_s))` (:class:`PETMPolicy`); with
                explicit thresholds (``psi``, ``psi1``) a tuned PETM is just parameters; with the mixed
                threshold :math:`\\varepsilon > 0` (``offset``, default the preset's ``trigger_offset``) it
                fires iff :math:`W(y(t)) > \\psi W(y(t_s)) + \\varepsilon` (:class:`MixedPETMPolicy`, not
                covered by Theorems 1-2)
``fixed``       every ``period`` sampling instants (:class:`FixedPeriodPolicy`)
``always``      every sampling instant; ``never``: no control
``burst``       ``burst:k`` (``k`` default 1): every follower fires at the first ``k`` sampling instants
                :math:`\\Delta, \\dots, k\\Delta`, then the PETM decides (:class:`BurstPolicy`)
``scheduled``   a time-scheduled PETM: the PETM of thresholds ``psi_early`` at the first ``switch`` sampling
                instants :math:`\\Delta, \\dots, K\\Delta`, then of ``psi`` (:class:`ScheduledPETMPolicy`; in the
                ``threshold`` mode its action is that :math:`\\psi_i(t)`)
``dynamic``     the PETM with Girard's internal variable :math:`\\eta_i \\ge 0` per follower, in periodic form:
                fire iff :math:`\\eta_k + \\theta\\sigma_k < 0` with :math:`\\sigma_k` the PETM's margin relative to
                :math:`W(y(t_s))` (``beta``, ``theta``, ``eta0``, and the PETM's ``psi``, ``psi1``, ``offset``;
                :math:`\\theta = \\infty` is the PETM; :class:`DynamicPETMPolicy`). Stateful
==============  ==========================================================================================

**Stateful policies.** A policy with a memory across sampling instants (``dynamic``) keeps it per batched episode
and agent: ``reset(batch_shape)`` starts ``batch_shape`` episodes together (``()`` for one episode, ``(E,)`` for
``E`` batched ones; :func:`train.evaluation.evaluate_policy` calls it at the start), and each ``compute_action``
is the next sampling instant of them. Every policy has ``reset`` (the stateless ones: nothing to do), so a caller
may call it on any; a stateful policy used without it raises :class:`~petic_env.errors.ConfigError` naming
``reset``.

The burst, the scheduled PETM and the mixed-threshold PETM need the time :math:`t` of the observation. The centralised state
carries it (its last entry :math:`t/T`); for dict observations and per-agent rows it is ``compute_action(obs,
t=...)``, or, for the burst, ``since`` of an agent before its first update (:math:`t - 0`). Without it they
raise :class:`~petic_env.errors.ConfigError` naming ``t``.

The observation layout is the one of :class:`~petic_env.envs.core.PeticCore`:
``[y (m), e (m), weight, since, ratio, pending]``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from petic_env.envs.core import EnvConfig
from petic_env.errors import ConfigError, check_float, check_int

__all__ = ["REFERENCE_POLICIES", "AlwaysPolicy", "BurstPolicy", "DynamicPETMPolicy", "FixedPeriodPolicy",
           "MixedPETMPolicy", "NeverPolicy", "PETMPolicy", "ReferencePolicy", "ScheduledPETMPolicy",
           "make_reference_policy", "parse_policy_name"]

#: the reference policies by name; ``burst`` also takes its ``k`` as ``burst:K`` (:func:`parse_policy_name`)
REFERENCE_POLICIES = ("petm", "fixed", "always", "never", "burst", "dynamic", "scheduled")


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

    def reset(self, batch_shape: Any = ()) -> None:
        """Start ``batch_shape`` new episodes (the stateful-policy protocol, module docstring): a policy with a
        memory across sampling instants clears it; the stateless ones have nothing to clear."""

    def act_rows_at(self, rows: np.ndarray, t: np.ndarray | None) -> np.ndarray:
        """:meth:`act_rows` given the time ``t`` of the rows (broadcastable to ``rows.shape[:-2]``, or ``None``
        when the observation does not carry it); policies that need the time override it."""
        return self.act_rows(rows)

    def _time_of_state(self, frac: np.ndarray) -> np.ndarray | None:
        """The time of a centralised state from its last entry :math:`t/T` (``None``: this policy has no
        horizon to scale it with, so it does not need the time)."""
        return None

    def _impulse(self, fire: np.ndarray) -> np.ndarray:
        """``(..., N)`` firing decisions -> ``(..., N, 2)`` ``[fire, k_i]`` with the preset's gains."""
        k = np.broadcast_to(np.asarray(self.gains, dtype=np.float64), fire.shape)
        return np.stack([fire.astype(np.float64), k], axis=-1)

    def compute_action(self, obs: Any, t: Any = None) -> Any:
        """Action(s) for ``obs`` in any of the env formats (module docstring).

        Parameters
        ----------
        obs
            A dict of agent observations, per-agent rows or the centralised state.
        t
            The time of ``obs`` (scalar, or one per batch entry), for the policies that need it (burst,
            mixed-threshold PETM) when ``obs`` is not the centralised state; ignored by the others.
        """
        tt = None if t is None else np.asarray(t, dtype=np.float64)
        box = self.mode in ("threshold", "gain")
        impulse = self.mode == "impulse"
        if isinstance(obs, Mapping):
            names = list(obs) if not self.agents else [a for a in self.agents if a in obs]
            idx = [self.agents.index(a) if self.agents else k for k, a in enumerate(names)]
            rows = np.zeros((self.num_agents, self.obs_dim))
            for k, a in zip(idx, names, strict=True):
                rows[k] = obs[a]
            acts = self.act_rows_at(rows, tt)
            if impulse:
                return {a: acts[k].astype(np.float32) for k, a in zip(idx, names, strict=True)}
            return {a: (np.array([acts[k]], dtype=np.float32) if box else int(acts[k]))
                    for k, a in zip(idx, names, strict=True)}
        x = np.asarray(obs, dtype=np.float64)
        N, d = self.num_agents, self.obs_dim
        if x.shape[-1] == N * d + 1:                        # centralised state
            rows = x[..., :N * d].reshape(*x.shape[:-1], N, d)
            clock = self._time_of_state(x[..., N * d])
            acts = self.act_rows_at(rows, clock if clock is not None else tt)
            if self.mode == "trigger":
                return acts.any(axis=-1).astype(np.int64) if acts.ndim > 1 else int(acts.any())
            if self.mode == "agent_trigger":
                return acts.astype(np.int8)
            if impulse:  # (..., N, 2) -> the fire entries, then the gains
                return np.swapaxes(acts, -1, -2).reshape(*acts.shape[:-2], 2 * N).astype(np.float32)
            return acts.astype(np.float32)
        if x.shape[-1] == d and x.ndim >= 2 and x.shape[-2] == N:
            acts = self.act_rows_at(x, tt)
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

    ``psi2`` is one :math:`\\psi_2` for every follower or a tuple of one per follower (:math:`\\psi_{2,i}`, agent
    order; :func:`make_reference_policy`'s ``psi`` sequence).
    """

    psi1: float = 1.0
    psi2: float | tuple[float, ...] = 1.0

    def act_rows(self, rows: np.ndarray) -> np.ndarray:
        shape = rows.shape[:-1]
        if self.mode == "threshold":
            return np.broadcast_to(np.asarray(self.psi2, dtype=np.float64), shape).copy()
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


@dataclass(eq=False)
class MixedPETMPolicy(ReferencePolicy):
    """The PETM with the mixed (relative plus absolute) threshold of ETC practice:

    .. math:: W(y(t)) > \\psi\\, W(y(t_s)) + \\varepsilon, \\qquad W(y) = e^{\\gamma t} y^T P y

    (:func:`petic_env.laws.trigger.petm_fires`; :math:`\\psi = \\psi_1` before the agent's first update,
    :math:`\\psi_2` after). :math:`W(y(t))` is computed from the observed virtual states of every follower
    (the stacked :math:`y`, agent-major, as the env's :math:`W`) at the time :math:`t`, and
    :math:`W(y(t_s)) = W(y(t)) / \\text{ratio}`; with :math:`\\varepsilon = 0` it decides as
    :class:`PETMPolicy` (which :func:`make_reference_policy` then returns). Theorems 1-2 cover only
    :math:`\\varepsilon = 0`, so this is not a :class:`PETMPolicy` (whose synchronous form
    :func:`train.evaluation.policy_bound` certifies). ``threshold`` mode: :math:`\\psi_2`; ``gain``: the gains.

    Parameters
    ----------
    psi1, psi2
        :math:`\\psi_1, \\psi_2 \\ge 1` (``psi2``: one, or a tuple of one per follower).
    offset
        :math:`\\varepsilon \\ge 0`, in units of :math:`W`.
    weight
        :math:`P` of the env's :math:`W`: a scalar :math:`p` (:math:`P = pI`) or the ``(Nm, Nm)`` matrix.
    decay_rate
        :math:`\\gamma` of the env's :math:`W`.
    horizon, sampling_period
        :math:`T` (to read :math:`t` from the centralised state's :math:`t/T`) and :math:`\\Delta`.
    """

    psi1: float = 1.0
    psi2: float | tuple[float, ...] = 1.0
    offset: float = 0.0
    weight: Any = 1.0
    decay_rate: float = 0.0
    horizon: float = 0.0
    sampling_period: float = 0.0

    def __eq__(self, other: object) -> bool:  # ``weight`` may be a matrix: compared as arrays
        if other.__class__ is not self.__class__:
            return NotImplemented
        return all(np.array_equal(getattr(self, f.name), getattr(other, f.name)) for f in dataclasses.fields(self))

    __hash__ = None  # type: ignore[assignment]  # mutable, as the other policies

    def _time_of_state(self, frac: np.ndarray) -> np.ndarray | None:
        return _snap_time(frac, self.horizon, self.sampling_period)

    def act_rows(self, rows: np.ndarray) -> np.ndarray:
        return self.act_rows_at(rows, None)

    def W(self, rows: np.ndarray, t: np.ndarray) -> np.ndarray:
        """:math:`W(y(t))` ``(...,)`` of observation rows ``(..., N, obs_dim)`` at times ``t``."""
        return _observed_W(rows, t, self.virtual_dim, self.weight, self.decay_rate)

    def act_rows_at(self, rows: np.ndarray, t: np.ndarray | None) -> np.ndarray:
        shape = rows.shape[:-1]
        if self.mode == "threshold":
            return np.broadcast_to(np.asarray(self.psi2, dtype=np.float64), shape).copy()
        if self.mode == "gain":
            return np.broadcast_to(np.asarray(self.gains, dtype=np.float64), shape).copy()
        clock = _clock(self, rows, t)
        if np.isnan(clock).any():
            raise ConfigError("t", "the mixed-threshold PETM needs the time of the observation: pass the "
                                   "centralised state or compute_action(obs, t=...)")
        W = self.W(rows, clock)[..., None]                                      # (..., 1)
        ratio = self._ratio(rows)
        psi = np.where(self._pending(rows), self.psi1, self.psi2)
        fire = (W > psi * (W / ratio) + self.offset).astype(np.int64)          # W_s = W / ratio
        return self._impulse(fire) if self.mode == "impulse" else fire


@dataclass
class BurstPolicy(ReferencePolicy):
    """Burst, then the PETM: every follower fires at the first ``k`` sampling instants
    :math:`\\Delta, 2\\Delta, \\dots, k\\Delta` of the episode; from :math:`(k+1)\\Delta` on, ``petm`` decides.

    The burst drives the error down while the PETM's reference :math:`W(y(t_s))` is reset at every
    instant of it, so the PETM starts from a small reference (a fast transient, then event-triggered).
    The instant is :math:`\\mathrm{round}(t/\\Delta)` with :math:`t` from the centralised state, the ``t``
    of :meth:`compute_action`, or ``since`` of an agent before its first update (which is :math:`t`);
    ``k = 1`` needs none of them (an agent that has fired is past the first instant).

    Parameters
    ----------
    k
        Sampling instants of the burst (``>= 1``).
    petm
        The PETM after it (:class:`PETMPolicy` or :class:`MixedPETMPolicy`, any trigger mode).
    horizon, sampling_period
        :math:`T` and :math:`\\Delta`.
    """

    k: int = 1
    petm: ReferencePolicy | None = None
    horizon: float = 0.0
    sampling_period: float = 0.0

    def __post_init__(self) -> None:
        self.k = check_int(self.k, "k", 1)
        if self.petm is None:
            raise ConfigError("petm", "expected the PETM the burst hands over to")
        if not self.sampling_period > 0:
            raise ConfigError("sampling_period", f"expected Delta > 0, got {self.sampling_period!r}")
        self._then = dataclasses.replace(self.petm, mode="trigger")  # its per-agent fire decisions

    def _time_of_state(self, frac: np.ndarray) -> np.ndarray | None:
        return _snap_time(frac, self.horizon, self.sampling_period)

    def act_rows(self, rows: np.ndarray) -> np.ndarray:
        return self.act_rows_at(rows, None)

    def instant(self, rows: np.ndarray, t: np.ndarray | None) -> np.ndarray:
        """The sampling instant index :math:`\\mathrm{round}(t/\\Delta)` ``(...,)`` of the rows (``nan`` where
        neither ``t`` nor a pending agent tells it)."""
        return np.rint(_clock(self, rows, t) / self.sampling_period)

    def act_rows_at(self, rows: np.ndarray, t: np.ndarray | None) -> np.ndarray:
        if self.mode in ("threshold", "gain"):
            raise ConfigError("policy", f"a burst of impulses has no meaning in {self.mode!r} mode")
        clock = _clock(self, rows, t)
        j = np.rint(clock / self.sampling_period)
        unknown = np.isnan(j)
        if unknown.any():
            if self.k > 1:
                raise ConfigError("t", f"burst:{self.k} needs the time of the observation once every agent has "
                                       "fired: pass the centralised state or compute_action(obs, t=...)")
            j = np.where(unknown, 2.0, j)  # no agent pending: one has fired, so the first instant is past
        in_burst = (j <= self.k)[..., None]
        then = self._then.act_rows_at(rows, t if unknown.any() else clock)  # the PETM's decisions
        fire = np.where(in_burst, 1, then).astype(np.int64)
        return self._impulse(fire) if self.mode == "impulse" else fire


@dataclass
class ScheduledPETMPolicy(ReferencePolicy):
    """A time-scheduled PETM: the PETM ``early`` decides at the first ``switch`` sampling instants
    :math:`\\Delta, 2\\Delta, \\dots, K\\Delta` of the episode, the PETM ``late`` from :math:`(K+1)\\Delta` on:

    .. math:: \\psi_i(t) = \\begin{cases} \\psi_{\\text{early},i} & t \\le K\\Delta \\\\
              \\psi_{\\text{late},i} & t > K\\Delta \\end{cases}

    In the ``threshold`` mode the action is :math:`\\psi_i(t)` (each follower then fires on the env's own test
    :math:`W(y(t)) > \\psi_i(t) W(y(t_{s,i}))`, eq. (07) with a time-varying threshold); in the trigger modes the
    decision is the PETM's (007)/(07) with that threshold (its :math:`\\psi_1` before an agent's first update, as
    :class:`PETMPolicy`). The analytic counterpart of a learned :math:`\\psi_i(t)` that is low during the
    transient and high after it. The instant is :math:`\\mathrm{round}(t/\\Delta)`, :math:`t` as for
    :class:`BurstPolicy`.

    Parameters
    ----------
    switch
        :math:`K`, the instants of the early phase (``>= 1``).
    early, late
        The PETMs of the two phases (:class:`PETMPolicy` or :class:`MixedPETMPolicy`, the mode of this policy).
    horizon, sampling_period
        :math:`T` and :math:`\\Delta`.
    """

    switch: int = 1
    early: ReferencePolicy | None = None
    late: ReferencePolicy | None = None
    horizon: float = 0.0
    sampling_period: float = 0.0

    def __post_init__(self) -> None:
        self.switch = check_int(self.switch, "switch", 1)
        if self.early is None or self.late is None:
            raise ConfigError("early" if self.early is None else "late", "expected the PETM of both phases")
        if not self.sampling_period > 0:
            raise ConfigError("sampling_period", f"expected Delta > 0, got {self.sampling_period!r}")

    def _time_of_state(self, frac: np.ndarray) -> np.ndarray | None:
        return _snap_time(frac, self.horizon, self.sampling_period)

    def act_rows(self, rows: np.ndarray) -> np.ndarray:
        return self.act_rows_at(rows, None)

    def act_rows_at(self, rows: np.ndarray, t: np.ndarray | None) -> np.ndarray:
        if self.mode == "gain":
            raise ConfigError("policy", "a threshold schedule has no meaning in 'gain' mode")
        assert self.early is not None and self.late is not None  # __post_init__
        clock = _clock(self, rows, t)
        if np.isnan(clock).any():
            raise ConfigError("t", "the scheduled PETM needs the time of the observation: pass the centralised "
                                   "state or compute_action(obs, t=...)")
        early = np.rint(clock / self.sampling_period) <= self.switch                  # (...,)
        a, b = self.early.act_rows_at(rows, clock), self.late.act_rows_at(rows, clock)
        return np.where(early.reshape(early.shape + (1,) * (a.ndim - early.ndim)), a, b)


@dataclass(eq=False)
class DynamicPETMPolicy(ReferencePolicy):
    """A periodic *dynamic* event trigger: the PETM with an internal variable :math:`\\eta_i \\ge 0` per follower.

    Girard's dynamic triggering (A. Girard, "Dynamic triggering mechanisms for event-triggered control", IEEE
    TAC 60(7), 2015) in its periodic (sampled) form (D. P. Borgers, V. S. Dolk, W. P. M. H. Heemels, "Dynamic
    periodic event-triggered control for linear systems", HSCC 2017, and "Riccati-based design of
    event-triggered controllers for linear systems with delays", IEEE TAC 63(1), 2018). The static margin of the
    PETM (:class:`PETMPolicy`, :class:`MixedPETMPolicy`) at the sampling instant :math:`t_k = k\\Delta` is
    :math:`s_k = \\psi W(y(t_s)) + \\varepsilon - W(y(t_k))` (the PETM fires iff :math:`s_k < 0`); this policy
    uses it relative to the follower's reference :math:`W(y(t_s))`, which the observation carries as ``ratio``:

    .. math::

        \\sigma_k = \\frac{s_k}{W(y(t_s))} = \\psi - \\text{ratio}_k + \\frac{\\varepsilon}{W(y(t_s))}, \\qquad
        \\text{fire at } t_k \\iff \\eta_k + \\theta\\,\\sigma_k < 0,

        \\eta_{k+1} = e^{-\\beta\\Delta}\\,\\eta_k + \\Delta\\,\\sigma_k^+, \\qquad \\eta_1 = \\eta_{\\text{init}} \\ge 0,

    with :math:`\\psi = \\psi_1` before the follower's first update (``pending``), :math:`\\psi_2` after, and
    :math:`\\sigma_k^+` the margin after the decision: :math:`\\sigma_k` where the follower did not update at
    :math:`t_k`, and where it did (its reference reset to :math:`W(y(t_k^+))`, the ratio to 1)
    :math:`\\sigma_k^+ = \\psi_2 - 1 + \\varepsilon / W(y(t_k^+)) \\ge 0`. :math:`\\eta` is thus the margin left
    unused, integrated and forgotten at the rate :math:`\\beta`; the trigger spends it: it fires iff
    :math:`\\text{ratio}_k > \\psi + \\varepsilon/W(y(t_s)) + \\eta_k/\\theta`, a threshold raised by the stored
    slack. The first observation of an episode is :math:`t_1 = \\Delta`, where :math:`\\eta = \\eta_{\\text{init}}`.

    **Normalised form.** :math:`\\eta` is measured in units of the follower's current reference
    :math:`W(y(t_s))` and carried over an update unscaled: Girard's law for the scale-free margin
    :math:`\\sigma`, not for :math:`s` itself. The observations are float32: on a converged path :math:`y` (so
    :math:`W` computed from it) underflows long before the ratio does, and the tasks' :math:`W` spans a hundred
    decades; with :math:`\\varepsilon = 0` the law needs the ratio alone (no :math:`W`, no time).

    **Limits.** :math:`\\theta \\to \\infty` is the static PETM: the rule is evaluated as
    :math:`\\sigma_k < -\\eta_k/\\theta`, so ``theta=math.inf`` gives :class:`PETMPolicy`'s decisions
    (:class:`MixedPETMPolicy`'s with :math:`\\varepsilon > 0`) exactly, and a finite huge :math:`\\theta` wherever
    :math:`|\\sigma_k| > \\eta_k/\\theta`.

    **Girard's property** :math:`\\eta_k \\ge 0`. It holds at every instant when :math:`\\theta \\ge \\theta_{\\min}
    = \\Delta e^{\\beta\\Delta}` (enforced) and every fire decision is carried out (an update follows it, as in
    the ``trigger`` and ``agent_trigger`` views; updates the policy did not ask for are fine): without an
    update :math:`\\eta_k + \\theta\\sigma_k \\ge 0`, so :math:`\\eta_{k+1} \\ge (e^{-\\beta\\Delta} -
    \\Delta/\\theta)\\,\\eta_k \\ge 0`; with one :math:`\\sigma_k^+ \\ge 0`. (The continuous-time law needs only
    :math:`\\theta > 0`; the sampled one needs the margin :math:`\\Delta` of one period.) With
    :math:`\\eta \\ge 0` the rule fires only where the PETM does. A decision that is not carried out (a diverged
    env ignores them) may leave :math:`\\eta < 0`; the rule is then more eager than the PETM.

    **Defaults** (:func:`make_reference_policy`): :math:`\\beta = \\gamma`, the preset's rate of :math:`W` (the
    rate of Theorems 1-2's certificate: the stored slack is forgotten at the rate the certificate asks of
    :math:`W`, as in Girard's Lyapunov argument on :math:`V + \\eta`); :math:`\\theta = \\max(1/\\beta,
    \\theta_{\\min})`, the time scale on which the slack is stored, raised to the smallest :math:`\\theta` that keeps
    :math:`\\eta \\ge 0`; :math:`\\eta_{\\text{init}} = 0`: no slack that was not earned, so the first decision is
    the PETM's. Theorems 1-2 do not cover the dynamic trigger (it is not a :class:`PETMPolicy`).

    **State.** The policy is stateful: :math:`\\eta` ``(*batch_shape, N)`` lives in the policy. :meth:`reset`
    starts every episode of a batch (:func:`train.evaluation.evaluate_policy` calls it; all episodes start
    together); each :meth:`~ReferencePolicy.compute_action` is the next sampling instant (it first forms
    :math:`\\eta_k` from the last instant's margin, reading who updated at :math:`t_{k-1}` from the observation:
    not ``pending`` and ``since`` :math:`< 1.5\\Delta`, then decides). Without :meth:`reset`, with another batch
    shape, or with an observation that is not later than the last one (a new episode without :meth:`reset`, or
    one instant twice) it raises :class:`~petic_env.errors.ConfigError` naming ``reset``. Same observations,
    same decisions: nothing in it is random.

    Parameters
    ----------
    psi1, psi2
        :math:`\\psi_1, \\psi_2 \\ge 1` of the PETM it extends.
    offset
        :math:`\\varepsilon \\ge 0`, in units of :math:`W` (needs the time, as :class:`MixedPETMPolicy`);
        :math:`\\varepsilon / W(y(t_s))` is capped at ``OBS_CLIP`` where :math:`W(y(t_s))` underflows.
    beta
        :math:`\\beta \\ge 0` (1/s).
    theta
        :math:`\\theta \\ge \\Delta e^{\\beta\\Delta}` (s), or ``math.inf`` (the static PETM).
    eta0
        :math:`\\eta_{\\text{init}} \\ge 0`.
    weight, decay_rate
        :math:`P` and :math:`\\gamma` of the env's :math:`W` (used only with :math:`\\varepsilon > 0`).
    horizon, sampling_period
        :math:`T` (the time of a centralised state) and :math:`\\Delta > 0`.
    """

    psi1: float = 1.0
    psi2: float = 1.0
    offset: float = 0.0
    beta: float = 1.0
    theta: float = math.inf
    eta0: float = 0.0
    weight: Any = 1.0
    decay_rate: float = 0.0
    horizon: float = 0.0
    sampling_period: float = 0.0

    def __post_init__(self) -> None:
        if not (isinstance(self.sampling_period, int | float) and self.sampling_period > 0):
            raise ConfigError("sampling_period", f"expected Delta > 0, got {self.sampling_period!r}")
        self.psi1 = check_float(self.psi1, "psi1", 1.0, what="a threshold >= 1")
        self.psi2 = check_float(self.psi2, "psi2", 1.0, what="a threshold >= 1")
        self.offset = check_float(self.offset, "offset", 0.0, what="a mixed-threshold offset >= 0")
        self.beta = check_float(self.beta, "beta", 0.0, what="a forgetting rate beta >= 0")
        self.eta0 = check_float(self.eta0, "eta0", 0.0, what="an initial eta >= 0")
        if not (isinstance(self.theta, int | float) and not isinstance(self.theta, bool)
                and self.theta == math.inf):
            self.theta = check_float(self.theta, "theta", self.theta_min,
                                     what=f"theta >= Delta e^(beta Delta) = {self.theta_min:.6g} s (eta >= 0) "
                                          "or inf")
        self.theta = float(self.theta)
        self._eta: np.ndarray | None = None        # (*batch, N): eta_k of the last decision
        self._sigma: np.ndarray | None = None      # (*batch, N): sigma_k of the last decision
        self._last: np.ndarray | None = None       # (*batch,): the time of the last decision (nan: unknown)

    def __eq__(self, other: object) -> bool:  # ``weight`` may be a matrix: compared as arrays; state is not compared
        if other.__class__ is not self.__class__:
            return NotImplemented
        return all(np.array_equal(getattr(self, f.name), getattr(other, f.name)) for f in dataclasses.fields(self))

    __hash__ = None  # type: ignore[assignment]

    @property
    def theta_min(self) -> float:
        """:math:`\\Delta e^{\\beta\\Delta}`: the smallest :math:`\\theta` that keeps :math:`\\eta \\ge 0` (class notes)."""
        return float(self.sampling_period * math.exp(self.beta * self.sampling_period))

    @property
    def eta(self) -> np.ndarray | None:
        """A copy of :math:`\\eta_k` ``(*batch_shape, N)``, the value the last decision used (``None`` before
        :meth:`reset`)."""
        return None if self._eta is None else self._eta.copy()

    def reset(self, batch_shape: Any = ()) -> None:
        """Start new episodes: :math:`\\eta = \\eta_{\\text{init}}` for ``batch_shape`` batched episodes (``()``: one
        episode, dict observations or ``(N, obs_dim)`` rows; ``(E,)``: ``(E, ...)`` observations)."""
        shape = (int(batch_shape),) if isinstance(batch_shape, int | np.integer) else tuple(int(b) for b in batch_shape)
        self._eta = np.full((*shape, self.num_agents), self.eta0)
        self._sigma = None
        self._last = None

    def _time_of_state(self, frac: np.ndarray) -> np.ndarray | None:
        return _snap_time(frac, self.horizon, self.sampling_period)

    def act_rows(self, rows: np.ndarray) -> np.ndarray:
        return self.act_rows_at(rows, None)

    def margin(self, rows: np.ndarray, t: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """``(sigma, W_s)``: the relative margin :math:`\\sigma_k` ``(..., N)`` of the rows and the references
        :math:`W(y(t_s))` (``None`` with :math:`\\varepsilon = 0`, which needs neither them nor the time)."""
        psi = np.where(self._pending(rows), self.psi1, self.psi2)
        ratio = self._ratio(rows)
        if self.offset == 0.0:
            return psi - ratio, None
        clock = _clock(self, rows, t)
        if np.isnan(clock).any():
            raise ConfigError("t", "the dynamic trigger with a mixed threshold needs the time of the observation: "
                                   "pass the centralised state or compute_action(obs, t=...)")
        W = _observed_W(rows, clock, self.virtual_dim, self.weight, self.decay_rate)[..., None]   # (..., 1)
        W_s = W / ratio
        return psi - ratio + self._relative_offset(W_s), W_s

    def _relative_offset(self, W_s: np.ndarray) -> np.ndarray:
        from petic_env.laws.reward import OBS_CLIP

        with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
            rel = self.offset / W_s
        return np.where(np.isnan(rel) | (rel > OBS_CLIP), OBS_CLIP, rel)

    def act_rows_at(self, rows: np.ndarray, t: np.ndarray | None) -> np.ndarray:
        if self.mode in ("threshold", "gain"):
            raise ConfigError("policy", f"the dynamic trigger has no meaning in {self.mode!r} mode")
        if self._eta is None:
            raise ConfigError("reset", "the dynamic trigger keeps eta per episode: call policy.reset(batch_shape) "
                                       "at the start of every episode (train.evaluation.evaluate_policy does)")
        if rows.shape[:-1] != self._eta.shape:
            raise ConfigError("reset", f"the policy was reset for {self._eta.shape[:-1]} episodes of {self.num_agents} "
                                       f"followers, got observations of {rows.shape[:-2]} episodes of "
                                       f"{rows.shape[-2]}: call reset({rows.shape[:-2]}) first")
        delta = float(self.sampling_period)
        clock = _clock(self, rows, t)
        sigma, W_s = self.margin(rows, t)
        if self._sigma is not None:
            last = self._last
            known = np.isfinite(clock) & np.isfinite(last)
            if np.any(known & (clock < last + 0.5 * delta)):
                raise ConfigError("reset", "an observation not later than the last one (a new episode, or one "
                                           "sampling instant twice): call policy.reset(batch_shape) at the start "
                                           "of every episode, and compute_action once per sampling instant")
            updated = ~self._pending(rows) & (self._since(rows) < 1.5 * delta)  # updated at t_{k-1}
            after = self.psi2 - 1.0 + (self._relative_offset(W_s) if W_s is not None else 0.0)
            self._eta = math.exp(-self.beta * delta) * self._eta + delta * np.where(updated, after, self._sigma)
        with np.errstate(invalid="ignore"):
            fire = (sigma < -self._eta / self.theta).astype(np.int64)
        self._sigma, self._last = sigma, clock
        return self._impulse(fire) if self.mode == "impulse" else fire


def _observed_W(rows: np.ndarray, t: np.ndarray, virtual_dim: int, weight: Any, decay_rate: float) -> np.ndarray:
    """:math:`W(y(t)) = e^{\\gamma t} y^T P y` ``(...,)`` of observation rows ``(..., N, obs_dim)`` at times ``t``
    (the stacked :math:`y`, agent-major, as the env's :math:`W`)."""
    y = rows[..., :virtual_dim].reshape(*rows.shape[:-2], -1)       # (..., N m), agent-major
    P = np.asarray(weight, dtype=np.float64)
    quad = float(P) * np.einsum("...k,...k->...", y, y) if P.ndim == 0 else np.einsum("...k,kl,...l->...", y, P, y)
    return np.exp(decay_rate * np.broadcast_to(t, quad.shape)) * quad


def _snap_time(frac: np.ndarray, horizon: float, delta: float) -> np.ndarray | None:
    """:math:`t` from the centralised state's :math:`t/T` (float32), rounded to the sampling instant
    :math:`\\mathrm{round}(t/\\Delta)\\Delta` it is (``None`` without a horizon)."""
    if not horizon > 0:
        return None
    t = np.asarray(frac, dtype=np.float64) * horizon
    return np.rint(t / delta) * delta if delta > 0 else t


def _clock(policy: ReferencePolicy, rows: np.ndarray, t: np.ndarray | None) -> np.ndarray:
    """``(...,)`` time of each batch entry of ``rows``: ``t`` when given, else ``since`` of a pending agent
    (:math:`t - 0`), else ``nan``."""
    batch = rows.shape[:-2]
    if t is not None:
        return np.broadcast_to(np.asarray(t, dtype=np.float64), batch).copy()
    since = np.where(policy._pending(rows), policy._since(rows), -np.inf).max(axis=-1)
    return np.where(np.isfinite(since), since, np.nan)


def parse_policy_name(name: Any) -> tuple[str, int | None]:
    """``(base, k)`` of a reference policy's name: ``burst:K`` -> ``("burst", K)``, ``petm`` -> ``("petm", None)``.

    Raises
    ------
    ConfigError
        Naming ``policy`` for an unknown name or a malformed ``burst:K``.
    """
    if not isinstance(name, str):
        raise ConfigError("policy", f"expected one of {REFERENCE_POLICIES} (or burst:K), got {name!r}")
    base, colon, arg = name.partition(":")
    if base not in REFERENCE_POLICIES or (colon and base != "burst"):  # dynamic: its parameters are arguments
        raise ConfigError("policy", f"expected one of {REFERENCE_POLICIES} (or burst:K), got {name!r}")
    if not colon:
        return base, None
    if not arg.isdigit() or int(arg) < 1:
        raise ConfigError("policy", f"expected burst:K with K an integer >= 1, got {name!r}")
    return base, int(arg)


def make_reference_policy(name: str, env: Any, preset: str | None = None, period: int = 1, *,
                          psi: float | None = None, psi1: float | None = None, offset: float | None = None,
                          k: int | None = None, beta: float | None = None, theta: float | None = None,
                          eta0: float | None = None, psi_early: Any = None,
                          switch: int | None = None) -> ReferencePolicy:
    """A reference policy for ``env`` (a PETIC parallel env, Gymnasium view or vector env).

    Parameters
    ----------
    name
        ``petm``, ``fixed``, ``always``, ``never``, ``burst``, ``burst:K``, ``dynamic`` or ``scheduled``
        (:data:`REFERENCE_POLICIES`).
    env
        Anything with a ``config`` (:class:`~petic_env.envs.core.EnvConfig`) attribute;
        Gymnasium views also carry ``view``.
    preset
        PETM parameters from this preset of the env's scenario (default: the env's reference).
    period
        For ``fixed``: fire every ``period`` sampling instants.
    psi, psi1
        For ``petm``, ``burst``, ``dynamic`` and ``scheduled`` (its late phase): the PETM's :math:`\\psi_2` and :math:`\\psi_1` (``>= 1``; default
        the preset's), so that a tuned PETM is just parameters. For ``petm`` and ``burst``, ``psi`` may also be
        a sequence of one :math:`\\psi_{2,i}` per follower (agent order): follower :math:`i` fires iff
        :math:`W(y(t)) > \\psi_{2,i} W(y(t_{s,i})) (+ \\varepsilon)`.
    psi_early, switch
        For ``scheduled`` (:class:`ScheduledPETMPolicy`): the thresholds of the first ``switch`` sampling
        instants (one, or one per follower; default the preset's :math:`\\psi_2`) and ``switch`` :math:`K \\ge 1`
        (default 1).
    offset
        For ``petm``, ``burst``, ``dynamic`` and ``scheduled``: the mixed threshold :math:`\\varepsilon \\ge 0` (default the
        preset's ``trigger_offset`` where it has one, else 0); :math:`\\varepsilon > 0` gives a
        :class:`MixedPETMPolicy` (``petm``, ``burst``).
    k
        For ``burst``: the instants of the burst (default 1, or the ``K`` of ``burst:K``).
    beta, theta, eta0
        For ``dynamic`` (:class:`DynamicPETMPolicy`): the forgetting rate :math:`\\beta \\ge 0` (1/s; default the
        preset's rate :math:`\\gamma` of :math:`W`), :math:`\\theta \\ge \\Delta e^{\\beta\\Delta}` (s, or
        ``math.inf``: the PETM; default :math:`\\max(1/\\beta, \\Delta e^{\\beta\\Delta})`) and
        :math:`\\eta_{\\text{init}} \\ge 0` (default 0).

    Raises
    ------
    ConfigError
        Naming ``policy`` for an unknown name, or the argument (``psi``, ``psi1``, ``offset``, ``k``,
        ``beta``, ``theta``, ``eta0``, ``psi_early``, ``switch``, ``period``) that is out of range or given to a
        policy without it.
    """
    base_name, k_named = parse_policy_name(name)
    base = getattr(env, "unwrapped", env)
    config: EnvConfig = base.config
    sc = config.scenario
    mode = getattr(base, "view", config.action_mode)
    c = sc.controller(preset) if preset is not None else config.resolved
    common = {"mode": mode, "num_agents": sc.num_followers, "virtual_dim": sc.virtual_dim,
              "agents": tuple(sc.agent_names), "gains": tuple(float(g) for g in c.gains)}
    if base_name not in ("petm", "burst", "dynamic", "scheduled"):
        for arg, value in (("psi", psi), ("psi1", psi1), ("offset", offset), ("k", k)):
            if value is not None:
                raise ConfigError(arg, f"only the petm, burst, dynamic and scheduled policies take {arg}, got "
                                       f"{arg}={value!r} for {name!r}")
    if base_name != "scheduled":
        for arg, value in (("psi_early", psi_early), ("switch", switch)):
            if value is not None:
                raise ConfigError(arg, f"only the scheduled policy takes {arg}, got {arg}={value!r} for {name!r}")
    if base_name != "dynamic":
        for arg, value in (("beta", beta), ("theta", theta), ("eta0", eta0)):
            if value is not None:
                raise ConfigError(arg, f"only the dynamic policy takes {arg}, got {arg}={value!r} for {name!r}")
    if base_name == "dynamic":
        if k is not None:
            raise ConfigError("k", f"only the burst policy takes k, got k={k!r} for 'dynamic'")
        return _dynamic(common, c, config, psi, psi1, offset, beta, theta, eta0)
    if base_name == "scheduled":
        if k is not None:
            raise ConfigError("k", f"only the burst policy takes k, got k={k!r} for 'scheduled'")
        late = make_reference_policy("petm", env, preset, psi=psi, psi1=psi1, offset=offset)
        early = make_reference_policy("petm", env, preset, psi=psi_early, psi1=psi1, offset=offset)
        return ScheduledPETMPolicy(**common, switch=check_int(1 if switch is None else switch, "switch", 1),
                                   early=early, late=late, horizon=float(config.T),
                                   sampling_period=float(config.resolved.sampling_period))
    if base_name in ("petm", "burst"):
        psi2 = c.trigger_threshold if psi is None else _thresholds(psi, sc.num_followers)
        p1 = c.initial_threshold if psi1 is None else check_float(psi1, "psi1", 1.0, what="a threshold >= 1")
        eps = float(getattr(c, "trigger_offset", 0.0)) if offset is None else \
            check_float(offset, "offset", 0.0, what="a mixed-threshold offset >= 0")
        resolved = config.resolved
        if eps > 0:
            petm: ReferencePolicy = MixedPETMPolicy(
                **common, psi1=float(p1), psi2=psi2, offset=eps, weight=np.asarray(resolved.trigger_weight),
                decay_rate=float(resolved.decay_rate), horizon=float(config.T),
                sampling_period=float(resolved.sampling_period))
        else:
            petm = PETMPolicy(**common, psi1=float(p1), psi2=psi2)
        if base_name == "petm":
            if k is not None:
                raise ConfigError("k", f"only the burst policy takes k, got k={k!r} for 'petm'")
            return petm
        if k is not None and k_named is not None and check_int(k, "k", 1) != k_named:
            raise ConfigError("k", f"{name!r} names k = {k_named}, got k={k!r} as well")
        kk = check_int(k if k is not None else (k_named or 1), "k", 1)
        return BurstPolicy(**common, k=kk, petm=petm, horizon=float(config.T),
                           sampling_period=float(resolved.sampling_period))
    if base_name == "fixed":
        return FixedPeriodPolicy(**common, period=check_int(period, "period", 1),
                                 sampling_period=config.resolved.sampling_period)
    if base_name == "always":
        return AlwaysPolicy(**common)
    return NeverPolicy(**common)


def _thresholds(psi: Any, num_agents: int) -> float | tuple[float, ...]:
    """``psi`` of :func:`make_reference_policy`: one :math:`\\psi_2 \\ge 1`, or one per follower (a tuple)."""
    if np.ndim(psi) == 0:
        return check_float(psi, "psi", 1.0, what="a threshold >= 1")
    if np.shape(psi) != (num_agents,):
        raise ConfigError("psi", f"expected one threshold or {num_agents} (one per follower), got shape "
                                 f"{np.shape(psi)}")
    return tuple(check_float(v, f"psi[{i}]", 1.0, what="a threshold >= 1") for i, v in enumerate(psi))


def _dynamic(common: dict[str, Any], c: Any, config: EnvConfig, psi: float | None, psi1: float | None,
             offset: float | None, beta: float | None, theta: float | None, eta0: float | None) -> DynamicPETMPolicy:
    """The ``dynamic`` policy of :func:`make_reference_policy` (its defaults: :class:`DynamicPETMPolicy`)."""
    resolved = config.resolved
    delta = float(resolved.sampling_period)
    psi2 = c.trigger_threshold if psi is None else check_float(psi, "psi", 1.0, what="a threshold >= 1")
    p1 = c.initial_threshold if psi1 is None else check_float(psi1, "psi1", 1.0, what="a threshold >= 1")
    eps = float(getattr(c, "trigger_offset", 0.0)) if offset is None else \
        check_float(offset, "offset", 0.0, what="a mixed-threshold offset >= 0")
    b = float(c.decay_rate) if beta is None else check_float(beta, "beta", 0.0, what="a forgetting rate beta >= 0")
    if theta is None:
        theta = max(1.0 / b if b > 0 else math.inf, delta * math.exp(b * delta))
    return DynamicPETMPolicy(**common, psi1=float(p1), psi2=float(psi2), offset=eps, beta=b, theta=theta,
                             eta0=0.0 if eta0 is None else eta0, weight=np.asarray(resolved.trigger_weight),
                             decay_rate=float(resolved.decay_rate), horizon=float(config.T), sampling_period=delta)
