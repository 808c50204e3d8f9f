"""Certified gain synthesis: gains :math:`k_i` and a weight :math:`P` meeting Theorem 1 or 2.

Two stages, both with maintained optimizers:

1. **Gains and a per-agent diagonal** :math:`P = \\mathrm{diag}\\{p_i\\} \\otimes I_m`:
   :func:`scipy.optimize.differential_evolution` (seeded, with its L-BFGS-B
   polish) maximizes the certified rate :math:`\\bar\\gamma` of Remark 9
   (Theorem 1) or :math:`\\bar\\gamma'` of Remark 13 (Theorem 2), computed by
   :mod:`petic_env.theory` on :math:`\\mathrm{range}(\\Phi)`.
2. **Full** :math:`P` **for the gains found** (cvxpy): with
   :math:`P = USU^T + s_0(I - UU^T)`, :math:`U` an orthonormal basis of
   :math:`\\mathrm{range}(\\Phi)`, the two bounds are LMIs in :math:`S` for fixed
   :math:`\\mu, \\nu`:

   .. math::

       \\begin{bmatrix} SA_V + A_V^TS + G_V^TSG_V + L_V^TL_V - \\mu S & S \\\\ S & -I \\end{bmatrix} \\preceq 0
       \\quad (\\lambda \\le \\mu,\\ \\text{Assumption 6, Schur complement of } P^TP),
       \\qquad X_V^T S X_V \\preceq \\nu S \\quad (\\lambda_1 \\le \\nu)

   (:math:`X = e^{\\alpha\\tau}I + J` for Theorem 1, :math:`X = J` for Theorem 2).
   For each :math:`\\mu` on a grid, the smallest feasible :math:`\\nu` is found
   by bisection (a generalized eigenvalue problem); the best :math:`\\bar\\gamma`
   wins if it beats stage 1.

The controller parameters other than gains and :math:`P` (:math:`\\alpha, \\tau,
\\Delta, \\psi_1, \\psi_2, \\tau_s`) are kept from a base preset. The result is
verified by :func:`petic_env.theory.analyse` on the rounded parameters that
are written to the scenario file.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import differential_evolution

from petic_env.errors import ConfigError
from petic_env.scenario import ControllerConfig, Scenario
from petic_env.theory import (
    SystemMatrices,
    TheoryReport,
    _energy_weights,
    analyse,
    certified_rate,
    delayed_certified_rate,
    delayed_jump_gain_uniform,
    drift_rate,
    jump_gain_uniform,
    jump_matrix,
    power_for_theorem2,
    system_matrices,
)

__all__ = ["SynthesisResult", "optimize_weight", "synthesize"]

CASES = ("petic", "petic-delay")


@dataclass
class SynthesisResult:
    """Outcome of :func:`synthesize`.

    Attributes
    ----------
    controller
        The certified :class:`ControllerConfig` (``None`` if no certificate exists).
    report
        :func:`~petic_env.theory.analyse` of ``controller`` (or of the best candidate).
    rate
        Best certified rate :math:`\\bar\\gamma` (or :math:`\\bar\\gamma'`) found; :math:`\\le 0` means none.
    stages
        Rate after each stage, for the log.
    explanation
        Why no certificate was found (which condition, by how much), else ``""``.
    """

    case: str
    controller: ControllerConfig | None
    candidate: ControllerConfig
    report: TheoryReport
    rate: float
    stages: dict[str, float] = field(default_factory=dict)
    explanation: str = ""

    @property
    def success(self) -> bool:
        return self.controller is not None

    def to_dict(self) -> dict[str, Any]:
        return {"case": self.case, "success": self.success, "rate": self.rate, "stages": self.stages,
                "explanation": self.explanation, "controller": self.candidate.to_dict(),
                "report": self.report.to_dict()}


def _rate(mats: SystemMatrices, case: str, gains: np.ndarray, P: np.ndarray, c: ControllerConfig,
          beta: float, powers: np.ndarray, times: np.ndarray) -> float:
    """Certified rate with the jump bound taken uniformly over ``times`` (time-varying weights)."""
    lam = drift_rate(mats, P, "range")
    if case == "petic":
        lam1 = jump_gain_uniform(mats, gains, c.alpha, c.energy_offset, powers, P, times, "range")
        return certified_rate(lam, lam1, c.alpha, c.energy_offset, c.trigger_threshold, c.sampling_period)
    lam1 = delayed_jump_gain_uniform(mats, gains, c.alpha, c.energy_offset, beta, powers, P, times, "range")
    return delayed_certified_rate(lam, lam1, c.alpha, beta, c.trigger_threshold, c.sampling_period)


def _jump_factors(mats: SystemMatrices, case: str, gains: np.ndarray, c: ControllerConfig, beta: float,
                  powers: np.ndarray, times: np.ndarray) -> list[np.ndarray]:
    """Matrices :math:`X(t)` with :math:`\\lambda_1 = \\max_t \\lambda_{\\max}(X^TPXP^{-1})` (scaled as in theory)."""
    J = jump_matrix(mats, gains)
    out = []
    for t in times:
        w = np.repeat(_energy_weights(c.alpha, c.energy_offset, powers, t), mats.m)
        if case == "petic":
            out.append(math.exp(c.alpha * c.energy_offset) * (np.eye(mats.size) + w[:, None] * J))
        else:
            out.append(math.exp(c.alpha * beta * t) * (w[:, None] * J))
    return out


def _diag_P(mats: SystemMatrices, logp: np.ndarray) -> np.ndarray:
    return np.kron(np.diag(np.exp(logp)), np.eye(mats.m))


def _gains_from(u: np.ndarray, case: str, gain_max: float, gain_floor: float) -> np.ndarray:
    if case == "petic":
        return -(gain_floor + np.abs(u) * (gain_max - gain_floor))       # k_i < 0 (eq. (00))
    return np.sign(u) * (gain_floor + np.abs(u) * (gain_max - gain_floor))  # sign free (eq. (000))


def optimize_weight(mats: SystemMatrices, case: str, gains: np.ndarray, c: ControllerConfig, beta: float,
                    mu_grid: np.ndarray, powers: np.ndarray, times: np.ndarray,
                    tol: float = 1e-3, log: Callable[[str], None] | None = None) -> tuple[np.ndarray | None, float]:
    """Stage 2: the full :math:`P` maximizing the certified rate for fixed gains (cvxpy LMIs, module docstring).

    ``log`` receives one line per grid point of :math:`\\mu` (progress).

    Returns
    -------
    P, rate
        The best :math:`P` found (``None`` if no grid point is feasible) and its
        certified rate recomputed by :mod:`petic_env.theory`.
    """
    import cvxpy as cp

    U = mats.U
    n = U.shape[1]
    A_V, G_V, L_V = U.T @ mats.A @ U, U.T @ mats.G @ U, mats.LfTheta @ U
    X_Vs = [U.T @ X @ U for X in _jump_factors(mats, case, gains, c, beta, powers, times)]
    S = cp.Variable((n, n), symmetric=True)
    mu = cp.Parameter(nonneg=True)
    nu = cp.Parameter(nonneg=True)
    drift = S @ A_V + A_V.T @ S + G_V.T @ S @ G_V + L_V.T @ L_V - mu * S
    big = cp.bmat([[drift, S], [S, -np.eye(n)]])
    eps = 1e-6
    cons = [0.5 * (big + big.T) << -eps * np.eye(2 * n), S >> 1e-4 * np.eye(n)]
    for X_V in X_Vs:
        jump = X_V.T @ S @ X_V - nu * S
        cons.append(0.5 * (jump + jump.T) << 0)
    prob = cp.Problem(cp.Minimize(0), cons)

    def feasible(m_: float, v_: float) -> np.ndarray | None:
        mu.value, nu.value = m_, v_
        for solver in (cp.CLARABEL, cp.SCS):
            try:
                with warnings.catch_warnings():
                    warnings.filterwarnings("ignore", message="Solution may be inaccurate")
                    prob.solve(solver=solver)
            except BaseException as exc:  # solver failure (Clarabel can raise a Rust panic)
                if isinstance(exc, KeyboardInterrupt | SystemExit):
                    raise
                continue
            if prob.status in ("optimal", "optimal_inaccurate") and S.value is not None:
                return S.value
            if prob.status in ("infeasible", "infeasible_inaccurate"):
                return None
        return None

    best_P, best_rate = None, -math.inf
    rho = max(float(max(abs(np.linalg.eigvals(X_V)))) for X_V in X_Vs)
    for k_mu, m_ in enumerate(mu_grid, 1):
        if log is not None:
            log(f"cvxpy LMI stage: mu {k_mu}/{len(mu_grid)} = {m_:.4g} (best rate so far {best_rate:.5g})")
        lo, hi = max(rho ** 2, 1e-8), None
        v_try = max(1.0, 4 * rho ** 2)
        for _ in range(30):  # find a feasible upper end
            if feasible(m_, v_try) is not None:
                hi = v_try
                break
            v_try *= 4
        if hi is None:
            continue
        S_best = feasible(m_, hi)
        while math.log(hi / lo) > tol:
            mid = math.sqrt(lo * hi)
            Sv = feasible(m_, mid)
            if Sv is None:
                lo = mid
            else:
                hi, S_best = mid, Sv
        if S_best is None:
            continue
        S_best = 0.5 * (S_best + S_best.T)
        s0 = float(np.trace(S_best) / n)
        P = U @ S_best @ U.T + s0 * (np.eye(mats.size) - U @ U.T)
        r = _rate(mats, case, gains, P, c, beta, powers, times)
        if r > best_rate:
            best_P, best_rate = P, r
    return best_P, best_rate


def _round_controller(c: ControllerConfig, gains: np.ndarray, P: np.ndarray, gamma: float,
                      name: str) -> ControllerConfig:
    g = np.array([float(f"{k:.6g}") for k in gains])
    if np.allclose(P, P[0, 0] * np.eye(P.shape[0])):
        Pw: Any = float(f"{P[0, 0]:.6g}")
    else:
        Pr = np.round(0.5 * (P + P.T), 8)
        Pw = 0.5 * (Pr + Pr.T)
    return c.replace(gains=g, trigger_weight=Pw, decay_rate=float(f"{gamma:.4g}"), name=name)


def synthesize(scenario: Scenario, case: str = "petic", *, base: ControllerConfig | str | None = None,
               gain_max: float = 5.0, gain_floor: float | None = None, seed: int = 0, maxiter: int = 150,
               use_sdp: bool = True, beta: str = "min", rate_fraction: float = 0.98,
               horizon: float | None = None, n_times: int = 9, name: str | None = None,
               log: Callable[[str], None] | None = None, log_every: float = 5.0) -> SynthesisResult:
    """Search gains :math:`k_i` and :math:`P` satisfying Theorem 1 (``petic``) or 2 (``petic-delay``).

    Parameters
    ----------
    scenario
        The system.
    case
        ``petic`` (Assumption 6, maximize :math:`\\bar\\gamma` of Remark 9) or
        ``petic-delay`` (Assumption 9, maximize :math:`\\bar\\gamma'` of Remark 13).
    base
        Preset (or :class:`ControllerConfig`) supplying :math:`\\alpha, \\tau, \\Delta,
        \\psi_1, \\psi_2, \\tau_s` and the impulse form; default: the preset named ``case``.
    gain_max, gain_floor
        Search box :math:`\\mathrm{floor} \\le |k_i| \\le \\mathrm{max}`. For Theorem 2 the
        rate is unbounded as :math:`\\tilde k \\to 0` (the reset (15) with zero gain sets
        :math:`y(t_s) = 0`), so the floor (default 0.1) keeps the law an impulse
        controller; for Theorem 1 the default floor is 0.001.
    seed, maxiter
        Of :func:`scipy.optimize.differential_evolution`.
    use_sdp
        Run stage 2 (cvxpy).
    beta
        ``min`` or ``max`` (:func:`petic_env.theory.power_for_theorem2`).
    horizon, n_times
        The certificate covers :math:`[0, T]` (default the scenario's horizon): the jump
        bound is taken uniformly over ``n_times`` instants during the search and
        over every sampling instant in the final check (the energy weights
        :math:`e^{-\\alpha\\tau_i(t)}` change the jump; see
        :func:`petic_env.theory.jump_gain_uniform`).
    rate_fraction
        The preset's :math:`\\gamma` is this fraction of the certified rate (so it lies in :math:`(0, \\bar\\gamma]`
        after rounding).
    log, log_every
        Progress: ``log(line)`` after a differential-evolution generation when
        ``log_every`` seconds have passed since the last line (and at the end),
        and once per :math:`\\mu` of the LMI stage. ``petic synthesize`` prints
        them on stderr.
    """
    if case not in CASES:
        raise ConfigError("case", f"expected one of {CASES}, got {case!r}")
    if not (gain_max > 0):
        raise ConfigError("gain_max", f"expected a positive bound, got {gain_max}")
    floor = (1e-3 if case == "petic" else 0.1) if gain_floor is None else float(gain_floor)
    if not (0 <= floor < gain_max):
        raise ConfigError("gain_floor", f"expected 0 <= floor < gain_max = {gain_max}, got {floor}")
    if base is None:
        base = case
    c = scenario.controller(base) if isinstance(base, str) else base
    if case == "petic" and (c.actuation_delay > 0 or c.impulse_form != "additive"):
        raise ConfigError("base", "Theorem 1 needs an additive impulse without actuation delay (eq. (06))")
    if case == "petic-delay" and c.impulse_form != "reset":
        raise ConfigError("base", "Theorem 2 covers the reset form (15); the base preset has impulse_form "
                          f"{c.impulse_form!r}")
    mats = system_matrices(scenario)
    N = mats.N
    b = power_for_theorem2(scenario, beta) if case == "petic-delay" else 0.0
    T = scenario.horizon if horizon is None else float(horizon)
    if not (T > 0):
        raise ConfigError("horizon", f"expected T > 0, got {horizon}")
    powers = np.array([f.power for f in scenario.followers])
    times = np.linspace(0.0, T, max(2, int(n_times)))

    def objective(x: np.ndarray) -> float:
        g = _gains_from(x[:N], case, gain_max, floor)
        r = _rate(mats, case, g, _diag_P(mats, x[N:]), c, b, powers, times)
        return -r if math.isfinite(r) else 1e6

    bounds = [(-1.0, 1.0) if case == "petic-delay" else (0.0, 1.0)] * N + [(-6.0, 3.0)] * N
    clock = {"t0": time.perf_counter(), "last": time.perf_counter(), "gen": 0}

    def progress(intermediate_result: Any) -> None:
        clock["gen"] += 1
        now = time.perf_counter()
        if log is not None and (now - clock["last"] >= log_every or clock["gen"] == maxiter):
            clock["last"] = now
            log(f"differential evolution: generation {clock['gen']}/{maxiter}, best certified rate "
                f"{-float(intermediate_result.fun):.5g} ({now - clock['t0']:.0f} s)")

    if log is not None:
        log(f"differential evolution over {2 * N} parameters, at most {maxiter} generations (seed {seed})")
    de = differential_evolution(objective, bounds, seed=seed, maxiter=maxiter, tol=1e-8, polish=True,
                                callback=progress)
    if log is not None:
        log(f"differential evolution done: rate {-float(de.fun):.5g} after {clock['gen']} generations "
            f"({time.perf_counter() - clock['t0']:.0f} s)")
    gains = _gains_from(de.x[:N], case, gain_max, floor)
    P = _diag_P(mats, de.x[N:])
    rate = -float(de.fun)
    stages = {"differential_evolution (diagonal P)": rate}
    if use_sdp:
        lam_d = drift_rate(mats, P, "range")
        mu_grid = lam_d * np.array([0.9, 1.0, 1.1])
        P2, r2 = optimize_weight(mats, case, gains, c, b, mu_grid, powers, times, log=log)
        stages["cvxpy LMI (full P, same gains)"] = r2
        if P2 is not None and r2 > rate:
            P, rate = P2, r2
    label = name or ("certified" if case == "petic" else "certified-delay")
    cand = _round_controller(c, gains, P, c.decay_rate, label)
    report = analyse(scenario, cand, case=case, subspace="range", beta=beta, horizon=T)
    key = "gamma_bar" if case == "petic" else "gamma_bar_prime"
    final = min(report.quantities[key], report.quantities[f"{key} uniform on [0,T]"])
    if final > 0:  # gamma in (0, gamma_bar], on the rounded parameters
        cand = cand.replace(decay_rate=float(f"{rate_fraction * final:.3g}"))
        report = analyse(scenario, cand, case=case, subspace="range", beta=beta, horizon=T)
    stages["after rounding"] = final
    explanation = ""
    if not report.certified:
        key = "Assumption 6" if case == "petic" else "Assumption 9"
        failed = [k for k, v in report.assumptions.items() if not v and k != "Assumption 2"]
        q = report.quantities
        if case == "petic":
            explanation = (f"no certificate: the best rate found is gamma_bar = {final:.4g} <= 0; {key} "
                           f"2 alpha tau - ln psi2 - ln lambda_1 - lambda Delta = {final * c.sampling_period:.4g} "
                           f"with lambda = {q['lambda']:.4g}, lambda_1 = {q['lambda_1']:.4g}, 2 alpha tau = "
                           f"{q['2 alpha tau']:.4g}. Failed: {failed}")
        else:
            explanation = (f"no certificate: gamma_bar' = {final:.4g}; {key} margin "
                           f"{q['margin of Assumption 9']:.4g} with lambda = {q['lambda']:.4g}, "
                           f"lambda~_1 = {q['lambda_1_tilde']:.4g}, 2 alpha beta = {q['2 alpha beta']:.4g}. "
                           f"Failed: {failed}")
    return SynthesisResult(case=case, controller=cand if report.certified else None, candidate=cand,
                           report=report, rate=final, stages=stages, explanation=explanation)


def write_preset(scenario: Scenario, controller: ControllerConfig, path: str) -> Scenario:
    """Write ``scenario`` with ``controller`` added (or replaced) as a preset to ``path`` (.yaml/.json)."""
    ctrls = dict(scenario.controllers)
    ctrls[controller.name] = controller
    new = scenario.replace(controllers=ctrls)
    new.save(path)
    return new
