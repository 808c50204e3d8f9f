"""Energy-weighted time-varying topology (paper section II-B).

.. math::

    a_{ij}(t) = \\bar a_{ij} e^{-\\alpha \\tau_i(t)}, \\qquad
    b_i(t) = \\bar b_i e^{-\\alpha \\tau_i(t)}, \\qquad
    \\tau_i(t) = \\tau + \\beta_i t\\ [+\\, c\\, n_i(t)]

and the information matrices built from :math:`\\bar a_{ij}, \\bar b_i`.
See ``docs/conventions.md`` for the sign convention: the component form of the
controller (00) uses :math:`\\mathcal{L} + B`; the paper's printed
:math:`H = -\\mathcal{L} + B` is only used to read the example's graph.
"""

from __future__ import annotations

import numpy as np

from petic_env.errors import ConfigError
from petic_env.laws import topology as law

__all__ = [
    "consensus_matrix",
    "edge_weights",
    "energy_consumption",
    "graph_from_paper_H",
    "laplacian",
    "paper_H",
    "pinning_matrix",
]


def laplacian(adjacency: np.ndarray) -> np.ndarray:
    """Laplacian :math:`\\mathcal{L}`: :math:`l_{ii} = \\sum_{j \\ne i} \\bar a_{ij}`, :math:`l_{ij} = -\\bar a_{ij}`.

    Parameters
    ----------
    adjacency
        :math:`[\\bar a_{ij}]`, shape ``(N, N)``.
    """
    A = np.asarray(adjacency, dtype=np.float64)  # (N, N)
    return np.diag(A.sum(axis=1)) - A


def pinning_matrix(pinning: np.ndarray) -> np.ndarray:
    """:math:`B = \\mathrm{diag}\\{\\bar b_1, \\dots, \\bar b_N\\}`."""
    return np.diag(np.asarray(pinning, dtype=np.float64))


def consensus_matrix(adjacency: np.ndarray, pinning: np.ndarray) -> np.ndarray:
    """:math:`\\mathcal{L} + B`, the matrix of the component form (00).

    .. math::

        \\sum_j \\bar a_{ij}(y_i - y_j) + \\bar b_i y_i = \\sum_j [\\mathcal{L} + B]_{ij}\\, y_j
    """
    return laplacian(adjacency) + pinning_matrix(pinning)


def paper_H(adjacency: np.ndarray, pinning: np.ndarray) -> np.ndarray:
    """The paper's printed information-exchange matrix :math:`H = -\\mathcal{L} + B` (section II-B)."""
    return -laplacian(adjacency) + pinning_matrix(pinning)


def graph_from_paper_H(H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Recover :math:`(\\bar a_{ij}, \\bar b_i)` from a printed :math:`H = -\\mathcal{L} + B`.

    Off-diagonal entries give :math:`\\bar a_{ij} = H_{ij}`; the diagonal gives
    :math:`\\bar b_i = H_{ii} + \\sum_{j \\ne i} \\bar a_{ij}`.

    Raises
    ------
    ConfigError
        If an off-diagonal entry or a recovered :math:`\\bar b_i` is negative.
    """
    H = np.asarray(H, dtype=np.float64)
    if H.ndim != 2 or H.shape[0] != H.shape[1]:
        raise ConfigError("H", f"expected a square matrix, got shape {H.shape}")
    A = H - np.diag(np.diag(H))
    if np.any(A < 0):
        raise ConfigError("H", "off-diagonal entries of H = -L + B must be non-negative")
    b = np.diag(H) + A.sum(axis=1)
    if np.any(b < -1e-12):
        raise ConfigError("H", f"recovered pinning gains b_i = {b.tolist()} must be non-negative")
    return A, np.maximum(b, 0.0)


def energy_consumption(t: float | np.ndarray, offset: float, power: np.ndarray,
                       updates: np.ndarray | None = None, update_cost: float = 0.0) -> np.ndarray:
    """Energy consumption :math:`\\tau_i(t)` (section II-B, section IV, Assumptions 5 and 7;
    :func:`petic_env.laws.topology.energy_consumption`).

    .. math:: \\tau_i(t) = \\tau + \\beta_i t + c\\, n_i(t)

    Parameters
    ----------
    t
        Time, scalar or shape ``(B,)``.
    offset
        :math:`\\tau`.
    power
        :math:`\\beta_i`, shape ``(N,)``.
    updates
        :math:`n_i(t)`, impulses taken so far, shape ``(B, N)``; ``None`` for the
        paper's model.
    update_cost
        :math:`c`.

    Returns
    -------
    numpy.ndarray
        Shape ``(N,)`` for the paper's model with scalar ``t``, else ``(B, N)``.
    """
    t = np.asarray(t, dtype=np.float64)
    if t.ndim:
        t = t[..., None]  # (B, 1) against (N,) powers
    return law.energy_consumption(t, offset, np.asarray(power, dtype=np.float64),
                                  0.0 if updates is None else updates, update_cost)  # (N,) or (B, N)


def edge_weights(alpha: float, consumption: np.ndarray) -> np.ndarray:
    """Energy weights :math:`e^{-\\alpha \\tau_i(t)}` (section II-B), same shape as ``consumption``."""
    return law.energy_weight(alpha, np.asarray(consumption, dtype=np.float64))
