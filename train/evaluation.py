"""Batched evaluation of any policy on held-out episode seeds, with convergence-aware metrics.

A policy is anything with ``compute_action(state)`` where ``state`` is the
``(E, N*obs_dim + 1)`` centralised state of a Gymnasium view (the analytic
policies of :mod:`agents`, :class:`train.common.LearnedPolicy`, RLlib
wrappers). All ``E`` episodes run as one batched simulation; episode ``e``
uses seed ``seeds[e]``, so every policy meets the same noise.

Stateful policies (a memory across sampling instants, e.g. :class:`agents.DynamicPETMPolicy`'s :math:`\\eta`):
a policy with a ``reset`` method has ``reset((E,))`` called once before the first step, all ``E`` episodes
starting together; then one ``compute_action`` per sampling instant, in order. Policies without ``reset`` are
called as before.

Metrics per episode (:data:`METRICS`); :math:`|y|^2 = \\sum_i y_i^Ty_i` is the squared Euclidean norm of the
stacked virtual state (eq. (04)), the norm of Theorems 1-2's bound
:math:`\\mathbb{E}|y(t)|^2 \\le M e^{-\\gamma t}\\mathbb{E}|y(0)|^2` (not :math:`y^TPy`: the condition number of
:math:`P` is inside :math:`M`):

===================  =============================================================================
``final_sq``         :math:`|y(T)|^2`
``sq_integral``      :math:`\\int_0^T |y(t)|^2 dt` (sub-step rectangle rule)
``updates``          sampling instants at which at least one follower fired
``agent_updates``    impulses summed over followers
``messages``         messages sent and received, summed over followers
``energy``           :math:`\\sum_i (\\tau_i(T) - \\tau_i(0))`
``return``           sum over steps and followers of the reward
``min_interval``     smallest inter-event time of the synchronous events (``nan`` if < 2 events)
``diverged``         1 if the path diverged (its metrics are then those of the frozen state)
``converged``        1 if :math:`|y(T)|^2 \\le \\varepsilon |y(0)|^2` (:func:`convergence`; ``eps``, default
                     :math:`10^{-6}`), and the path did not diverge
``time_to_eps``      the first sampling instant from which :math:`|y|^2 \\le \\varepsilon|y(0)|^2` holds at every
                     later instant to :math:`T` (it *stays* below; ``nan`` if the last instant is above)
``decay_rate``       the fitted mean-square decay rate: minus the least-squares slope of
                     :math:`\\ln|y|^2` against :math:`t` over the sampling instants of the second half
                     :math:`[T/2, T]` (:func:`fitted_decay_rate`); compare with ``certified_rate``
``bound_violation``  fraction of sampling instants with :math:`|y(t)|^2 > M e^{-\\gamma t}|y(0)|^2`
                     (:func:`bound_violation`; :math:`M, \\gamma` of :func:`policy_bound`). The theorems bound the
                     *mean* :math:`\\mathbb{E}|y|^2`: a single path above the bound contradicts nothing; the
                     policy-level check is :func:`policy_bound_check` on the mean over episodes
``certified_rate``   :math:`\\gamma` of the bound: the rate the certificate guarantees for this policy
                     (:func:`policy_bound`), ``nan`` for a policy without a certificate (its
                     ``bound_violation`` is then measured against the reference bound)
``shield_updates``   sampling instants at which a safe mode's PETM fired and the policy had not asked to
===================  =============================================================================

With ``record=True`` :func:`evaluate_policy` also returns ``times`` and ``sq`` ``(E, S)`` (:math:`|y|^2` at every
sampling instant after the step), ``fired0`` ``(S, N)`` (who fired at each instant of the first episode, for event
rasters) and ``sq0`` ``(E,)`` (:math:`|y(0)|^2`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium.utils import seeding

from petic_env.envs.core import EnvConfig, PeticCore
from petic_env.envs.gym_view import actions_to_matrix, view_config
from petic_env.errors import ConfigError

__all__ = ["DEFAULT_EPS", "METRICS", "PolicyBound", "bound_violation", "convergence", "episode_metrics",
           "evaluate_policy",
           "fitted_decay_rate", "initial_square", "policy_bound", "policy_bound_check", "reference_bound",
           "summarize"]

METRICS = ("final_sq", "sq_integral", "updates", "agent_updates", "messages", "energy", "return",
           "min_interval", "diverged", "converged", "time_to_eps", "decay_rate", "bound_violation",
           "certified_rate", "shield_updates")

#: :math:`\\varepsilon` of ``converged`` and ``time_to_eps``: :math:`|y(T)|^2 \\le \\varepsilon |y(0)|^2`
DEFAULT_EPS = 1e-6
#: ln is taken of max(|y|^2, this) in the decay fit (a state that underflowed to 0 stays finite)
SQ_FLOOR = 1e-300


# ---------------------------------------------------------------------- metrics of trajectories
def convergence(times: np.ndarray, sq: np.ndarray, sq0: np.ndarray | float,
                eps: float = DEFAULT_EPS) -> tuple[np.ndarray, np.ndarray]:
    """``(converged, time_to_eps)`` per episode from :math:`|y|^2` at the sampling instants.

    Parameters
    ----------
    times
        ``(S,)`` or ``(E, S)`` sampling instants, increasing.
    sq
        ``(E, S)`` :math:`|y(t)|^2`; the last column is :math:`|y(T)|^2`.
    sq0
        :math:`|y(0)|^2`, scalar or ``(E,)``.
    eps
        :math:`\\varepsilon > 0`.

    Returns
    -------
    converged
        ``(E,)`` 1.0 where :math:`|y(T)|^2 \\le \\varepsilon|y(0)|^2` (a NaN state counts as not converged).
    time_to_eps
        ``(E,)`` the first instant :math:`t_k` with :math:`|y(t_j)|^2 \\le \\varepsilon|y(0)|^2` for every
        :math:`j \\ge k` (the state stays below from then on; the first crossing can be earlier when the state
        comes back above); ``nan`` where the last instant is above.
    """
    if not (math.isfinite(eps) and eps > 0):
        raise ConfigError("eps", f"expected a tolerance > 0, got {eps!r}")
    sq = np.atleast_2d(np.asarray(sq, dtype=float))
    E, S = sq.shape
    t = np.broadcast_to(np.asarray(times, dtype=float), (E, S))
    level = eps * np.broadcast_to(np.asarray(sq0, dtype=float), (E,))[:, None]
    below = sq <= level                                   # NaN compares False: above
    # stays below from k on: the reversed cumulative AND
    stays = np.flip(np.logical_and.accumulate(np.flip(below, axis=1), axis=1), axis=1)
    converged = below[:, -1].astype(float)
    first = np.argmax(stays, axis=1)
    tte = np.where(stays[:, -1], t[np.arange(E), first], np.nan)
    return converged, tte


def fitted_decay_rate(times: np.ndarray, sq: np.ndarray, start_fraction: float = 0.5) -> np.ndarray:
    """Minus the least-squares slope of :math:`\\ln|y|^2` against :math:`t`, per row, over the instants with
    :math:`t \\ge t_0 + f (t_{\\max} - t_0)` (``start_fraction`` :math:`f`, default the second half).

    For :math:`|y(t)|^2 = c e^{-\\gamma t}` it is :math:`\\gamma` exactly; ``sq`` may be one mean-square curve
    ``(S,)`` (the policy-level rate: pass :math:`\\mathbb{E}|y|^2`) or ``(E, S)`` paths. :math:`\\ln` is taken of
    :math:`\\max(|y|^2, 10^{-300})`; a row with a NaN in the window gives ``nan``.
    """
    sq = np.asarray(sq, dtype=float)
    one = sq.ndim == 1
    sq2 = np.atleast_2d(sq)
    t = np.broadcast_to(np.asarray(times, dtype=float), sq2.shape)
    t0, t1 = t[:, :1], t[:, -1:]
    win = t >= t0 + start_fraction * (t1 - t0) - 1e-12
    if not np.all(win.sum(axis=1) >= 2):
        raise ConfigError("times", "expected at least two sampling instants in the fitted window")
    ln = np.log(np.maximum(sq2, SQ_FLOOR))
    n = win.sum(axis=1)
    tm = np.where(win, t, 0.0).sum(axis=1) / n
    lm = np.where(win, ln, 0.0).sum(axis=1) / n
    dt = np.where(win, t - tm[:, None], 0.0)
    slope = (dt * np.where(win, ln - lm[:, None], 0.0)).sum(axis=1) / (dt * dt).sum(axis=1)
    rate = -slope
    return float(rate[0]) if one else rate


def bound_violation(sq: np.ndarray, bound: np.ndarray) -> np.ndarray:
    """Fraction of the sampling instants, per episode, where :math:`|y(t)|^2` is above ``bound`` ``(S,)`` or
    ``(E, S)`` (NaN states count as above; a NaN bound gives ``nan``)."""
    sq = np.atleast_2d(np.asarray(sq, dtype=float))
    b = np.broadcast_to(np.asarray(bound, dtype=float), sq.shape)
    if np.isnan(b).any():
        return np.full(sq.shape[0], np.nan)
    return (~(sq <= b)).mean(axis=1)


def policy_bound_check(sq: np.ndarray, bound: np.ndarray, z: float = 2.0) -> dict[str, float]:
    """The theorem's statement on the mean: :math:`\\overline{|y(t)|^2}` over episodes against ``bound`` ``(S,)``.

    Returns the fraction of instants where the sample mean is above the bound, the fraction where it is above by
    more than ``z`` standard errors (a real excess at about the one-sided 97.7 % level for ``z = 2``), and the
    largest ratio mean / bound.
    """
    sq = np.atleast_2d(np.asarray(sq, dtype=float))
    b = np.asarray(bound, dtype=float)
    E = sq.shape[0]
    mean = sq.mean(axis=0)
    se = sq.std(axis=0, ddof=1) / math.sqrt(E) if E > 1 else np.zeros_like(mean)
    if np.isnan(b).any():
        return {"above": math.nan, "above_by_z_se": math.nan, "max_ratio": math.nan}
    return {"above": float(np.mean(~(mean <= b))), "above_by_z_se": float(np.mean(~(mean - z * se <= b))),
            "max_ratio": float(np.nanmax(mean / b)) if np.all(b > 0) else math.nan}


# ---------------------------------------------------------------------- the bound of a policy
@dataclass(frozen=True)
class PolicyBound:
    """:math:`M e^{-\\gamma t}|y(0)|^2` for one policy: ``certified`` tells whether the theorem covers it, ``source``
    how it was found (``shield``, ``petm``, ``reference`` or ``none``)."""

    gamma: float
    M: float
    certified: bool
    source: str

    def __call__(self, t: np.ndarray, sq0: np.ndarray | float) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        s0 = np.asarray(sq0, dtype=float)
        if s0.ndim:  # one |y(0)|^2 per episode: rows of the result
            s0 = s0.reshape(-1, 1)
        return self.M * np.exp(-self.gamma * t) * s0


def reference_bound(cfg: EnvConfig) -> PolicyBound:
    """The bound of the safe trigger mode on the scenario's default preset (``shield="petm"`` at its defaults: the
    threshold and rate :meth:`petic_env.shield.Certificate.split` shares the margin into); the yardstick of
    policies without a certificate. ``nan`` when the scenario has no certified preset."""
    try:
        safe = EnvConfig(scenario=cfg.scenario, action_mode="trigger", coordination="synchronous", shield="petm",
                         horizon=cfg.horizon, max_cycles=cfg.max_cycles).safe
    except ConfigError:
        return PolicyBound(math.nan, math.nan, False, "none")
    return PolicyBound(float(safe["decay_rate"]), float(safe["bound_constant"]), False, "reference")


def policy_bound(cfg: EnvConfig, policy: Any, view: str) -> PolicyBound:
    """The bound Theorem 1 (2) gives ``policy`` in the env ``cfg``, else :func:`reference_bound` (not certified).

    * a safe mode (``cfg.safe``): the safe modes' rate :math:`\\gamma_s` and :math:`M` (any policy keeps it);
    * the analytic PETM (:class:`agents.PETMPolicy`) in the synchronous ``trigger`` view (full jumps: the
      ``agent_trigger`` view lets followers fire alone, which the certificate does not cover) with threshold :math:`\\psi_2 < e^{m}`
      (:meth:`petic_env.shield.Certificate.max_threshold` at rate 0): its condition, written with the preset's
      rate :math:`\\gamma`, implies the one with any rate :math:`\\gamma' \\le \\gamma`, so it is certified at
      :math:`\\gamma' = \\min(\\gamma, (m - \\ln\\psi_2)/(c\\Delta))` (:meth:`~petic_env.shield.Certificate.rate`),
      with :math:`M` at that rate.
    """
    if cfg.safe is not None:
        return PolicyBound(float(cfg.safe["decay_rate"]), float(cfg.safe["bound_constant"]), True, "shield")
    from agents import PETMPolicy

    if isinstance(policy, PETMPolicy) and view == "trigger":  # synchronous: full jumps only
        from petic_env.shield import certify

        cert = certify(cfg.scenario, cfg.resolved, cfg.T)
        psi = float(policy.psi2)
        if cert.margin > 0 and 1.0 <= psi < cert.max_threshold(0.0) and math.isclose(policy.psi1,
                                                                                    cfg.resolved.initial_threshold):
            rate = min(float(cfg.resolved.decay_rate), cert.rate(psi))
            return PolicyBound(rate, cert.bound_constant(rate), True, "petm")
    return reference_bound(cfg)


def initial_square(cfg: EnvConfig) -> float:
    """:math:`|y(0)|^2` of the scenario's (deterministic) initial state, in virtual coordinates (eq. (04))."""
    from petic_env.dynamics import StackedModel

    model = StackedModel.build(cfg.scenario, cfg.model)
    y0 = model.virtual(model.initial_state[None])
    return float(np.sum(y0 ** 2))


def episode_metrics(core: PeticCore, cfg: EnvConfig, times: np.ndarray, sqs: np.ndarray, any_fire: np.ndarray,
                    shield_any: np.ndarray, ret: np.ndarray, bound: PolicyBound,
                    eps: float = DEFAULT_EPS) -> dict[str, np.ndarray]:
    """The :data:`METRICS` ``(E,)`` of ``E`` finished episodes of ``core`` (module docstring), the one definition
    used by :func:`evaluate_policy` and by the RLlib metrics env (``train.rllib_ppo``).

    ``times``, ``sqs`` ``(E, S)``: :math:`t` and :math:`|y|^2` after each step; ``any_fire``, ``shield_any``
    ``(E, S)``: at least one follower fired, the shield fired without being asked; ``ret`` ``(E,)``: the returns;
    ``bound``: the :class:`PolicyBound` of ``bound_violation`` and ``certified_rate``.
    """
    y = core.loop.y                                                   # (E, N, m)
    T = core.loop.t                                                   # (E,)
    tau_end = core.loop.power[None, :] * T[:, None]                   # (E, N)
    if core.scenario.energy_model == "per_update":
        tau_end = tau_end + core.scenario.update_cost * core.loop.updates
    E, S = sqs.shape
    dt_inst = cfg.resolved.sampling_period
    min_int = np.full(E, np.nan)
    for e in range(E):  # once per episode, after the run
        ev = np.flatnonzero(any_fire[e])
        if ev.size >= 2:
            min_int[e] = np.diff(ev).min() * dt_inst
    diverged = (~core.loop.alive).astype(float)
    sq0 = np.full(E, initial_square(cfg))
    converged, tte = convergence(times, sqs, sq0, eps)
    converged = np.where(diverged > 0, 0.0, converged)
    tte = np.where(diverged > 0, np.nan, tte)
    rate = fitted_decay_rate(times, sqs) if S >= 4 else np.full(E, np.nan)
    return {
        "final_sq": np.einsum("bim,bim->b", y, y),
        "sq_integral": core.square_integral.copy(),
        "updates": any_fire.sum(axis=1).astype(float),
        "agent_updates": core.total_updates.sum(axis=1).astype(float),
        "messages": core.total_messages.sum(axis=1).astype(float),
        "energy": tau_end.sum(axis=1),
        "return": np.asarray(ret, dtype=float),
        "min_interval": min_int,
        "diverged": diverged,
        "converged": converged,
        "time_to_eps": tte,
        "decay_rate": rate,
        "bound_violation": bound_violation(sqs, bound(times, sq0)),
        "certified_rate": np.full(E, bound.gamma if bound.certified else np.nan),
        "shield_updates": shield_any.sum(axis=1).astype(float),
    }


# ---------------------------------------------------------------------- evaluation
def evaluate_policy(policy: Any, view: str, env_kwargs: dict[str, Any], seeds: Sequence[int],
                    record_mean_square: bool = False, progress: bool = False, eps: float = DEFAULT_EPS,
                    bound: PolicyBound | None = None, record: bool = False,
                    late: bool = False) -> dict[str, np.ndarray]:
    """Run one episode per seed with ``policy`` acting in ``view``; return metric arrays ``(E,)`` (:data:`METRICS`).

    ``eps`` is the tolerance of ``converged``/``time_to_eps``; ``bound`` the :class:`PolicyBound` of
    ``bound_violation`` (default :func:`policy_bound`). With ``record`` (or ``record_mean_square``, its older
    name) the result also holds ``times``, ``sq``, ``sq0`` and ``fired0`` (module docstring) and ``bound`` (the
    :class:`PolicyBound` used). ``progress`` shows a progress bar (tqdm, on stderr) over the sampling instants.
    With ``late`` the result also holds ``sq_integral_late`` ``(E,)``, the steady-state cost: :math:`\\int|y|^2dt`
    from the first sampling instant at or after :math:`T/2` to the end (``nan`` for a path that diverged before
    it), accumulated apart from the first half so that a converged path's :math:`10^{-20}` is not lost below the
    rounding of the whole integral (``sq_integral`` is unchanged).
    """
    from tqdm.auto import tqdm

    if not (math.isfinite(eps) and eps > 0):
        raise ConfigError("eps", f"expected a tolerance > 0, got {eps!r}")
    cfg = view_config(view, env_kwargs)
    E = len(seeds)
    core = PeticCore(cfg, num_envs=E)
    core.reset(np.ones(E, dtype=bool), [seeding.np_random(int(s))[0] for s in seeds])
    S = core.n_instants
    reset = getattr(policy, "reset", None)
    if callable(reset):  # a stateful policy starts the E episodes (module docstring)
        reset((E,))
    ret = np.zeros(E)
    any_fire = np.zeros((E, S), dtype=bool)
    shield_any = np.zeros((E, S), dtype=bool)
    fired0 = np.zeros((S, core.N), dtype=bool)
    times = np.zeros((E, S))
    sqs = np.zeros((E, S))
    half = np.full(E, np.nan)  # the first half's integral, once a path reaches T/2 (late)
    t_half = 0.5 * cfg.T - 1e-9 * cfg.resolved.sampling_period
    for k in tqdm(range(S), desc=f"evaluate {E} episodes", unit="step", disable=not progress, mininterval=0.5):
        state = core.global_state()
        action = np.asarray(policy.compute_action(state))
        if view == "trigger":
            action = action.reshape(E)
        matrix = actions_to_matrix(view, action, E, core.N)
        out = core.step(core.check_action(matrix))
        ret += out["reward"].sum(axis=1) if not cfg.team_reward else out["reward"][:, 0]
        fired = np.asarray(out["fired"], dtype=bool)
        any_fire[:, k] = fired.any(axis=1)
        fired0[k] = fired[0]
        if cfg.safe is not None and "shield_fired" in out:
            shield_any[:, k] = np.asarray(out["shield_fired"], dtype=bool).any(axis=1)
        y = core.loop.y
        times[:, k] = core.loop.t
        sqs[:, k] = np.einsum("bim,bim->b", y, y)
        if late:
            now = np.isnan(half) & (core.loop.t >= t_half) & core.loop.alive
            half[now] = core.square_integral[now]
            core.square_integral[now] = 0.0  # in place (the compiled step holds the array): the late part alone
    late_part = None
    if late:
        reached = ~np.isnan(half)
        late_part = np.where(reached, core.square_integral, np.nan)  # summed on its own
        core.square_integral[reached] += half[reached]               # the whole integral again
    pb = bound if bound is not None else policy_bound(cfg, policy, view)
    out_metrics = episode_metrics(core, cfg, times, sqs, any_fire, shield_any, ret, pb, eps)
    if late_part is not None:
        out_metrics["sq_integral_late"] = late_part
    if record or record_mean_square:
        out_metrics.update(times=times, sq=sqs, sq0=np.full(E, initial_square(cfg)), fired0=fired0)
        out_metrics["bound"] = pb  # type: ignore[assignment]
    return out_metrics


def summarize(values: Sequence[float]) -> tuple[float, float, int]:
    """Mean, half-width of the 95 % confidence interval (Student t) and count, ignoring NaN."""
    from scipy import stats

    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    n = v.size
    if n == 0:
        return math.nan, math.nan, 0
    if n == 1:
        return float(v[0]), math.nan, 1
    half = float(stats.t.ppf(0.975, n - 1) * v.std(ddof=1) / math.sqrt(n))
    return float(v.mean()), half, n
