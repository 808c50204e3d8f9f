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

Both stages cost :math:`O((mN)^3)` per evaluation and the search has :math:`2N` parameters, so
:func:`synthesize` is for a handful of followers (minutes at :math:`N = 8`). :func:`synthesize_uniform` is
the structured alternative for fleets (:mod:`petic_env.scenarios.fleet`): one gain :math:`k` for every
follower and :math:`P = pI_{mN}`. Then the drift rate of Assumption 6 is a maximum over agents,

.. math:: \\lambda(p) = p + \\max_i \\lambda_{\\max}\\big(U_i^T(A_i + A_i^T + G_i^TG_i + p^{-1}(L_{f}\\Theta)_i^T(L_f\\Theta)_i)U_i\\big),

convex in :math:`p` (a one-dimensional search), and the jump does not depend on :math:`p`: on
:math:`\\mathcal V` it is :math:`I + kW(t)(\\mathcal L + B)_V`, block diagonal over the virtual coordinates.
For an undirected graph :math:`(\\mathcal L + B)_V` is symmetric with spectrum in
:math:`[\\mu_{\\min}, \\mu_{\\max}]`, and with the energy weights in :math:`[w_-, w_+]` the gain
:math:`k_0 = -2/(w_-\\mu_{\\min} + w_+\\mu_{\\max})` makes every jump contract by
:math:`(\\kappa - 1)/(\\kappa + 1)`, :math:`\\kappa = w_+\\mu_{\\max}/(w_-\\mu_{\\min})`; a bounded scalar
search around :math:`k_0` on the exact jump norm refines it. Assumption 6 then reads
:math:`2\\ln\\frac{1}{\\rho} > \\ln\\psi_2 + \\lambda\\Delta` with :math:`\\rho^2 = \\lambda_1 e^{-2\\alpha\\tau}`: it holds
while the graph is well conditioned enough for the drift over one period.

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
from scipy.optimize import differential_evolution, minimize_scalar

from petic_env.errors import ConfigError
from petic_env.scenario import ControllerConfig, Scenario
from petic_env.theory import (
    SystemMatrices,
    TheoryReport,
    _energy_weights,
    _RangeJump,
    analyse,
    certified_rate,
    delayed_certified_rate,
    delayed_jump_gain_uniform,
    drift_rate,
    jump_gain_uniform,
    jump_matrix,
    log_jump_gain_uniform,
    power_for_theorem2,
    range_basis,
    sampling_instants,
    system_matrices,
)

__all__ = ["SynthesisResult", "optimize_weight", "synthesize", "synthesize_uniform", "uniform_weight"]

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


def uniform_weight(mats: SystemMatrices, scenario: Scenario) -> tuple[float, float]:
    """The :math:`p` of :math:`P = pI_{mN}` minimizing the drift rate :math:`\\lambda` of Assumption 6 (eq. (10)).

    .. math:: \\lambda(p) = \\max\\Big\\{0,\\ p + \\max_i \\lambda_{\\max}\\big(U_i^T(A_i + A_i^T + G_i^TG_i
              + p^{-1}\\ell_i^2\\Theta_i^T\\Theta_i)U_i\\big)\\Big\\}, \\qquad \\ell_i = L_{f_i}\\|\\Phi_i\\|

    (:func:`petic_env.theory.drift_matrix` with :math:`P = pI`, per agent since every term is block
    diagonal), minimized over :math:`\\ln p \\in [-12, 12]`; convex in :math:`p`.

    Returns
    -------
    p, lam
        The weight and :math:`\\lambda(p)`.
    """
    groups: dict[int, tuple[list[np.ndarray], list[np.ndarray]]] = {}
    for f in scenario.followers:
        U = range_basis([f.Phi])
        A = f.Phi @ f.C @ f.Theta
        G = f.Phi @ f.D @ f.Theta
        ell = f.nonlinearity.lipschitz * float(np.linalg.norm(f.Phi, 2))
        M = U.T @ (A + A.T + G.T @ G) @ U
        Nl = ell ** 2 * (U.T @ f.Theta.T @ f.Theta @ U)
        ms, ns = groups.setdefault(U.shape[1], ([], []))
        ms.append(0.5 * (M + M.T))
        ns.append(0.5 * (Nl + Nl.T))
    stacks = [(np.array(ms), np.array(ns)) for ms, ns in groups.values()]

    def lam(logp: float) -> float:
        p = math.exp(logp)
        return p + max(float(np.linalg.eigvalsh(M + Nl / p)[..., -1].max()) for M, Nl in stacks)

    res = minimize_scalar(lam, bounds=(-12.0, 12.0), method="bounded", options={"xatol": 1e-7})
    p = float(f"{math.exp(float(res.x)):.6g}")
    return p, max(0.0, drift_rate(mats, p, "range"))


def synthesize_uniform(scenario: Scenario, case: str = "petic", *, base: ControllerConfig | str = "bench",
                       horizon: float | None = None, n_times: int = 9, rate_fraction: float = 0.98,
                       name: str = "certified", verify: bool = True) -> SynthesisResult:
    """Theorem 1 with one gain :math:`k < 0` for every follower and :math:`P = pI_{mN}` (module docstring).

    The structured counterpart of :func:`synthesize` for fleets: :math:`p` from :func:`uniform_weight`,
    :math:`k` by a bounded scalar search for the smallest jump bound :math:`\\lambda_1` of Assumption 6
    taken uniformly over ``n_times`` instants of :math:`[0, T]` (the energy weights
    :math:`e^{-\\alpha\\tau_i(t)}`), started at the spectral gain :math:`k_0`. The certified rate is then
    recomputed over every sampling instant (:func:`petic_env.theory.jump_gain_uniform`) and, with
    ``verify``, the rounded preset is checked by :func:`petic_env.theory.analyse`.

    .. math:: \\bar\\gamma = (2\\alpha\\tau - \\ln\\psi_2 - \\ln\\lambda_1 - \\lambda\\Delta)/\\Delta
              \\quad \\text{(Remark 9)}, \\qquad \\gamma = \\text{rate\\_fraction}\\cdot\\bar\\gamma

    Parameters
    ----------
    scenario
        The system; an undirected graph gives the spectral start (any graph is searched).
    case
        ``petic`` only (Theorem 1); Theorem 2 needs :func:`synthesize`.
    base
        Preset supplying :math:`\\alpha, \\tau, \\Delta, \\psi_1, \\psi_2` (additive impulse, no delay).
    horizon, n_times
        The certificate covers :math:`[0, T]` (default the scenario's horizon); ``n_times`` instants in the search.
    rate_fraction
        :math:`\\gamma / \\bar\\gamma` of the preset, in :math:`(0, 1]`.
    name
        Preset name of the result.
    verify
        Run :func:`petic_env.theory.analyse` on the result (the report); without it the report holds
        only the quantities computed here.
    """
    if case != "petic":
        raise ConfigError("case", f"synthesize_uniform covers Theorem 1 ('petic') only, got {case!r}; "
                          "use synthesize() for 'petic-delay'")
    if not (0 < rate_fraction <= 1):
        raise ConfigError("rate_fraction", f"expected a fraction in (0, 1], got {rate_fraction}")
    c = scenario.controller(base) if isinstance(base, str) else base
    if c.actuation_delay > 0 or c.impulse_form != "additive":
        raise ConfigError("base", "Theorem 1 needs an additive impulse without actuation delay (eq. (06))")
    T = scenario.horizon if horizon is None else float(horizon)
    if not (T > 0):
        raise ConfigError("horizon", f"expected T > 0, got {horizon}")
    mats = system_matrices(scenario)
    N = mats.N
    powers = np.array([f.power for f in scenario.followers])
    a, tau, psi2, Dl = c.alpha, c.energy_offset, c.trigger_threshold, c.sampling_period
    p, lam = uniform_weight(mats, scenario)
    op = _RangeJump(mats, jump_matrix(mats, np.ones(N)), p * np.eye(mats.size))
    search_times = np.linspace(0.0, T, max(2, int(n_times)))
    W = _energy_weights(a, tau, powers, search_times[:, None])  # (T, N)
    spec = np.concatenate([np.linalg.eigvals(Jb).real for _, Jb, _ in op.sub])
    mu_lo, mu_hi = float(spec.min()), float(spec.max())
    w_lo, w_hi = float(W.min()), float(W.max())
    stages: dict[str, float] = {"drift rate lambda (P = pI)": lam, "p": p, "mu_min": mu_lo, "mu_max": mu_hi}

    def log_rho2(k: float) -> float:  # ln max_t lambda_max((I + k W(t) J1)^T (I + k W(t) J1)) on V
        return math.log(float(np.max(op.many(k * W, 1.0))))

    if mu_lo > 0:
        k0 = -2.0 / (w_lo * mu_lo + w_hi * mu_hi)
        res = minimize_scalar(lambda x: log_rho2(-x), bounds=(0.25 * -k0, 2.0 * -k0), method="bounded",
                              options={"xatol": 1e-6 * -k0})
        k = float(f"{-float(res.x):.6g}")
        if log_rho2(k0) < log_rho2(k):
            k = float(f"{k0:.6g}")
    else:
        k = -1.0 / max(mu_hi, 1e-12)
    gains = np.full(N, k)
    times = sampling_instants(Dl, T)
    rate0 = certified_rate(lam, math.exp(2 * a * tau) * op(np.full(N, k * math.exp(-a * tau)), 1.0),
                           a, tau, psi2, Dl)  # at t = 0 (jump_gain)
    log_lam1 = log_jump_gain_uniform(mats, gains, a, tau, powers, p, times, "range")
    rate_u = (2 * a * tau - math.log(psi2) - log_lam1 - lam * Dl) / Dl
    final = min(rate0, rate_u)
    stages.update({"k": k, "gamma_bar": rate0, "gamma_bar uniform on [0,T]": rate_u,
                   "ln rho^2 (uniform)": log_lam1 - 2 * a * tau})
    gamma = float(f"{rate_fraction * final:.3g}") if final > 0 else c.decay_rate
    if final > 0 and gamma > final:  # rounding up past the certified rate
        gamma = float(f"{0.99 * rate_fraction * final:.3g}")
    cand = c.replace(gains=gains, trigger_weight=p, decay_rate=gamma, name=name)
    if verify:
        report = analyse(scenario, cand, case="petic", subspace="range", horizon=T)
        ok = report.certified
    else:
        report = TheoryReport(case="petic", subspace="range", H="L+B",
                              quantities={"lambda": lam, "gamma_bar": rate0, "gamma_bar uniform on [0,T]": rate_u,
                                          "gamma": gamma, "T": T})
        ok = final > 0 and 0 < gamma <= final and scenario.energy_model == "linear"
    explanation = ""
    if not ok and final > 0:
        failed = [k_ for k_, v in report.assumptions.items() if not v and k_ != "Assumption 2"]
        explanation = (f"no certificate: Assumption 6 holds with the uniform gain (gamma_bar = {final:.4g}) but "
                       f"analyse reports other failed conditions: {failed}")
    elif not ok:
        kappa = (w_hi * mu_hi) / (w_lo * mu_lo) if mu_lo > 0 else math.inf
        explanation = (f"no certificate with a uniform gain and P = pI: Theorem 1 (Assumption 6) needs "
                       f"2 ln(1/rho) > ln psi2 + lambda Delta, i.e. {-(log_lam1 - 2 * a * tau):.4g} > "
                       f"{math.log(psi2):.4g} + {lam:.4g} * {Dl:g} = {math.log(psi2) + lam * Dl:.4g}; the jump "
                       f"contraction rho is limited by the conditioning of L + B on range(Phi) with the energy "
                       f"weights on [0, {T:g}] s (kappa = w+ mu_max / (w- mu_min) = {kappa:.4g}, spectral estimate "
                       f"rho ~ (kappa - 1)/(kappa + 1) = {(kappa - 1) / (kappa + 1):.4g}); best rate "
                       f"gamma_bar = {final:.4g}")
        if mu_lo <= 0:
            explanation += "; L + B restricted to range(Phi) is not positive (the leader does not reach every follower)"
    return SynthesisResult(case="petic", controller=cand if ok else None, candidate=cand, report=report,
                           rate=final, stages=stages, explanation=explanation)


def write_preset(scenario: Scenario, controller: ControllerConfig, path: str) -> Scenario:
    """Write ``scenario`` with ``controller`` added (or replaced) as a preset to ``path`` (.yaml/.json)."""
    ctrls = dict(scenario.controllers)
    ctrls[controller.name] = controller
    new = scenario.replace(controllers=ctrls)
    new.save(path)
    return new
