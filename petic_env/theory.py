"""Quantities of Assumptions 5-9, Theorems 1-2 and Remarks 9 and 13 of the paper.

Every function takes the scenario (and controller parameters) and returns the
number the paper defines, citing the formula it implements. Notation follows
the paper on the agent-major virtual state :math:`y = [y_1; \\dots; y_N]`:

* :math:`\\Phi = \\mathrm{diag}\\{\\Phi_i\\}`, :math:`\\Theta = \\mathrm{diag}\\{\\Theta_i\\}`,
  :math:`C = \\mathrm{diag}\\{C_i\\}`, :math:`D = \\mathrm{diag}\\{D_i\\}` (eq. (06));
* the jump matrix :math:`J(k) = \\Phi (\\mathrm{diag}\\{k_i\\} \\otimes_{n_i} I) \\Theta ((\\mathcal L + B) \\otimes I_m)`,
  the canonical matrix form of :math:`K\\tilde H\\Phi\\Theta` (``docs/conventions.md`` #2-#3,
  :func:`petic_env.impulse.impulse_matrix` with unit energy weights);
* :math:`\\lambda` (Assumption 6), :math:`\\lambda_1` (Assumption 6),
  :math:`\\tilde\\lambda_1` (Assumption 9), :math:`\\bar\\gamma` (Remark 9),
  :math:`\\bar\\gamma'` (Remark 13), :math:`M` (proof of Theorem 1).

Two readings of the maximal eigenvalues are offered (``subspace``):

* ``"full"``: :math:`\\lambda_{\\max}(\\cdot\\, P^{-1})` over all of :math:`\\mathbb{R}^{mN}`,
  the paper's literal formula;
* ``"range"``: the same Rayleigh quotient restricted to :math:`\\mathcal V = \\mathrm{range}(\\Phi)`,
  where :math:`y = \\Phi z` always lies. It is what the proofs use (every
  inequality is applied to :math:`y(t) \\in \\mathcal V`), it is never larger,
  and for heterogeneous dimensions it is the only reading under which
  Assumption 6 can hold: on a direction :math:`e \\perp \\mathcal V` killed by
  :math:`J` (a UGV's altitude) :math:`(e^{\\alpha\\tau}I + J)e = e^{\\alpha\\tau}e`, so the
  full :math:`\\lambda_1 \\ge e^{2\\alpha\\tau}` and Assumption 6 fails for every
  gain and every :math:`P` (see :func:`full_space_obstruction`).

Nonlinearity (Assumption 3): :math:`f_i := f_{xi}` (``docs/conventions.md`` #6)
with the Lipschitz constant :math:`L_{f_i}` of :mod:`petic_env.nonlinearity`.
The paper writes :math:`L_f = \\mathrm{diag}\\{L_{f_i} I_m\\}`, which does not fit
:math:`L_f\\Theta`; we use :math:`L_f = \\mathrm{diag}\\{L_{f_i}\\|\\Phi_i\\| I_{n_i}\\}`, which
is what :math:`2y^TP\\Phi f \\le y^TP^TPy + |\\Phi f|^2 \\le y^TP^TPy + |L_f\\Theta y|^2`
needs and equals the paper's when :math:`\\|\\Phi_i\\| = 1` (the example).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from petic_env.blocks import block_diag, connected_components
from petic_env.errors import ConfigError
from petic_env.scenario import ControllerConfig, Scenario
from petic_env.topology import consensus_matrix, paper_H

__all__ = [
    "SUBSPACES",
    "SystemMatrices",
    "TheoryReport",
    "analyse",
    "applicability_warnings",
    "bound_constant",
    "certified_rate",
    "delayed_certified_rate",
    "default_preset",
    "delayed_jump_gain",
    "log_delayed_jump_gain_uniform",
    "log_jump_gain_uniform",
    "theorem_case",
    "drift_matrix",
    "drift_rate",
    "full_space_obstruction",
    "delayed_jump_gain_uniform",
    "jump_gain",
    "jump_gain_uniform",
    "jump_matrix",
    "max_generalized_eig",
    "mean_square_bound",
    "power_for_theorem2",
    "range_basis",
    "sampling_instants",
    "system_matrices",
    "unreachable_followers",
    "MAX_UNIFORM_INSTANTS",
]

SUBSPACES = ("range", "full")
H_READINGS = ("L+B", "-L+B")


# ---------------------------------------------------------------------- matrices
@dataclass(frozen=True, eq=False)
class SystemMatrices:
    """Stacked matrices of eq. (06) on the agent-major virtual state.

    Attributes
    ----------
    Phi, Theta
        :math:`\\Phi` ``(mN, sum n_i)``, :math:`\\Theta` ``(sum n_i, mN)``.
    A, G
        :math:`\\Phi C\\Theta` and :math:`\\Phi D\\Theta`, ``(mN, mN)``.
    LfTheta
        :math:`L_f\\Theta` ``(sum n_i, mN)`` with :math:`L_f = \\mathrm{diag}\\{L_{f_i}\\|\\Phi_i\\|I_{n_i}\\}`.
    U
        Orthonormal basis of :math:`\\mathcal V = \\mathrm{range}(\\Phi)`, ``(mN, sum n_i)``.
    lipschitz
        :math:`L_{f_i}` per follower.
    """

    Phi: np.ndarray
    Theta: np.ndarray
    A: np.ndarray
    G: np.ndarray
    LfTheta: np.ndarray
    U: np.ndarray
    lipschitz: np.ndarray
    dims: tuple[int, ...]
    m: int
    N: int
    adjacency: np.ndarray
    pinning: np.ndarray

    @property
    def size(self) -> int:
        """:math:`mN`."""
        return self.m * self.N


def system_matrices(scenario: Scenario) -> SystemMatrices:
    """Assemble :math:`\\Phi, \\Theta, \\Phi C\\Theta, \\Phi D\\Theta, L_f\\Theta` (eqs. (05)-(06), Assumption 3)."""
    F = scenario.followers
    Phi = block_diag(*[f.Phi for f in F])
    Theta = block_diag(*[f.Theta for f in F])
    C = block_diag(*[f.C for f in F])
    D = block_diag(*[f.D for f in F])
    Lf = np.array([f.nonlinearity.lipschitz for f in F])
    phi_norm = np.array([np.linalg.norm(f.Phi, 2) for f in F])
    dims = tuple(f.dim for f in F)
    LfTheta = np.diag(np.repeat(Lf * phi_norm, dims)) @ Theta
    U = range_basis([f.Phi for f in F])
    return SystemMatrices(Phi=Phi, Theta=Theta, A=Phi @ C @ Theta, G=Phi @ D @ Theta, LfTheta=LfTheta,
                          U=U, lipschitz=Lf, dims=dims, m=scenario.virtual_dim, N=scenario.num_followers,
                          adjacency=np.array(scenario.adjacency), pinning=np.array(scenario.pinning))


def range_basis(Phis: list[np.ndarray]) -> np.ndarray:
    """Orthonormal basis of :math:`\\mathcal V = \\mathrm{range}(\\Phi)`, agent by agent.

    .. math:: U = \\mathrm{diag}\\{U_i\\},\\qquad U_i = \\Phi_i \\text{ if } \\Phi_i^T\\Phi_i = I_{n_i},
              \\text{ else an orthonormal basis of } \\mathrm{range}(\\Phi_i)

    :math:`\\mathcal V = \\bigoplus_i \\mathrm{range}(\\Phi_i)` (eq. (05)), so a per-agent basis spans it; keeping
    the agents apart (and the selection matrices of the example as they are) makes
    :math:`U^T W U = \\mathrm{diag}\\{w_i I_{n_i}\\}` for the energy weights :math:`W` and keeps
    the sparsity of :math:`\\mathcal L + B` visible on :math:`\\mathcal V` (:func:`_range_blocks`). Every quantity
    of this module is a Rayleigh quotient on :math:`\\mathcal V`, independent of the basis.
    """
    blocks = []
    for Ph in Phis:
        Ph = np.asarray(Ph, dtype=np.float64)
        if np.allclose(Ph.T @ Ph, np.eye(Ph.shape[1]), rtol=0.0, atol=1e-13):
            blocks.append(Ph)
        else:
            from scipy.linalg import orth

            blocks.append(orth(Ph))
    return block_diag(*blocks)


def _range_blocks(*mats_V: np.ndarray) -> list[np.ndarray]:
    """Index sets of the connected components of the joint sparsity pattern of ``mats_V`` (square, same size).

    A generalized eigenproblem whose matrices are block diagonal after one permutation splits into the
    blocks; on :math:`\\mathcal V` the jump of a uniform-gain law with :math:`P = pI` splits into one block per
    virtual coordinate (the agents that have it), which is what makes large fleets cheap to check.
    """
    n = mats_V[0].shape[0]
    pattern = np.eye(n, dtype=bool)
    for M in mats_V:
        pattern |= np.abs(M) > 0
    n_comp, labels = connected_components(pattern)
    return [np.flatnonzero(labels == c) for c in range(n_comp)]


class _RangeJump:
    """:math:`\\lambda_{\\max}(X^TPXP^{-1})` on :math:`\\mathcal V` for :math:`X = cI + W J`, many weights :math:`W`.

    Since :math:`\\mathrm{range}(J) \\subseteq \\mathrm{range}(\\Phi)` and :math:`W` (agent-wise scalars) maps
    :math:`\\mathcal V` into itself, :math:`XU = UX_V` with :math:`X_V = cI + \\mathrm{diag}\\{w_iI_{n_i}\\}U^TJU`, so

    .. math:: \\max_{y\\in\\mathcal V}\\frac{y^TX^TPXy}{y^TPy} = \\lambda_{\\max}(X_V^TP_VX_V,\\ P_V),\\quad P_V = U^TPU,

    solved block by block (:func:`_range_blocks`). Same value as
    ``max_generalized_eig(X.T @ P @ X, P, U)``, at a fraction of the cost for large :math:`N`.
    """

    def __init__(self, mats: SystemMatrices, J: np.ndarray, P: np.ndarray) -> None:
        U = mats.U
        self.dims = np.asarray(mats.dims)
        self.Jv = U.T @ J @ U
        Pv = U.T @ P @ U
        self.Pv = 0.5 * (Pv + Pv.T)
        self.blocks = _range_blocks(self.Jv, self.Pv)
        self.sub = []
        owner = np.repeat(np.arange(len(self.dims)), self.dims)  # the agent of each coordinate of V
        seen: set[tuple[bytes, bytes, bytes]] = set()
        for b in self.blocks:  # identical blocks on the same agents (a position and its velocity) solved once
            Jb, Pb = self.Jv[np.ix_(b, b)], self.Pv[np.ix_(b, b)]
            key = (owner[b].tobytes(), Jb.tobytes(), Pb.tobytes())
            if key not in seen:
                seen.add(key)
                self.sub.append((b, Jb, Pb))
        self.scalar_P = [float(Pb[0, 0]) if np.array_equal(Pb, Pb[0, 0] * np.eye(len(b))) else None
                         for b, _, Pb in self.sub]

    def __call__(self, weights: np.ndarray, c: float) -> float:
        """The largest eigenvalue for per-agent weights ``weights`` (``(N,)``) and identity coefficient ``c``."""
        return float(self.many(np.asarray(weights, dtype=np.float64)[None], c)[0])

    def many(self, weights: np.ndarray, c: float) -> np.ndarray:
        """:meth:`__call__` for ``T`` weight vectors at once: ``weights`` ``(T, N)``, returns ``(T,)``.

        One stacked ``eigvalsh`` per block (:func:`_pencil_max` for a block of :math:`P_b \\ne pI`).
        """
        wv = np.repeat(np.asarray(weights, dtype=np.float64), self.dims, axis=1)  # (T, dim V)
        best = np.full(wv.shape[0], -math.inf)
        for (b, Jb, Pb), p in zip(self.sub, self.scalar_P, strict=True):
            X = wv[:, b, None] * Jb  # (T, k, k)
            if c:
                X = X + c * np.eye(len(b))
            if p is not None:  # P_b = p I: the largest squared singular value of X_b
                if len(b) == 1:
                    val = X[:, 0, 0] ** 2
                else:
                    Q = np.swapaxes(X, 1, 2) @ X
                    val = np.linalg.eigvalsh(0.5 * (Q + np.swapaxes(Q, 1, 2)))[:, -1]
            else:
                Q = np.swapaxes(X, 1, 2) @ Pb @ X
                val = _pencil_max(0.5 * (Q + np.swapaxes(Q, 1, 2)), Pb)
            best = np.maximum(best, val)
        return best


def _weight(P: np.ndarray | float, size: int) -> np.ndarray:
    """:math:`P` as an ``(size, size)`` symmetric positive definite matrix (raises :class:`ConfigError`)."""
    P = np.asarray(P, dtype=np.float64)
    if P.ndim == 0:
        if not (math.isfinite(float(P)) and float(P) > 0):
            raise ConfigError("P", f"expected p > 0 for P = p I, got {float(P)}")
        return float(P) * np.eye(size)
    if P.shape != (size, size):
        raise ConfigError("P", f"expected shape ({size}, {size}) = (mN, mN), got {P.shape}")
    if np.abs(P - P.T).max() > 1e-9 * max(1.0, np.abs(P).max()):
        raise ConfigError("P", "expected a symmetric matrix")
    if _extreme_eigs(P)[0] <= 0:
        raise ConfigError("P", "expected a positive definite matrix")
    return P


def _extreme_eigs(P: np.ndarray) -> tuple[float, float]:
    """:math:`(\\lambda_{\\min}(P), \\lambda_{\\max}(P))` of a symmetric matrix (read off the diagonal when it is diagonal)."""
    d = np.diagonal(P)
    if np.count_nonzero(P) == np.count_nonzero(d):
        return float(d.min()), float(d.max())
    ev = np.linalg.eigvalsh(P)
    return float(ev[0]), float(ev[-1])


def _subspace(subspace: str) -> str:
    if subspace not in SUBSPACES:
        raise ConfigError("subspace", f"expected one of {SUBSPACES}, got {subspace!r}")
    return subspace


def max_generalized_eig(Q: np.ndarray, P: np.ndarray, U: np.ndarray | None = None) -> float:
    """:math:`\\lambda_{\\max}(Q P^{-1})` for symmetric :math:`Q` and :math:`P > 0`, optionally on ``range(U)``.

    :math:`QP^{-1}` is similar to :math:`P^{-1/2}QP^{-1/2}`, so its eigenvalues are
    real and equal those of the pencil :math:`Qv = \\mu P v`; the largest is
    :math:`\\max_y y^TQy / y^TPy`. With ``U`` (orthonormal columns) the maximum
    is over :math:`y = Uw`: the pencil :math:`(U^TQU, U^TPU)`. When the pencil is block diagonal after a
    permutation (:func:`_range_blocks`) the blocks are solved one by one (the same value).
    """
    Q = 0.5 * (Q + Q.T)
    if U is not None:
        Q, P = U.T @ Q @ U, U.T @ P @ U
    P = 0.5 * (P + P.T)
    blocks = _range_blocks(Q, P)
    if len(blocks) == 1:
        return _pencil_max(Q, P)
    # block diagonal after a permutation (e.g. the per-agent drift with P = pI): the blocks' largest eigenvalue
    return max(_pencil_max(Q[np.ix_(b, b)], P[np.ix_(b, b)]) for b in blocks)


def _pencil_max(Q: np.ndarray, P: np.ndarray) -> float:
    """The largest eigenvalue of the symmetric pencil :math:`Qv = \\mu Pv`, :math:`P > 0` (``Q`` may be stacked, ``(T, k, k)``).

    With the Cholesky factor :math:`P = LL^T` the pencil's eigenvalues are those of :math:`L^{-1}QL^{-T}`, the
    reduction of LAPACK's ``sygv`` (what ``scipy.linalg.eigh(Q, P)`` calls), here in numpy so that the commands
    that only check the theory do not import scipy; :math:`P = pI` exactly gives :math:`\\lambda_{\\max}(Q)/p`.
    """
    p = float(P[0, 0])
    if p > 0 and np.array_equal(P, p * np.eye(P.shape[0])):
        return np.linalg.eigvalsh(Q)[..., -1] / p if Q.ndim == 3 else float(np.linalg.eigvalsh(Q)[-1]) / p
    L = np.linalg.cholesky(P)
    A = np.linalg.solve(L, Q)                          # L^{-1} Q
    M = np.linalg.solve(L, np.swapaxes(A, -1, -2))     # L^{-1} Q^T L^{-T} = L^{-1} Q L^{-T}
    M = 0.5 * (M + np.swapaxes(M, -1, -2))
    return np.linalg.eigvalsh(M)[..., -1] if Q.ndim == 3 else float(np.linalg.eigvalsh(M)[-1])


def drift_matrix(mats: SystemMatrices, P: np.ndarray | float) -> np.ndarray:
    """The bracket of :math:`\\lambda` in Assumption 6 (and eq. (10)).

    .. math:: Q_\\lambda = P\\Phi C\\Theta + (\\Phi C\\Theta)^TP + (\\Phi D\\Theta)^TP\\Phi D\\Theta + P^TP + (L_f\\Theta)^TL_f\\Theta
    """
    P = _weight(P, mats.size)
    A, G, LT = mats.A, mats.G, mats.LfTheta
    return P @ A + A.T @ P + G.T @ P @ G + P.T @ P + LT.T @ LT


def drift_rate(mats: SystemMatrices, P: np.ndarray | float, subspace: str = "range") -> float:
    """:math:`\\lambda = \\max\\{0, \\lambda_{\\max}(Q_\\lambda P^{-1})\\}` of Assumption 6 (eq. (10)).

    Parameters
    ----------
    mats
        :func:`system_matrices` of the scenario.
    P
        :math:`P` (scalar ``p`` for :math:`pI_{mN}` or an ``(mN, mN)`` matrix).
    subspace
        ``range`` (on :math:`\\mathrm{range}(\\Phi)`) or ``full`` (the literal formula).
    """
    Pm = _weight(P, mats.size)
    U = mats.U if _subspace(subspace) == "range" else None
    return max(0.0, max_generalized_eig(drift_matrix(mats, Pm), Pm, U))


def jump_matrix(mats: SystemMatrices, gains: np.ndarray, H: str = "L+B") -> np.ndarray:
    """:math:`K\\tilde H\\Phi\\Theta` of eqs. (06)/(15) in the canonical order (``docs/conventions.md`` #3).

    .. math:: J = \\Phi\\,(\\mathrm{diag}\\{k_i\\} \\otimes_{n_i} I)\\,\\Theta\\,(H \\otimes I_m)

    Parameters
    ----------
    gains
        :math:`k_i` (or :math:`\\tilde k_i`), shape ``(N,)``.
    H
        ``"L+B"`` (the component form (00), canonical) or ``"-L+B"`` (the printed
        :math:`H`, for comparison with the paper's numbers).
    """
    k = np.asarray(gains, dtype=np.float64)
    if k.shape != (mats.N,) or not np.all(np.isfinite(k)):
        raise ConfigError("gains", f"expected {mats.N} finite gains, got {k.tolist()}")
    if H == "L+B":
        Hm = consensus_matrix(mats.adjacency, mats.pinning)
    elif H == "-L+B":
        Hm = paper_H(mats.adjacency, mats.pinning)
    else:
        raise ConfigError("H", f"expected one of {H_READINGS}, got {H!r}")
    from petic_env.impulse import jump_matrix as component_form

    return component_form(mats.Phi, mats.Theta, mats.dims, mats.m, k, Hm)


def jump_gain(mats: SystemMatrices, gains: np.ndarray, alpha: float, tau: float, P: np.ndarray | float,
              subspace: str = "range", H: str = "L+B") -> float:
    """:math:`\\lambda_1` of Assumption 6.

    .. math:: \\lambda_1 = \\lambda_{\\max}\\big((e^{\\alpha\\tau}I + K\\tilde H\\Phi\\Theta)^TP(e^{\\alpha\\tau}I + K\\tilde H\\Phi\\Theta)P^{-1}\\big)

    so that :math:`|I + e^{-\\alpha\\tau}J|_P^2 \\le \\lambda_1 e^{-2\\alpha\\tau}` in eq. (12).
    """
    Pm = _weight(P, mats.size)
    # e^{alpha tau} I + J = e^{alpha tau}(I + e^{-alpha tau} J): the exponent kept apart (no overflow)
    if _subspace(subspace) == "range":
        op = _RangeJump(mats, jump_matrix(mats, gains, H), Pm)
        return _exp_times(2 * alpha * tau, op(np.full(mats.N, math.exp(-alpha * tau)), 1.0))
    X = np.eye(mats.size) + math.exp(-alpha * tau) * jump_matrix(mats, gains, H)
    return _exp_times(2 * alpha * tau, max_generalized_eig(X.T @ Pm @ X, Pm, None))


def _exp_times(log_scale: float, value: float) -> float:
    """:math:`e^{s} v` for :math:`v \\ge 0` without overflow in between (``inf`` only if the product is)."""
    return _exp(log_scale + math.log(value)) if value > 0 else 0.0


def _exp(x: float) -> float:
    """:math:`e^x`, ``inf`` beyond a float's range instead of ``OverflowError``."""
    return math.exp(x) if x < 709.0 else math.inf


def delayed_jump_gain(mats: SystemMatrices, gains: np.ndarray, P: np.ndarray | float,
                      subspace: str = "range", H: str = "L+B") -> float:
    """:math:`\\tilde\\lambda_1 = \\lambda_{\\max}((\\tilde K\\tilde H\\Phi\\Theta)^TP(\\tilde K\\tilde H\\Phi\\Theta)P^{-1})` (Assumption 9)."""
    Pm = _weight(P, mats.size)
    X = jump_matrix(mats, gains, H)
    if _subspace(subspace) == "range":
        return _RangeJump(mats, X, Pm)(np.ones(mats.N), 0.0)
    return max_generalized_eig(X.T @ Pm @ X, Pm, None)


def theorem_case(controller: ControllerConfig) -> str:
    """The theorem that speaks to ``controller``: ``petic-delay`` (Theorem 2, the reset impulse (15) with an
    actuation delay) for a delay or the reset form, else ``petic`` (Theorem 1, the additive impulse (00)).
    An additive impulse with a delay is covered by neither (``analyse`` reports the failed assumption)."""
    return "petic-delay" if (controller.actuation_delay > 0 or controller.impulse_form == "reset") else "petic"


def sampling_instants(Delta: float, horizon: float) -> np.ndarray:
    """:math:`\\{0\\} \\cup \\{\\iota\\Delta \\le T\\}`, where an impulse can act (eqs. (007)/(07))."""
    n = int(math.floor(horizon / Delta + 1e-9))
    return np.arange(n + 1) * Delta


def _energy_weights(alpha: float, tau: float, powers: np.ndarray, t: float | np.ndarray) -> np.ndarray:
    """The weights :math:`e^{-\\alpha\\tau_i(t)}` (``(N,)``, or ``(T, N)`` for times ``(T, 1)``)."""
    from petic_env.laws import topology as law

    return law.energy_weight(alpha, law.energy_consumption(t, tau, np.asarray(powers, dtype=np.float64), 0.0, 0.0))


def jump_gain_uniform(mats: SystemMatrices, gains: np.ndarray, alpha: float, tau: float, powers: np.ndarray,
                      P: np.ndarray | float, times: np.ndarray, subspace: str = "range", H: str = "L+B") -> float:
    """:math:`\\lambda_1` made valid for the time-varying weights: the step of eq. (12) needs, at every :math:`t_s`,

    .. math:: (I + e^{-\\alpha\\Gamma(t_s)}K\\tilde H\\Phi\\Theta)^TP(I + e^{-\\alpha\\Gamma(t_s)}K\\tilde H\\Phi\\Theta)
              \\preceq \\lambda_1 e^{-2\\alpha\\tau} P,

    so this returns :math:`\\max_{t \\in \\mathrm{times}} e^{2\\alpha\\tau}
    \\lambda_{\\max}((I + W(t)J)^TP(I + W(t)J)P^{-1})`, :math:`W(t) = \\mathrm{diag}\\{e^{-\\alpha\\tau_i(t)}\\}`.
    At :math:`t = 0` the term is :func:`jump_gain`; the paper's proof uses
    :math:`e^{-\\alpha\\Gamma(t)} \\le e^{-\\alpha\\tau}` as if the jump norm were monotone in the
    weights, which it is not: as :math:`t \\to \\infty` the weights vanish and the term tends to
    :math:`e^{2\\alpha\\tau} > 1`.
    """
    return _exp(log_jump_gain_uniform(mats, gains, alpha, tau, powers, P, times, subspace, H))


def log_jump_gain_uniform(mats: SystemMatrices, gains: np.ndarray, alpha: float, tau: float, powers: np.ndarray,
                          P: np.ndarray | float, times: np.ndarray, subspace: str = "range", H: str = "L+B") -> float:
    """:math:`\\ln\\lambda_1` of :func:`jump_gain_uniform`, finite where :math:`\\lambda_1` overflows a float
    (:math:`2\\alpha\\tau > 709`); ``-inf`` when :math:`\\lambda_1 = 0`."""
    Pm = _weight(P, mats.size)
    J = jump_matrix(mats, gains, H)
    best = -math.inf
    if _subspace(subspace) == "range":
        W = _energy_weights(alpha, tau, powers, np.atleast_1d(np.asarray(times, dtype=np.float64))[:, None])  # (T, N)
        best = float(np.max(_RangeJump(mats, J, Pm).many(W, 1.0)))
        return 2 * alpha * tau + math.log(best) if best > 0 else -math.inf
    I = np.eye(mats.size)
    for t in np.atleast_1d(times):
        w = np.repeat(_energy_weights(alpha, tau, powers, float(t)), mats.m)
        X = I + w[:, None] * J
        best = max(best, max_generalized_eig(X.T @ Pm @ X, Pm, None))
    return 2 * alpha * tau + math.log(best) if best > 0 else -math.inf


def delayed_jump_gain_uniform(mats: SystemMatrices, gains: np.ndarray, alpha: float, tau: float, beta: float,
                              powers: np.ndarray, P: np.ndarray | float, times: np.ndarray,
                              subspace: str = "range", H: str = "L+B") -> float:
    """:math:`\\tilde\\lambda_1` valid for the weights actually applied (step of eq. (20)).

    Eq. (20) needs :math:`|e^{-\\alpha\\Gamma(t_s)}\\tilde K\\tilde H\\Phi\\Theta|_P^2 \\le
    \\tilde\\lambda_1 e^{-2\\alpha\\beta t_s}`; this returns
    :math:`\\max_t e^{2\\alpha\\beta t}\\lambda_{\\max}((W(t)J)^TP(W(t)J)P^{-1})`. It equals
    :func:`delayed_jump_gain` at most when :math:`P` commutes with the agent weights
    (e.g. :math:`P = pI`) and :math:`\\beta = \\min_i\\beta_i`.
    """
    return _exp(log_delayed_jump_gain_uniform(mats, gains, alpha, tau, beta, powers, P, times, subspace, H))


def log_delayed_jump_gain_uniform(mats: SystemMatrices, gains: np.ndarray, alpha: float, tau: float, beta: float,
                                  powers: np.ndarray, P: np.ndarray | float, times: np.ndarray,
                                  subspace: str = "range", H: str = "L+B") -> float:
    """:math:`\\ln\\tilde\\lambda_1` of :func:`delayed_jump_gain_uniform`, computed in log space
    (:math:`e^{2\\alpha\\beta t}` alone overflows once :math:`2\\alpha\\beta t > 709`); ``-inf`` when it is 0."""
    Pm = _weight(P, mats.size)
    J = jump_matrix(mats, gains, H)
    U = mats.U if _subspace(subspace) == "range" else None
    op = _RangeJump(mats, J, Pm) if U is not None else None
    from petic_env.laws import topology as law

    t = np.atleast_1d(np.asarray(times, dtype=np.float64))  # (T,)
    log_w = -alpha * law.energy_consumption(t[:, None], tau, np.asarray(powers, dtype=np.float64), 0.0, 0.0)
    shift = log_w.max(axis=1)  # (T,): W(t) = e^{shift} diag(e^{log_w - shift}), the bracket in (0, 1]
    if op is not None:
        eig = op.many(np.exp(log_w - shift[:, None]), 0.0)
    else:
        eig = np.array([max_generalized_eig(X.T @ Pm @ X, Pm, None)
                        for X in np.repeat(np.exp(log_w - shift[:, None]), mats.m, axis=1)[:, :, None] * J])
    pos = eig > 0
    if not pos.any():
        return -math.inf
    # in log space: e^{2 alpha beta t} alone overflows once 2 alpha beta t > 709
    return float(np.max(2 * alpha * beta * t[pos] + 2 * shift[pos] + np.log(eig[pos])))


def certified_rate(lam: float, lam1: float, alpha: float, tau: float, psi2: float, Delta: float) -> float:
    """:math:`\\bar\\gamma = (2\\alpha\\tau - \\ln\\psi_2 - \\ln\\lambda_1 - \\lambda\\Delta)/\\Delta` (Remark 9).

    Assumption 6 holds iff :math:`\\bar\\gamma > 0`; then every :math:`\\gamma \\in (0, \\bar\\gamma]`
    gives :math:`\\psi_2\\lambda_1 e^{(\\lambda+\\gamma)\\Delta - 2\\alpha\\tau} \\le 1`.
    Returns ``-inf`` if :math:`\\lambda_1 = \\infty` and ``+inf`` if :math:`\\lambda_1 = 0`.
    """
    if Delta <= 0:
        raise ConfigError("Delta", f"expected Delta > 0, got {Delta}")
    if lam1 <= 0:
        return math.inf
    return (2 * alpha * tau - math.log(psi2) - math.log(lam1) - lam * Delta) / Delta


def delayed_certified_rate(lam: float, lam1_tilde: float, alpha: float, beta: float, psi2: float,
                           Delta: float) -> float:
    """:math:`\\bar\\gamma' = ((2\\alpha\\beta - \\lambda)\\Delta - \\ln\\psi_2 - \\ln\\tilde\\lambda_1)/(2\\Delta)` (Remark 13).

    Assumption 9 holds iff :math:`\\bar\\gamma' > 0`.
    """
    if Delta <= 0:
        raise ConfigError("Delta", f"expected Delta > 0, got {Delta}")
    if lam1_tilde <= 0:
        return math.inf
    return ((2 * alpha * beta - lam) * Delta - math.log(psi2) - math.log(lam1_tilde)) / (2 * Delta)


def bound_constant(lam: float, gamma: float, Delta: float, psi1: float, P: np.ndarray | float,
                   size: int | None = None) -> float:
    """:math:`M = \\psi_1 e^{(\\lambda+\\gamma)\\Delta}\\lambda_{\\max}(P)/\\lambda_{\\min}(P)` (end of the proof of Theorem 1)."""
    P = np.asarray(P, dtype=np.float64)
    if P.ndim == 0:
        cond = 1.0
    else:
        p_lo, p_hi = _extreme_eigs(P)
        cond = p_hi / p_lo
    return psi1 * math.exp((lam + gamma) * Delta) * cond


def mean_square_bound(t: np.ndarray | float, M: float, gamma: float, ms0: float) -> np.ndarray:
    """Theorem 1/2: :math:`\\mathbb{E}|y(t)|^2 \\le M e^{-\\gamma t}\\mathbb{E}|y(0)|^2`."""
    return M * np.exp(-gamma * np.asarray(t, dtype=np.float64)) * ms0


def power_for_theorem2(scenario: Scenario, which: str = "min") -> float:
    """:math:`\\beta` of Assumption 9 from the :math:`\\beta_i` of Assumption 7.

    The paper defines :math:`\\beta = \\max_i \\beta_i`, but the proof bounds
    :math:`e^{-\\alpha\\tau_i(t)} \\le e^{-\\alpha\\beta_i t}` for *every* agent by one
    exponential, which needs :math:`\\beta = \\min_i \\beta_i` (and the example
    prints :math:`\\beta = 0.0047 = \\min_i\\beta_i`). ``which="min"`` is the sound
    choice (default), ``"max"`` the literal one.
    """
    b = np.array([f.power for f in scenario.followers])
    if which == "min":
        return float(b.min())
    if which == "max":
        return float(b.max())
    raise ConfigError("beta", f"expected 'min' or 'max', got {which!r}")


def full_space_obstruction(mats: SystemMatrices, alpha: float, tau: float) -> float | None:
    """Lower bound on the literal (``full``) :math:`\\lambda_1`, independent of gains and :math:`P`.

    :math:`J` ends with :math:`\\Phi(\\cdot)`, so :math:`e^TJ = 0` for every
    :math:`e \\perp \\mathrm{range}(\\Phi)` (e.g. a UGV's altitude slot): :math:`e` is a
    left eigenvector of :math:`X = e^{\\alpha\\tau}I + J` with eigenvalue
    :math:`e^{\\alpha\\tau}`. Since :math:`\\lambda_{\\max}(X^TPXP^{-1}) = \\|P^{1/2}XP^{-1/2}\\|^2
    \\ge \\rho(X)^2 \\ge e^{2\\alpha\\tau}`, :math:`2\\alpha\\tau - \\ln\\lambda_1 \\le 0` and
    Assumption 6 fails for every :math:`k` and :math:`P`.

    Returns :math:`e^{2\\alpha\\tau}` when such a direction exists, else ``None``.
    """
    from scipy.linalg import null_space

    if null_space(mats.Phi.T).shape[1] == 0:
        return None
    return math.exp(2 * alpha * tau)


# ---------------------------------------------------------------------- report
@dataclass
class TheoryReport:
    """Every quantity of Theorem 1 (``case="petic"``) or Theorem 2 (``case="petic-delay"``).

    ``quantities`` maps a name to its value; ``assumptions`` maps
    ``"Assumption k"`` to ``True``/``False``; ``notes`` explains failures.
    """

    case: str
    subspace: str
    H: str
    quantities: dict[str, float] = field(default_factory=dict)
    assumptions: dict[str, bool] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def certified(self) -> bool:
        """The theorem applies to the analysis model (03)/(05): every condition except Assumption 2 holds.

        Assumption 2 is only used to derive the error dynamics (03) from
        (01)-(02); it is reported, and :attr:`physical_certified` includes it.
        """
        return all(v for k, v in self.assumptions.items() if k != "Assumption 2")

    @property
    def physical_certified(self) -> bool:
        """Every condition, Assumption 2 included (the theorem then covers eqs. (01)-(02) too)."""
        return all(self.assumptions.values())

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["certified"] = self.certified
        d["physical_certified"] = self.physical_certified
        d["quantities"] = {k: (None if not math.isfinite(v) else v) for k, v in self.quantities.items()}
        return d


def _common_assumptions(scenario: Scenario, rep: TheoryReport) -> None:
    a2 = scenario.assumption2()
    rep.assumptions["Assumption 1"] = scenario.energy_model == "linear"
    if scenario.energy_model != "linear":
        rep.notes.append("Assumption 1: the per_update energy model makes tau_i depend on the trajectory")
    rep.assumptions["Assumption 2"] = a2.holds
    if not a2.holds:
        rep.notes.append(f"Assumption 2 residuals |Xi C0 - C Xi| = {max(a2.drift_residual):.3g}, "
                         f"|Xi D0 - D Xi| = {max(a2.diffusion_residual):.3g}: the error dynamics (03) are "
                         "the analysis model, not the physical one")
    rep.assumptions["Assumption 3"] = True   # library nonlinearities: f(0) = 0, Lipschitz (analysis model)
    rep.assumptions["Assumption 4"] = True   # checked when the scenario is built


#: The condition :func:`analyse` adds for the mixed threshold: Theorems 1-2 are proved for the PETM with
#: :math:`\\varepsilon = 0` (``controller.trigger_offset``), so a preset with :math:`\\varepsilon > 0` is not certified.
OFFSET_CONDITION = "trigger offset epsilon = 0 (eqs. (007)/(07))"


def _offset_condition(c: ControllerConfig, rep: TheoryReport) -> None:
    rep.assumptions[OFFSET_CONDITION] = c.trigger_offset == 0
    if c.trigger_offset > 0:
        rep.notes.append(f"the mixed threshold epsilon = {c.trigger_offset:g} > 0 (controller.trigger_offset): the "
                         "theorems cover epsilon = 0 only")


def analyse(scenario: Scenario, controller: ControllerConfig | str, *, case: str | None = None,
            subspace: str = "range", H: str = "L+B", beta: str = "min",
            horizon: float | None = None) -> TheoryReport:
    """Compute every quantity of Theorem 1 or 2 and whether each assumption holds.

    Parameters
    ----------
    scenario, controller
        The system and a :class:`ControllerConfig` (or preset name).
    case
        ``petic`` (Theorem 1, Assumptions 1-6) or ``petic-delay`` (Theorem 2,
        Assumptions 1-4, 7-9); default: ``petic-delay`` when the controller has
        an actuation delay or the reset form, else ``petic``.
    subspace, H
        Readings of :math:`\\lambda_{\\max}` and :math:`H` (module docstring).
    beta
        ``min`` or ``max`` (:func:`power_for_theorem2`).
    horizon
        :math:`T` of the time-uniform bounds (:func:`jump_gain_uniform`), default the scenario's.
    """
    c = scenario.controller(controller) if isinstance(controller, str) else controller
    scenario.validate_controller(c)
    if case is None:
        case = theorem_case(c)
    if case not in ("petic", "petic-delay"):
        raise ConfigError("case", f"expected 'petic' or 'petic-delay', got {case!r}")
    mats = system_matrices(scenario)
    P = c.weight_matrix(mats.size)
    T = scenario.horizon if horizon is None else float(horizon)
    times = sampling_instants(c.sampling_period, T)
    powers = np.array([f.power for f in scenario.followers])
    rep = TheoryReport(case=case, subspace=_subspace(subspace), H=H)
    q = rep.quantities
    _common_assumptions(scenario, rep)
    _offset_condition(c, rep)
    lam = drift_rate(mats, P, subspace)
    q["lambda"] = lam
    q["L_f (max)"] = float(mats.lipschitz.max())
    p_lo, p_hi = _extreme_eigs(P)
    q["lambda_max(P)"] = p_hi
    q["lambda_min(P)"] = p_lo
    if case == "petic":
        a, tau, psi2, Dl = c.alpha, c.energy_offset, c.trigger_threshold, c.sampling_period
        lam1 = jump_gain(mats, c.gains, a, tau, P, subspace, H)
        gbar = certified_rate(lam, lam1, a, tau, psi2, Dl)
        q["lambda_1"] = lam1
        q["2 alpha tau"] = 2 * a * tau
        q["margin of Assumption 6"] = gbar * Dl
        q["gamma_bar"] = gbar
        q["gamma"] = c.decay_rate
        q["psi2 lambda_1 e^{(lambda+gamma)Delta - 2 alpha tau}"] = (
            psi2 * lam1 * math.exp((lam + c.decay_rate) * Dl - 2 * a * tau))
        rep.assumptions["Assumption 5"] = True  # tau_i(t) = tau + beta_i t (+ c n_i) >= tau with beta_i >= 0
        rep.assumptions["gains k_i < 0 (eq. (00))"] = bool(np.all(c.gains < 0))
        rep.assumptions["Assumption 6"] = gbar > 0
        lam1u = jump_gain_uniform(mats, c.gains, a, tau, powers, P, times, subspace, H)
        gbaru = certified_rate(lam, lam1u, a, tau, psi2, Dl)
        q["lambda_1 uniform on [0,T]"] = lam1u
        q["gamma_bar uniform on [0,T]"] = gbaru
        q["T"] = T
        rep.assumptions["Assumption 6 uniform on [0,T] (weights e^{-alpha tau_i(t)})"] = gbaru > 0
        rep.assumptions["gamma <= gamma_bar uniform on [0,T]"] = 0 < c.decay_rate <= gbaru
        rep.assumptions["gamma in (0, gamma_bar] (Remark 9)"] = 0 < c.decay_rate <= gbar
        rep.assumptions["impulse form additive (eq. (06))"] = c.impulse_form == "additive" and c.actuation_delay == 0
        obs = full_space_obstruction(mats, a, tau) if subspace == "full" else None
        if obs is not None:
            rep.notes.append(f"full-space reading: lambda_1 >= e^(2 alpha tau) = {obs:.4g} for every gain and P "
                             "(directions outside range(Phi)), so Assumption 6 cannot hold")
        if gbar <= 0:
            rep.notes.append(f"Assumption 6 fails by {-gbar * Dl:.4g} (needs 2 alpha tau - ln psi2 - ln lambda_1 - "
                             "lambda Delta > 0)")
    else:
        b = power_for_theorem2(scenario, beta)
        a, psi2, Dl = c.alpha, c.trigger_threshold, c.sampling_period
        lam1t = delayed_jump_gain(mats, c.gains, P, subspace, H)
        gbar = delayed_certified_rate(lam, lam1t, a, b, psi2, Dl)
        q["beta"] = b
        q["lambda_1_tilde"] = lam1t
        q["2 alpha beta"] = 2 * a * b
        q["margin of Assumption 9"] = 2 * gbar * Dl
        q["gamma_bar_prime"] = gbar
        q["gamma"] = c.decay_rate
        q["psi2 lambda1~ e^{(lambda + 2 gamma - 2 alpha beta) Delta}"] = (
            psi2 * lam1t * math.exp((lam + 2 * c.decay_rate - 2 * a * b) * Dl))
        powers = np.array([f.power for f in scenario.followers])
        rep.assumptions["Assumption 7"] = bool(np.all(powers > 0))
        rep.assumptions["Assumption 8"] = c.actuation_delay < Dl
        rep.assumptions["Assumption 9"] = gbar > 0
        lam1u = delayed_jump_gain_uniform(mats, c.gains, a, c.energy_offset, b, powers, P, times, subspace, H)
        gbaru = delayed_certified_rate(lam, lam1u, a, b, psi2, Dl)
        q["lambda_1_tilde uniform on [0,T]"] = lam1u
        q["gamma_bar_prime uniform on [0,T]"] = gbaru
        q["T"] = T
        rep.assumptions["Assumption 9 uniform on [0,T] (weights e^{-alpha tau_i(t)})"] = gbaru > 0
        rep.assumptions["gamma <= gamma_bar' uniform on [0,T]"] = 0 < c.decay_rate <= gbaru
        rep.assumptions["gamma in (0, gamma_bar'] (Remark 13)"] = 0 < c.decay_rate <= gbar
        rep.assumptions["impulse form reset (eq. (15))"] = c.impulse_form == "reset"
        if gbar <= 0:
            rep.notes.append(f"Assumption 9 fails by {-2 * gbar * Dl:.4g}")
    q["M"] = bound_constant(lam, c.decay_rate, c.sampling_period, c.initial_threshold, P)
    return rep


def report_rows(rep: TheoryReport, printed: Mapping[str, float] | None = None) -> list[dict[str, Any]]:
    """Rows ``{quantity, printed, computed}`` of the check table (printed values where the paper gives one)."""
    printed = printed or {}
    return [{"quantity": k, "printed": printed.get(k), "computed": v} for k, v in rep.quantities.items()]


# ---------------------------------------------------------------------- where the theorems apply
#: Sampling instants up to which :func:`applicability_warnings` checks the time-uniform conditions
#: (about 0.1 ms each); a longer run is checked on its first ``MAX_UNIFORM_INSTANTS`` instants and says so.
MAX_UNIFORM_INSTANTS = 20_000


def unreachable_followers(scenario: Scenario) -> list[str]:
    """Names of the followers that no directed path from the leader reaches.

    Follower :math:`i` hears the leader when :math:`\\bar b_i > 0` and hears follower
    :math:`j` when :math:`\\bar a_{ij} > 0`. Theorems 1-2 need the leader to reach
    every follower (a spanning tree rooted at the leader): only then is
    :math:`\\mathcal L + B` nonsingular, and an unreached follower's error is never
    corrected by the impulses (00)/(000).
    """
    A = np.asarray(scenario.adjacency)
    reached = set(np.flatnonzero(np.asarray(scenario.pinning) > 0).tolist())
    frontier = list(reached)
    while frontier:
        j = frontier.pop()
        for i in np.flatnonzero(A[:, j] > 0).tolist():  # i receives from j
            if i not in reached:
                reached.add(i)
                frontier.append(i)
    return [f.name for k, f in enumerate(scenario.followers) if k not in reached]


def _extension_warnings(scenario: Scenario, c: ControllerConfig, trigger: str, where: str) -> list[str]:
    """What Theorems 1-2 do not cover beyond their assumptions (issue 23): the mixed threshold
    :math:`\\varepsilon > 0` (``controller.trigger_offset``, with ``trigger="petm"``), additive process noise, a
    maneuvering leader."""
    out = []
    if trigger == "petm" and c.trigger_offset > 0:
        out.append(f"preset {c.name!r} has the mixed threshold controller.trigger_offset = {c.trigger_offset:g} > 0: "
                   "Theorems 1-2 cover the PETM W > psi W(t_s) (epsilon = 0) only, so the mean-square bound is not "
                   f"certified for this run (`petic check{where} --preset {c.name}` checks epsilon = 0)")
    noisy = [f.name for f in scenario.followers if f.has_additive_noise]
    if noisy:
        out.append(f"followers {', '.join(noisy)} have additive process noise (additive_noise): E|y(t)|^2 has a "
                   "noise floor and Theorems 1-2 do not cover it")
    if scenario.leader_input is not None and scenario.leader_input.active:
        out.append("the leader maneuvers (leader_input): the followers do not know u_0(t), the errors are driven "
                   "by -Xi_i u_0(t) and Theorems 1-2 do not cover it")
    return out


def applicability_warnings(scenario: Scenario, controller: ControllerConfig | str | None = None, *,
                           trigger: str = "petm", model: str = "analysis", horizon: float | None = None,
                           scenario_arg: str | None = None) -> list[str]:
    """One line per reason why Theorems 1-2 do not cover a run, each pointing to ``petic check``.

    Reasons: followers the leader cannot reach (:func:`unreachable_followers`);
    for ``trigger`` ``petm`` or ``periodic``, a preset that fails a condition of its
    theorem (:func:`analyse`), the sign of the gains of the impulse law (00)
    (:math:`k_i < 0`) included; for ``model="physical"``, Assumption 2 as well.
    ``trigger="none"`` (no control) only gets the graph check. An empty list:
    the theorem's conditions hold.

    Parameters
    ----------
    scenario_arg
        How the user named the scenario (``--scenario``), repeated in the hint.
    """
    where = f" --scenario {scenario_arg}" if scenario_arg and scenario_arg != "uav_ugv" else ""
    out = []
    lost = unreachable_followers(scenario)
    if lost:
        out.append(f"followers {', '.join(lost)} cannot be reached from the leader (no path of pinning b_i > 0 "
                   "and edges a_ij > 0), so L + B is singular and Theorems 1-2 do not apply "
                   f"(`petic check{where}` lists the conditions)")
    if trigger == "none" or controller is None:
        return out
    c = scenario.controller(controller) if isinstance(controller, str) else controller
    out.extend(_extension_warnings(scenario, c, trigger, where))
    T = scenario.horizon if horizon is None else float(horizon)
    cut = T / c.sampling_period > MAX_UNIFORM_INSTANTS
    if cut:
        T = MAX_UNIFORM_INSTANTS * c.sampling_period
    try:
        rep = analyse(scenario, c, horizon=T)
    except (OverflowError, ValueError) as exc:  # a quantity beyond a float (the jump gains are in log space)
        out.append(f"preset {c.name!r}: the conditions of the theorem could not be evaluated on [0, {T:g}] s "
                   f"({exc}); `petic check{where} --preset {c.name}` shows every quantity")
        return out
    failed = [k.split(" (weights")[0] for k, v in rep.assumptions.items()
              if not v and (k != "Assumption 2" or model == "physical") and k != OFFSET_CONDITION]
    if failed:
        theorem = "Theorem 1" if rep.case == "petic" else "Theorem 2"
        sign = ""
        if rep.assumptions.get("gains k_i < 0 (eq. (00))") is False:
            sign = f"; the gains k_i must be negative for (00), got {np.asarray(c.gains).tolist()}"
        out.append(f"preset {c.name!r} does not meet the conditions of {theorem} (fails: {', '.join(failed)}{sign}); "
                   f"the paper's mean-square bound does not cover this run (`petic check{where} --case {rep.case} "
                   f"--preset {c.name}` shows every quantity)")
    elif cut:
        out.append(f"preset {c.name!r}: the conditions uniform in time were checked on [0, {T:g}] s only "
                   f"({MAX_UNIFORM_INSTANTS} sampling instants), not on the whole horizon (`petic check{where} "
                   f"--preset {c.name} --horizon T` checks longer ones)")
    return out


def default_preset(scenario: Scenario) -> str | None:
    """The preset a command uses when none is named: ``certified`` when the scenario has it
    (it meets Theorem 1), else its first preset (``None`` without presets)."""
    if "certified" in scenario.controllers:
        return "certified"
    return next(iter(scenario.controllers), None)
