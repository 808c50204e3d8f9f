"""Energy-weighted topology (section II-B): Laplacian, the printed H = -L + B and the
energy weights e^{-alpha tau_i(t)} (petic_env/topology.py)."""

from __future__ import annotations

import numpy as np
import pytest

from petic_env import ConfigError
from petic_env.topology import (
    consensus_matrix,
    edge_weights,
    energy_consumption,
    graph_from_paper_H,
    laplacian,
    paper_H,
    pinning_matrix,
)

PRINTED_H = np.array([[1, 0, 0, 0],
                      [1, -1, 1, 0],
                      [1, 0, -2, 1],
                      [0, 0, 1, -1]], dtype=float)


def test_graph_from_printed_H():
    """Off-diagonals of H are a_ij; b_i = H_ii + sum_j a_ij. By hand for the printed H:
    follower 2 hears 1 and 3, follower 3 hears 1 and 4, follower 4 hears 3; b = (1, 1, 0, 0)."""
    A, b = graph_from_paper_H(PRINTED_H)
    expected_A = np.array([[0, 0, 0, 0],
                           [1, 0, 1, 0],
                           [1, 0, 0, 1],
                           [0, 0, 1, 0]], dtype=float)
    np.testing.assert_array_equal(A, expected_A)
    np.testing.assert_array_equal(b, [1, 1, 0, 0])
    np.testing.assert_array_equal(paper_H(A, b), PRINTED_H)


def test_builtin_graph_is_the_printed_one(uav_ugv):
    np.testing.assert_array_equal(paper_H(uav_ugv.adjacency, uav_ugv.pinning), PRINTED_H)


def test_laplacian_and_consensus_matrix_by_hand():
    A = np.array([[0.0, 2.0, 0.0], [0.5, 0.0, 1.0], [0.0, 3.0, 0.0]])
    b = np.array([1.0, 0.0, 0.25])
    L = np.array([[2.0, -2.0, 0.0], [-0.5, 1.5, -1.0], [0.0, -3.0, 3.0]])
    np.testing.assert_array_equal(laplacian(A), L)
    np.testing.assert_array_equal(laplacian(A).sum(axis=1), 0.0)
    np.testing.assert_array_equal(pinning_matrix(b), np.diag(b))
    np.testing.assert_array_equal(consensus_matrix(A, b), L + np.diag(b))
    np.testing.assert_array_equal(paper_H(A, b), -L + np.diag(b))
    A2, b2 = graph_from_paper_H(paper_H(A, b))
    np.testing.assert_array_equal(A2, A)
    np.testing.assert_allclose(b2, b, atol=1e-15)


@pytest.mark.parametrize("H", [
    [[1.0, -1.0], [0.0, 1.0]],   # negative off-diagonal
    [[-3.0, 1.0], [0.0, 1.0]],   # b_1 = -3 + 1 < 0
    [[1.0, 0.0, 0.0]],            # not square
])
def test_invalid_H(H):
    with pytest.raises(ConfigError) as info:
        graph_from_paper_H(np.array(H))
    assert info.value.field == "H"


def test_energy_consumption_linear_in_time():
    """tau_i(t) = tau + beta_i t, scalar t -> (N,), batch t -> (B, N)."""
    beta = np.array([0.005, 0.0047, 0.0])
    np.testing.assert_allclose(energy_consumption(2.0, 0.003, beta), 0.003 + 2.0 * beta, rtol=1e-15)
    t = np.array([0.0, 1.0, 10.0])
    tau = energy_consumption(t, 0.1, beta)
    assert tau.shape == (3, 3)
    np.testing.assert_allclose(tau, 0.1 + t[:, None] * beta[None, :], rtol=1e-15)


def test_energy_consumption_per_update():
    """tau_i(t) = tau + beta_i t + c n_i(t); updates are ignored when c = 0."""
    beta = np.array([0.5, 1.0])
    t = np.array([0.2, 0.4])
    n = np.array([[1, 3], [0, 2]])
    np.testing.assert_allclose(energy_consumption(t, 0.1, beta, n, 0.25),
                               0.1 + t[:, None] * beta + 0.25 * n, rtol=1e-15)
    np.testing.assert_array_equal(energy_consumption(t, 0.1, beta, n, 0.0), energy_consumption(t, 0.1, beta))


def test_edge_weights_decrease_with_consumption():
    """e^{-alpha tau}: 1 at tau = 0 (static graph, Remark 1.1), decreasing, -> 0 as tau -> inf."""
    tau = np.array([0.0, 0.5, 1.0, 50.0])
    w = edge_weights(2.0, tau)
    np.testing.assert_allclose(w, np.exp(-2.0 * tau), rtol=1e-15)
    assert w[0] == 1.0 and np.all(np.diff(w) < 0) and w[-1] < 1e-40


# ---------------------------------------------------------------------- batched graphs (issue 23)
def test_consensus_matrices_batched_equals_single():
    """consensus_matrices on a (B, N, N) stack == consensus_matrix per graph; (N,) pinning broadcasts."""
    from petic_env.topology import consensus_matrices

    rng = np.random.default_rng(0)
    A = np.where(rng.random((4, 5, 5)) < 0.5, rng.uniform(0.1, 2.0, (4, 5, 5)), 0.0)
    b = rng.uniform(0.0, 1.0, (4, 5))
    H = consensus_matrices(A, b)
    assert H.shape == (4, 5, 5)
    for k in range(4):
        np.testing.assert_allclose(H[k], consensus_matrix(A[k], b[k]), rtol=0, atol=1e-15)
    np.testing.assert_allclose(consensus_matrices(A, b[0])[2], consensus_matrix(A[2], b[0]), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(consensus_matrices(A[0], b[0]), consensus_matrix(A[0], b[0]))


def test_leader_reachable_by_hand():
    """Path leader -> 0 -> 1 -> 2 (i hears i - 1); cutting 1 -> 2 leaves follower 2 unreached; a batch."""
    from petic_env.topology import has_spanning_tree, leader_reachable

    A = np.diag([1.0, 1.0], -1)                  # A[1, 0] = A[2, 1] = 1
    b = np.array([1.0, 0.0, 0.0])
    cut = A.copy()
    cut[2, 1] = 0.0
    np.testing.assert_array_equal(leader_reachable(A, b), [True, True, True])
    np.testing.assert_array_equal(leader_reachable(cut, b), [True, True, False])
    np.testing.assert_array_equal(leader_reachable(A.T, b), [True, False, False])  # edges the wrong way
    np.testing.assert_array_equal(has_spanning_tree(np.stack([A, cut, A]), np.stack([b, b, 0 * b])),
                                  [True, False, False])
    assert has_spanning_tree(A, b) is True


def test_leader_reachable_agrees_with_theory(uav_ugv):
    from petic_env.theory import unreachable_followers
    from petic_env.topology import has_spanning_tree

    assert has_spanning_tree(uav_ugv.adjacency, uav_ugv.pinning) == (unreachable_followers(uav_ugv) == [])
