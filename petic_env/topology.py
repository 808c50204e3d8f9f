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
    "consensus_matrices",
    "consensus_matrix",
    "edge_weights",
    "energy_consumption",
    "graph_from_paper_H",
    "has_spanning_tree",
    "laplacian",
    "leader_reachable",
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


def consensus_matrices(adjacency: np.ndarray, pinning: np.ndarray) -> np.ndarray:
    """:func:`consensus_matrix` for a batch of graphs: :math:`\\mathcal{L}(A^{(b)}) + \\mathrm{diag}(b^{(b)})`.

    Parameters
    ----------
    adjacency
        :math:`\\bar a_{ij}`, shape ``(..., N, N)`` (a switching or proximity graph per env).
    pinning
        :math:`\\bar b_i`, shape ``(..., N)``, broadcast against ``adjacency``.

    Returns
    -------
    numpy.ndarray
        ``(..., N, N)``; ``consensus_matrices(A[None], b[None])[0] == consensus_matrix(A, b)``.
    """
    A = np.asarray(adjacency, dtype=np.float64)                      # (..., N, N)
    b = np.asarray(pinning, dtype=np.float64)                        # (..., N)
    shape = np.broadcast_shapes(A.shape[:-2], b.shape[:-1]) + A.shape[-2:]
    H = np.array(np.broadcast_to(0.0 - A, shape))                         # (..., N, N)
    idx = np.arange(A.shape[-1])
    H[..., idx, idx] += A.sum(axis=-1) + b                           # l_ii + b_i (a self-loop cancels)
    return H


def leader_reachable(adjacency: np.ndarray, pinning: np.ndarray) -> np.ndarray:
    """Which followers a directed path from the leader reaches (batched).

    Follower :math:`i` hears the leader when :math:`\\bar b_i > 0` and follower :math:`j` when
    :math:`\\bar a_{ij} > 0`; the reached set :math:`R` is the least fixed point of
    :math:`R = \\{i : \\bar b_i > 0\\} \\cup \\{i : \\exists j \\in R,\\ \\bar a_{ij} > 0\\}` (at most
    ``N`` rounds of a boolean product, :math:`O(N^3)`). All reached: the graph has a spanning tree rooted
    at the leader, and :math:`\\mathcal{L} + B` is nonsingular (``theory.unreachable_followers`` is the
    scenario form).

    Parameters
    ----------
    adjacency
        ``(..., N, N)``.
    pinning
        ``(..., N)``.

    Returns
    -------
    numpy.ndarray
        ``(..., N)`` bool.
    """
    hears = np.asarray(adjacency) > 0                                # (..., N, N)
    reached = np.broadcast_to(np.asarray(pinning) > 0, hears.shape[:-1]).copy()  # (..., N)
    for _ in range(hears.shape[-1]):
        new = reached | (hears & reached[..., None, :]).any(axis=-1)
        if np.array_equal(new, reached):
            break
        reached = new
    return reached


def has_spanning_tree(adjacency: np.ndarray, pinning: np.ndarray) -> np.ndarray | bool:
    """Whether the leader reaches every follower (:func:`leader_reachable`); a bool, or ``(...,)`` for a batch."""
    out = leader_reachable(adjacency, pinning).all(axis=-1)
    return bool(out) if out.ndim == 0 else out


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
