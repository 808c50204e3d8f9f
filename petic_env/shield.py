"""The certified envelope of the safe learning modes: what a learner may do and keep Theorem 1 (2).

Theorem 1's proof (Theorem 2's alike) uses two facts about the closed loop, event by event:

1. every impulse is a full jump (every follower, eq. (06)) with
   :math:`\\mathbb{E}W(y(t_s)) \\le \\lambda_1 e^{(\\lambda+\\gamma)\\Delta - 2\\alpha\\tau}\\mathbb{E}W(y(t_s^-))` (eq. (12));
2. between two events, at every sampling instant, :math:`W(y(t_s + l\\Delta)) \\le \\psi W(y(t_s))`
   (eq. (13)), i.e. the PETM did not fire.

Neither needs the events to be *the PETM's*: any non-anticipating rule that fires whenever the PETM's
condition holds, and may fire more, keeps both, so :math:`\\mathbb{E}|y(t)|^2 \\le Me^{-\\gamma t}\\mathbb{E}|y(0)|^2`
holds whatever a policy adds (``shield="petm"``). Fact 1 needs *full* jumps: a partial impulse of a
subset of followers is not certified (for the UAV-UGV ``certified`` preset every proper subset has
:math:`\\lambda_1 \\ge 1.3`, an expanding jump), so the safe modes need ``coordination="synchronous"``
(the environments' default ``coordination=None`` picks it when a safe mode is on).

With :math:`\\gamma` and :math:`\\psi` free, Assumption 6 reads :math:`\\ln\\psi + \\gamma\\Delta \\le m`,
:math:`m = 2\\alpha\\tau - \\ln\\lambda_1 - \\lambda\\Delta` (Assumption 9: :math:`\\ln\\psi + 2\\gamma\\Delta \\le m'`,
:math:`m' = (2\\alpha\\beta - \\lambda)\\Delta - \\ln\\tilde\\lambda_1`): the margin is shared between the threshold
and the certified rate. :class:`Certificate` holds :math:`\\lambda`, :math:`\\lambda_1` (uniform over the
energy weights on :math:`[0, T]`, :mod:`petic_env.theory`) and gives the largest certified threshold for
a rate (:meth:`Certificate.max_threshold`), the rate of a threshold (:meth:`Certificate.rate`) and the
bound :math:`M e^{-\\gamma t}`. :func:`gain_box` is the largest box of gains around the preset's whose
every corner keeps the certificate: :math:`\\lambda_1` is convex in the gains (the squared
:math:`P`-norm of a matrix affine in them, maximised over :math:`t`), so the whole box keeps it.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np

from petic_env import theory as th
from petic_env.errors import ConfigError
from petic_env.scenario import ControllerConfig, Scenario

__all__ = ["Certificate", "certify", "gain_box"]


@dataclass(frozen=True)
class Certificate:
    """The numbers of Theorem 1 (``case="petic"``) or 2 (``"petic-delay"``) for one preset.

    Attributes
    ----------
    margin
        :math:`m` (Theorem 1) or :math:`m'` (Theorem 2) above: the certificate holds for
        :math:`(\\psi, \\gamma)` with :math:`\\ln\\psi + c\\gamma\\Delta \\le m`, ``c`` 1 (Theorem 1) or 2.
    """

    case: str
    lam: float
    lam1: float
    margin: float
    Delta: float
    psi1: float
    P_cond: float
    horizon: float

    @property
    def rate_factor(self) -> float:
        return 1.0 if self.case == "petic" else 2.0

    def rate(self, psi: float) -> float:
        """The certified rate :math:`\\bar\\gamma` (Remark 9) or :math:`\\bar\\gamma'` (Remark 13) at threshold ``psi``."""
        return (self.margin - math.log(psi)) / (self.rate_factor * self.Delta)

    def max_threshold(self, gamma: float) -> float:
        """The largest :math:`\\psi` certified with rate ``gamma`` (``< 1``: none, the PETM needs :math:`\\psi \\ge 1`)."""
        return math.exp(self.margin - self.rate_factor * gamma * self.Delta)

    def split(self) -> tuple[float, float]:
        """``(psi, gamma)`` with the margin shared equally: :math:`\\ln\\psi = c\\gamma\\Delta = m/2`."""
        if self.margin <= 0:
            raise ConfigError("controller", f"the preset is not certified (margin {self.margin:.4g} <= 0): no safe "
                                            "threshold or rate; see petic check")
        return math.exp(self.margin / 2), self.margin / (2 * self.rate_factor * self.Delta)

    def bound_constant(self, gamma: float) -> float:
        """:math:`M = \\psi_1 e^{(\\lambda+\\gamma)\\Delta}\\lambda_{\\max}(P)/\\lambda_{\\min}(P)` (end of Theorem 1's proof)."""
        return self.psi1 * math.exp((self.lam + gamma) * self.Delta) * self.P_cond

    def bound(self, t: np.ndarray | float, gamma: float, ms0: float) -> np.ndarray:
        """:math:`\\mathbb{E}|y(t)|^2 \\le M e^{-\\gamma t}\\mathbb{E}|y(0)|^2` (Theorems 1 and 2)."""
        return th.mean_square_bound(t, self.bound_constant(gamma), gamma, ms0)


def _case(c: ControllerConfig) -> str:
    return th.theorem_case(c)


def _log_lam1(scenario: Scenario, c: ControllerConfig, gains: np.ndarray, times: np.ndarray,
              mats: th.SystemMatrices | None = None) -> float:
    """:math:`\\ln\\lambda_1` (Theorem 1) or :math:`\\ln\\tilde\\lambda_1` (Theorem 2), uniform over the
    energy weights on ``times`` (log space: no overflow for large :math:`\\alpha\\tau` or long horizons)."""
    mats = mats or th.system_matrices(scenario)
    P = c.weight_matrix(mats.size)
    powers = np.array([f.power for f in scenario.followers])
    if _case(c) == "petic":
        return th.log_jump_gain_uniform(mats, gains, c.alpha, c.energy_offset, powers, P, times)
    b = th.power_for_theorem2(scenario)
    return th.log_delayed_jump_gain_uniform(mats, gains, c.alpha, c.energy_offset, b, powers, P, times)


def _margin(scenario: Scenario, c: ControllerConfig, lam: float, log_lam1: float) -> float:
    """:math:`m = 2\\alpha\\tau - \\ln\\lambda_1 - \\lambda\\Delta` (Assumption 6) or
    :math:`m' = (2\\alpha\\beta - \\lambda)\\Delta - \\ln\\tilde\\lambda_1` (Assumption 9)."""
    if log_lam1 == -math.inf:
        return math.inf
    if _case(c) == "petic":
        return 2 * c.alpha * c.energy_offset - log_lam1 - lam * c.sampling_period
    b = th.power_for_theorem2(scenario)
    return (2 * c.alpha * b - lam) * c.sampling_period - log_lam1


def _check_covered(scenario: Scenario, c: ControllerConfig) -> None:
    """Refuse what neither theorem covers (so no certificate can be issued for it): also the mixed threshold
    (:math:`\\varepsilon > 0`), additive process noise and a maneuvering leader (issue 23), by name."""
    if c.trigger_offset > 0:
        raise ConfigError("controller.trigger_offset", f"preset {c.name!r} has the mixed threshold epsilon = "
                                                       f"{c.trigger_offset:g} > 0: Theorems 1-2 cover the PETM "
                                                       "W > psi W(t_s) (epsilon = 0) only, so no certificate (and "
                                                       "no safe mode) is issued for it")
    noisy = [f.name for f in scenario.followers if f.has_additive_noise]
    if noisy:
        raise ConfigError(f"followers[{noisy[0]}].additive_noise",
                          f"followers {', '.join(noisy)} have additive process noise: E|y(t)|^2 then has a "
                          "noise floor and Theorems 1-2 (mean-square exponential stability) do not cover it")
    if scenario.leader_input is not None and scenario.leader_input.active:
        raise ConfigError("leader_input", "a maneuvering leader (input u_0(t) the followers do not know) drives "
                                          "the errors by -Xi_i u_0(t): Theorems 1-2 do not cover it")
    if scenario.energy_model != "linear":
        raise ConfigError("scenario.energy_model", f"the certificate covers energy_model='linear' only "
                                                   f"(tau_i(t) = tau + beta_i t); {scenario.energy_model!r} adds a "
                                                   "cost per update, and the jump gain is not monotone in the "
                                                   "weights, so lambda_1 of the linear model does not bound it")
    if c.actuation_delay > 0 and c.impulse_form != "reset":
        raise ConfigError("controller.impulse_form", f"preset {c.name!r} has an actuation delay with the "
                                                     f"{c.impulse_form!r} impulse: Theorem 2 covers the reset "
                                                     "impulse (15) with a delay, Theorem 1 the additive (00) "
                                                     "without one; neither certifies this combination")


#: Certificates by scenario object (weakly: a freed scenario's entries go with it, so a new scenario that
#: reuses its ``id`` cannot inherit them), then by the controller's numbers and the horizon.
_CACHE: weakref.WeakKeyDictionary[Scenario, dict[tuple, Certificate]] = weakref.WeakKeyDictionary()


def certify(scenario: Scenario, controller: ControllerConfig, horizon: float | None = None) -> Certificate:
    """The :class:`Certificate` of ``controller`` on ``scenario`` (time-uniform over :math:`[0, T]`, default the
    scenario's horizon; memoised per scenario object).

    Raises
    ------
    ConfigError
        For what neither theorem covers: an energy model other than ``linear``, an actuation delay with the
        additive impulse, the mixed threshold ``controller.trigger_offset`` > 0, additive process noise, a
        maneuvering leader.
    """
    _check_covered(scenario, controller)
    T = float(scenario.horizon if horizon is None else horizon)
    key = (controller.name, tuple(np.asarray(controller.gains).tolist()), controller.alpha,
           controller.energy_offset, controller.sampling_period, controller.actuation_delay,
           controller.impulse_form, controller.initial_threshold, T,
           np.asarray(controller.weight_matrix(scenario.num_followers * scenario.virtual_dim)).tobytes())
    memo = _CACHE.setdefault(scenario, {})
    if key in memo:
        return memo[key]
    mats = th.system_matrices(scenario)
    P = controller.weight_matrix(mats.size)
    lam = th.drift_rate(mats, P)
    times = th.sampling_instants(controller.sampling_period, T)
    log_lam1 = _log_lam1(scenario, controller, np.asarray(controller.gains, float), times, mats)
    ev = np.linalg.eigvalsh(P)
    cert = Certificate(case=_case(controller), lam=float(lam), lam1=math.exp(log_lam1) if log_lam1 < 709.0 else math.inf,
                       margin=float(_margin(scenario, controller, lam, log_lam1)), Delta=controller.sampling_period,
                       psi1=controller.initial_threshold, P_cond=float(ev[-1] / ev[0]), horizon=T)
    memo[key] = cert
    return cert


def gain_box(scenario: Scenario, controller: ControllerConfig, psi: float, gamma: float,
             horizon: float | None = None, tol: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """The largest box :math:`k_i (1 \\pm s)` around the preset's gains whose every corner keeps the certificate at
    threshold ``psi`` and rate ``gamma`` (:math:`\\ln\\psi + c\\gamma\\Delta \\le m(k)`); by convexity the whole box
    does. ``(low, high)`` per follower; ``s`` found by bisection (to ``tol``) on a coarse time grid, then every
    corner checked on the full one (shrinking ``s`` until they pass).

    Raises
    ------
    ConfigError
        When the preset's own gains do not keep the certificate at ``(psi, gamma)``.
    """
    import itertools

    T = float(scenario.horizon if horizon is None else horizon)
    mats = th.system_matrices(scenario)
    lam = th.drift_rate(mats, controller.weight_matrix(mats.size))
    k = np.asarray(controller.gains, float)
    need = math.log(psi) + (1.0 if _case(controller) == "petic" else 2.0) * gamma * controller.sampling_period
    full = th.sampling_instants(controller.sampling_period, T)
    coarse = full[:: max(1, len(full) // 40)]
    corners = np.array(list(itertools.product((-1.0, 1.0), repeat=len(k))))

    def ok(s: float, times: np.ndarray) -> bool:
        return all(_margin(scenario, controller, lam, _log_lam1(scenario, controller, k * (1 + s * sgn), times, mats))
                   >= need for sgn in corners)

    if not ok(0.0, full):
        raise ConfigError("shield", f"the preset's gains do not keep the certificate at psi = {psi:.6g}, "
                                    f"gamma = {gamma:.6g}: no certified gain box")
    lo, hi = 0.0, 1.0
    while ok(hi, coarse) and hi < 64:
        lo, hi = hi, 2 * hi
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid, coarse) else (lo, mid)
    s = lo
    while s > 0 and not ok(s, full):
        s *= 0.9
    bounds = np.sort(np.stack([k * (1 - s), k * (1 + s)]), axis=0)
    return bounds[0], bounds[1]
