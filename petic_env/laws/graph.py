"""Time-varying graphs: Markov switching topologies and proximity graphs (issue 23, ``docs/channels-and-graphs.md``).

**Markov switching.** :math:`K` graphs :math:`(\\bar A^{(k)}, \\bar b^{(k)})` and a row-stochastic
:math:`\\Pi \\in \\mathbb{R}^{K \\times K}`; the graph index :math:`\\sigma_s` of sampling period :math:`s` is a
Markov chain, switched once per period at the sampling instant, before the trigger test:

.. math:: P(\\sigma_{s+1} = l \\mid \\sigma_s = k) = \\Pi_{kl}, \\qquad
          \\sigma_{s+1} = \\#\\{l : c_{kl} \\le u_s\\},\\ c_{kl} = \\textstyle\\sum_{l' \\le l} \\Pi_{kl'},\\
          u_s \\sim U[0, 1)

(inverse-CDF sampling, :func:`next_state`: one uniform per env and period). Individual graphs may lack a
spanning tree; :func:`jointly_connected` asks it of the union graph :math:`\\max_k \\bar A^{(k)}`.

**Proximity.** From follower positions :math:`p_i` and the leader's :math:`p_0`:

.. math:: a_{ij}(t) = \\bar a_{ij}\\, 1\\{\\|p_i - p_j\\|^2 \\le r^2\\}\\ (i \\ne j), \\qquad
          b_i(t) = \\bar b_i\\, 1\\{\\|p_i - p_0\\|^2 \\le r_0^2\\}\\ \\text{or}\\ \\bar b_i

(distances compared squared, in float64, ties at exactly :math:`r` connected; the leader links are kept
fixed unless :math:`r_0` is given, so :math:`B \\ne 0` as the theorems need). Cost: :math:`O(B N^2 d)` time
and :math:`O(B N^2)` memory per call, vectorised pairwise differences one coordinate at a time; from
:data:`KDTREE_MIN_N` followers, for sparse graphs, a k-d tree proposes the candidate pairs
(``scipy.spatial.cKDTree``) and the same test decides, so both give the same graph bitwise
(``docs/channels-and-graphs.md`` has the timings).

These are numpy functions, called once per sampling period from Python; :func:`within_radius` is the
elementwise law (compiled by numba where available).
"""

from __future__ import annotations

import math

import numpy as np

from petic_env.errors import ConfigError, check_float, check_int
from petic_env.laws.primitives import HAVE_NUMBA
from petic_env.topology import leader_reachable

__all__ = ["GRAPH_PROCESSES", "KDTREE_MAX_FRACTION", "KDTREE_MIN_N", "PROXIMITY_METHODS", "TRANSITION_TOL",
           "check_radius", "check_transition", "cumulative_rows", "jointly_connected", "next_state",
           "occupation_variance", "pair_fraction", "proximity_adjacency", "proximity_pinning", "random_switching",
           "squared_distances", "stationary_distribution", "sticky_transition", "union_graph", "within_radius"]

#: The graph processes (a candidate registry, ``docs/channels-and-graphs.md``): ``fixed`` is the paper's.
GRAPH_PROCESSES = ("fixed", "markov", "proximity")
#: How far a row of a transition matrix may sum from 1.
TRANSITION_TOL = 1e-9


# ---------------------------------------------------------------------- Markov switching
def check_transition(transition: np.ndarray, K: int | None = None,
                     field: str = "switching.transition") -> np.ndarray:
    """``transition`` as a float64 row-stochastic ``(K, K)`` matrix.

    Raises
    ------
    ConfigError
        Naming ``field``: not square (or not ``K x K``), not finite, a negative entry, or a row whose sum is
        more than :data:`TRANSITION_TOL` from 1.
    """
    from petic_env.errors import as_matrix

    Pi = as_matrix(transition, field)
    if Pi.shape[0] != Pi.shape[1] or (K is not None and Pi.shape != (K, K)):
        want = "a square matrix" if K is None else f"shape ({K}, {K}), one row per graph"
        raise ConfigError(field, f"expected {want}, got shape {Pi.shape}")
    if np.any(Pi < 0):
        k, l = np.argwhere(Pi < 0)[0]
        raise ConfigError(field, f"entries must be >= 0, got [{k}][{l}] = {Pi[k, l]:g}")
    sums = Pi.sum(axis=1)
    bad = np.flatnonzero(np.abs(sums - 1.0) > TRANSITION_TOL)
    if bad.size:
        raise ConfigError(field, f"rows must sum to 1 (within {TRANSITION_TOL:g}); row {bad[0]} sums to "
                          f"{sums[bad[0]]!r}")
    return Pi


def stationary_distribution(transition: np.ndarray) -> np.ndarray:
    """The stationary distribution :math:`\\pi`: :math:`\\pi \\Pi = \\pi`, :math:`\\pi \\mathbf 1 = 1`.

    Solved as the least-squares solution of :math:`[\\Pi^T - I;\\ \\mathbf 1^T]\\, \\pi = [0; 1]`, unique
    exactly when that matrix has rank :math:`K` (one recurrent class).

    Raises
    ------
    ConfigError
        ``switching.transition`` when the stationary distribution is not unique (several closed classes).
    """
    Pi = np.asarray(transition, dtype=np.float64)
    K = Pi.shape[0]
    M = np.vstack([Pi.T - np.eye(K), np.ones((1, K))])           # (K + 1, K)
    rhs = np.zeros(K + 1)
    rhs[-1] = 1.0
    pi, _, rank, _ = np.linalg.lstsq(M, rhs, rcond=None)
    if rank < K:
        raise ConfigError("switching.transition", "the chain has several closed classes, so no unique "
                          "stationary distribution; give switching.initial")
    pi = np.maximum(pi, 0.0)
    return pi / pi.sum()


def occupation_variance(transition: np.ndarray) -> np.ndarray:
    """Asymptotic variances :math:`\\sigma_k^2` of the occupation frequencies of an ergodic chain.

    With :math:`\\hat\\pi_k = \\frac1n \\sum_{s<n} 1\\{\\sigma_s = k\\}`, the Markov chain CLT gives
    :math:`\\sqrt n (\\hat\\pi_k - \\pi_k) \\to N(0, \\sigma_k^2)`, whatever the start, with

    .. math::

        \\sigma_k^2 = \\mathrm{Var}_\\pi f_k + 2 \\sum_{t \\ge 1} \\mathrm{Cov}_\\pi(f_k(\\sigma_0), f_k(\\sigma_t))
                    = \\pi_k(1 - \\pi_k) + 2 \\pi_k \\sum_{t \\ge 1} \\big((\\Pi^t)_{kk} - \\pi_k\\big)
                    = 2 \\pi_k Z_{kk} - \\pi_k - \\pi_k^2,

    :math:`f_k = 1\\{\\cdot = k\\}`, :math:`Z = (I - \\Pi + \\mathbf 1 \\pi)^{-1}` the fundamental matrix
    (:math:`\\sum_{t \\ge 0} (\\Pi^t - \\mathbf 1\\pi) = Z - \\mathbf 1 \\pi`, so the sum over :math:`t \\ge 1`
    of the diagonal is :math:`Z_{kk} - \\pi_k - (1 - \\pi_k)`). Two states,
    :math:`\\Pi = [[1-a, a], [b, 1-b]]`: :math:`\\sigma^2 = \\pi_0\\pi_1 (1 + \\lambda)/(1 - \\lambda)`,
    :math:`\\lambda = 1 - a - b`. The standard error of :math:`\\hat\\pi_k` over ``n`` periods (or ``n``
    periods in all of independent stationary chains) is :math:`\\sigma_k / \\sqrt n`.

    Returns
    -------
    numpy.ndarray
        ``(K,)``.
    """
    Pi = np.asarray(transition, dtype=np.float64)
    K = Pi.shape[0]
    pi = stationary_distribution(Pi)
    Z = np.linalg.inv(np.eye(K) - Pi + np.outer(np.ones(K), pi))  # (K, K)
    return 2.0 * pi * np.diag(Z) - pi - pi * pi


def cumulative_rows(probabilities: np.ndarray) -> np.ndarray:
    """:math:`c_{kl} = \\sum_{l' \\le l} \\Pi_{kl'}` with the last column exactly 1 (so :func:`next_state` never
    leaves ``0 .. K-1``); ``(K,)`` or ``(K, K)``."""
    c = np.cumsum(np.asarray(probabilities, dtype=np.float64), axis=-1)
    c[..., -1] = 1.0
    return c


def next_state(u: np.ndarray, cumulative: np.ndarray) -> np.ndarray:
    """Inverse-CDF step: :math:`\\#\\{l : c_l \\le u\\}`, the state :math:`l` with :math:`c_{l-1} \\le u < c_l`
    (a zero-probability state is never chosen).

    Parameters
    ----------
    u
        ``(B,)`` uniforms in :math:`[0, 1)`.
    cumulative
        ``(B, K)``, each env's row of :func:`cumulative_rows` (``cum[index]``).

    Returns
    -------
    numpy.ndarray
        ``(B,)`` int64.
    """
    return (cumulative <= np.asarray(u)[..., None]).sum(axis=-1).astype(np.int64)


def sticky_transition(K: int, stay: float) -> np.ndarray:
    """:math:`\\Pi = s I + \\frac{1 - s}{K - 1}(\\mathbf 1 \\mathbf 1^T - I)`: stay with probability :math:`s`,
    else switch to one of the others uniformly (stationary distribution uniform); ``(K, K)``."""
    K = check_int(K, "switching.K", minimum=1)
    s = check_float(stay, "switching.stay", 0.0, 1.0)
    if K == 1:
        return np.ones((1, 1))
    return s * np.eye(K) + (1.0 - s) / (K - 1) * (np.ones((K, K)) - np.eye(K))


def union_graph(adjacencies: np.ndarray, pinnings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The union graph :math:`(\\max_k \\bar A^{(k)}, \\max_k \\bar b^{(k)})`: an edge is present when present in
    some graph (``(K, N, N)``, ``(K, N)`` -> ``(N, N)``, ``(N,)``)."""
    return np.max(adjacencies, axis=0), np.max(pinnings, axis=0)


def jointly_connected(adjacencies: np.ndarray, pinnings: np.ndarray, raise_error: bool = True) -> bool:
    """Whether the union graph has a spanning tree rooted at the leader (:func:`union_graph`,
    :func:`petic_env.topology.leader_reachable`).

    Parameters
    ----------
    adjacencies, pinnings
        ``(K, N, N)`` and ``(K, N)``.
    raise_error
        Raise instead of returning ``False``.

    Raises
    ------
    ConfigError
        ``switching.graphs``, naming the followers (0-based) the leader reaches in no graph of the union.
    """
    A, b = union_graph(np.asarray(adjacencies), np.asarray(pinnings))
    lost = np.flatnonzero(~leader_reachable(A, b))
    if lost.size and raise_error:
        raise ConfigError("switching.graphs", f"the union of the {len(adjacencies)} graphs has no spanning tree "
                          f"rooted at the leader: followers {lost.tolist()} (0-based) are never reached")
    return not lost.size


def random_switching(adjacency: np.ndarray, pinning: np.ndarray, K: int, rng: np.random.Generator,
                     drop: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Split a graph into ``K`` subgraphs (each possibly without a spanning tree) whose union is the graph.

    Every edge :math:`\\bar a_{ij} > 0` and leader link :math:`\\bar b_i > 0` is kept, with its weight, in
    subgraph :math:`k` independently with probability :math:`1 - \\text{drop}`; an edge kept in none goes to
    one subgraph drawn uniformly. So :func:`union_graph` returns ``(adjacency, pinning)`` exactly, and a
    graph with a spanning tree gives a jointly connected family. ``drop = 1`` partitions the edges.

    Draw order: ``rng.random((K, N, N + 1))`` (entry ``[k, i, 0]`` the leader link of ``i``, ``[k, i, j + 1]``
    the edge ``j -> i``, drawn for every entry, present or not), then ``rng.integers(K, size=(N, N + 1))``.

    Returns
    -------
    adjacencies : numpy.ndarray
        ``(K, N, N)``.
    pinnings : numpy.ndarray
        ``(K, N)``.
    """
    K = check_int(K, "switching.K", minimum=1)
    drop = check_float(drop, "switching.drop", 0.0, 1.0)
    A = np.asarray(adjacency, dtype=np.float64)                  # (N, N)
    b = np.asarray(pinning, dtype=np.float64)                    # (N,)
    N = A.shape[0]
    W = np.concatenate([b[:, None], A], axis=1)                  # (N, N + 1)
    keep = rng.random((K, N, N + 1)) >= drop                     # (K, N, N + 1)
    owner = rng.integers(K, size=(N, N + 1))                     # (N, N + 1)
    keep |= (~keep.any(axis=0))[None] & (np.arange(K)[:, None, None] == owner[None])
    sub = np.where(keep & (W > 0)[None], W[None], 0.0)           # (K, N, N + 1)
    return sub[:, :, 1:], sub[:, :, 0]


# ---------------------------------------------------------------------- proximity
def within_radius(sq_dist, radius):  # noqa: ANN001, ANN201
    """:math:`1\\{d^2 \\le r^2\\}`: in range, ties at exactly :math:`r` included."""
    return sq_dist <= radius * radius


def check_radius(radius: float, field: str = "proximity.radius") -> float:
    """``radius`` as a finite float :math:`> 0` (:class:`ConfigError` naming ``field``)."""
    return check_float(radius, field, 0.0, None, min_open=True, what="a radius > 0")


def squared_distances(positions: np.ndarray) -> np.ndarray:
    """:math:`\\|p_i - p_j\\|^2 = \\sum_c (p_{ic} - p_{jc})^2`, ``(B, N, d)`` -> ``(B, N, N)``.

    Differences first, summed over coordinates in order ``c = 0 .. d-1`` (so exact inputs give exact
    distances, and the result is bitwise the scalar loop ``sum((p[i][c] - p[j][c]) ** 2 for c in range(d))``);
    one ``(B, N, N)`` temporary per coordinate, :math:`O(B N^2 d)` time, :math:`O(B N^2)` memory.
    """
    p = np.asarray(positions, dtype=np.float64)                  # (B, N, d)
    B, N, d = p.shape
    if d == 0:
        return np.zeros((B, N, N))
    x = p[:, :, 0]                                               # (B, N)
    sq = x[:, :, None] - x[:, None, :]                           # (B, N, N)
    sq *= sq                                                     # 0 + d_0^2 == d_0^2 exactly
    for c in range(1, d):
        x = p[:, :, c]
        diff = x[:, :, None] - x[:, None, :]                     # (B, N, N)
        diff *= diff
        sq += diff
    return sq


#: :func:`proximity_adjacency` with ``method="auto"`` uses the k-d tree from this many followers on, for graphs
#: sparse enough (:data:`KDTREE_MAX_FRACTION`); measured in ``docs/channels-and-graphs.md``: slower at
#: N <= 64, 2-13x faster for sparse graphs at N = 256 and 1024, 2-3x slower for dense ones.
KDTREE_MIN_N = 256
#: ... and when the ball of radius r covers at most this fraction of the positions' bounding box (about the
#: fraction of pairs that are edges, :func:`pair_fraction`); the measured crossover is 0.1-0.2.
KDTREE_MAX_FRACTION = 0.1


def pair_fraction(positions: np.ndarray, radius: float) -> float:
    """:math:`\\max_b V_d r^d / \\prod_c \\max(\\mathrm{extent}_{bc}, r)`: the volume of the ball of radius
    :math:`r` over that of each env's bounding box (extents floored at :math:`r`), an estimate of the fraction
    of pairs within :math:`r` for spread-out positions; :math:`O(B N d)`."""
    p = np.asarray(positions, dtype=np.float64)                  # (B, N, d)
    d = p.shape[2]
    ball = math.pi ** (d / 2) / math.gamma(d / 2 + 1) * radius ** d
    box = np.prod(np.maximum(p.max(axis=1) - p.min(axis=1), radius), axis=-1)  # (B,)
    return float(np.max(ball / box)) if box.size else 0.0
#: The proximity methods: the same graph, bitwise.
PROXIMITY_METHODS = ("auto", "dense", "kdtree")


def proximity_adjacency(positions: np.ndarray, radius: float, base: np.ndarray | None = None,
                        method: str = "auto") -> np.ndarray:
    """:math:`a_{ij}(t) = \\bar a_{ij} 1\\{\\|p_i - p_j\\| \\le r\\}`, :math:`a_{ii} = 0`.

    Parameters
    ----------
    positions
        ``(B, N, d)`` follower positions :math:`p_i`.
    radius
        :math:`r > 0`.
    base
        :math:`\\bar a_{ij}`, ``(N, N)``; ``None``: all-to-all weights 1.
    method
        ``dense``: :func:`squared_distances` of every pair, :math:`O(B N^2 d)`; ``kdtree``: candidate pairs
        from ``scipy.spatial.cKDTree.query_pairs`` at :math:`r (1 + 10^{-9})` per env, then the same squared
        distance test on the candidates only (so the graph is bitwise the dense one, ties included); ``auto``:
        ``kdtree`` from :data:`KDTREE_MIN_N` followers on when :func:`pair_fraction` is at most
        :data:`KDTREE_MAX_FRACTION`, else ``dense``. The ``(B, N, N)`` result costs :math:`O(B N^2)` either way.

    Returns
    -------
    numpy.ndarray
        ``(B, N, N)`` float64 (symmetric when ``base`` is).
    """
    from petic_env.errors import check_choice

    r = check_radius(radius)
    method = check_choice(method, "proximity.method", PROXIMITY_METHODS)
    p = np.asarray(positions, dtype=np.float64)                  # (B, N, d)
    B, N, _ = p.shape
    abar = None if base is None else np.asarray(base, dtype=np.float64)  # None: all-to-all weights 1
    sparse = N >= KDTREE_MIN_N and pair_fraction(p, r) <= KDTREE_MAX_FRACTION
    if method == "dense" or (method == "auto" and not sparse):
        near = within_radius(squared_distances(p), r)           # (B, N, N)
        A = near.astype(np.float64) if abar is None else np.where(near, abar, 0.0)
        idx = np.arange(N)
        A[:, idx, idx] = 0.0
        return A
    from scipy.spatial import cKDTree

    A = np.zeros((B, N, N))
    for e in range(B):
        cand = cKDTree(p[e]).query_pairs(r * (1.0 + 1e-9), output_type="ndarray")  # (P, 2), i < j
        i, j = cand[:, 0], cand[:, 1]
        diff = p[e, i, 0] - p[e, j, 0]
        sq = diff * diff
        for c in range(1, p.shape[2]):
            diff = p[e, i, c] - p[e, j, c]
            sq += diff * diff                                     # the order of squared_distances
        keep = within_radius(sq, r)
        i, j = i[keep], j[keep]
        A[e, i, j] = 1.0 if abar is None else abar[i, j]
        A[e, j, i] = 1.0 if abar is None else abar[j, i]
    return A


def proximity_pinning(positions: np.ndarray, leader_position: np.ndarray, pinning: np.ndarray,
                      leader_radius: float | None = None) -> np.ndarray:
    """:math:`b_i(t) = \\bar b_i 1\\{\\|p_i - p_0\\| \\le r_0\\}`, or :math:`\\bar b_i` (fixed) when ``leader_radius``
    is ``None``.

    Parameters
    ----------
    positions
        ``(B, N, d)``.
    leader_position
        ``(B, d)`` :math:`p_0` (unused when fixed).
    pinning
        :math:`\\bar b_i`, ``(N,)``.
    leader_radius
        :math:`r_0 > 0` or ``None``.

    Returns
    -------
    numpy.ndarray
        ``(B, N)``.
    """
    p = np.asarray(positions, dtype=np.float64)                  # (B, N, d)
    b = np.asarray(pinning, dtype=np.float64)                    # (N,)
    if leader_radius is None:
        return np.broadcast_to(b, p.shape[:2]).copy()
    r0 = check_radius(leader_radius, "proximity.leader_radius")
    diff = p - np.asarray(leader_position, dtype=np.float64)[:, None, :]  # (B, N, d)
    return np.where(within_radius(np.einsum("bic,bic->bi", diff, diff), r0), b, 0.0)


if HAVE_NUMBA:
    from numba.extending import register_jitable

    register_jitable(within_radius)
