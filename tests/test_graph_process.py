"""Markov switching topologies and proximity graphs (petic_env/laws/graph.py, petic_env/graph_process.py).

Oracles: occupation frequencies of seeded chains against the stationary distribution within 4 standard errors
of the Markov chain CLT (exact asymptotic variance, checked against the two-state closed form), one-step
transition counts against Pi within 4 martingale standard errors, and proximity graphs against a double loop
over pairs, ties at exactly r included.
"""

from __future__ import annotations

import numpy as np
import pytest

from petic_env import ConfigError
from petic_env.graph_process import MarkovSwitching, ProximityGraph, SwitchingState, uniforms
from petic_env.laws import graph as law
from petic_env.topology import consensus_matrix, has_spanning_tree

PI3 = np.array([[0.6, 0.3, 0.1],
                [0.2, 0.5, 0.3],
                [0.4, 0.0, 0.6]])
# a path leader -> 1 -> 2 -> 3 (0-based 0, 1, 2), split into graphs none of which has a spanning tree
PATH_A = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
PATH_B = np.array([1.5, 0.0, 0.0])
SPLIT_A = np.stack([np.zeros((3, 3)), np.diag([1.0, 0.0], -1), np.diag([0.0, 2.0], -1)])  # (3, 3, 3)
SPLIT_B = np.array([[1.5, 0, 0], [0, 0, 0], [0, 0, 0]], dtype=float)


def _switching(transition: np.ndarray = PI3, **kw) -> MarkovSwitching:
    return MarkovSwitching(SPLIT_A, SPLIT_B, transition, **kw)


# ---------------------------------------------------------------------- transition matrix and chain laws
@pytest.mark.parametrize("Pi", [
    [[0.5, 0.5]],                          # not square
    [[0.5, 0.6], [0.5, 0.5]],              # row sums to 1.1
    [[1.2, -0.2], [0.5, 0.5]],             # negative entry
    [[0.5, 0.5 + 2e-9], [0.5, 0.5]],       # off by more than 1e-9
    [[float("nan"), 1.0], [0.5, 0.5]],
])
def test_transition_refused(Pi):
    with pytest.raises(ConfigError) as info:
        law.check_transition(Pi)
    assert info.value.field == "switching.transition"


def test_transition_shape_must_match_graphs_and_tolerance():
    law.check_transition([[0.5, 0.5 + 5e-10], [0.5, 0.5]])  # within 1e-9
    with pytest.raises(ConfigError) as info:
        _switching(np.eye(2))
    assert info.value.field == "switching.transition"


def test_stationary_distribution_solves_pi_Pi_eq_pi():
    pi = law.stationary_distribution(PI3)
    np.testing.assert_allclose(pi @ PI3, pi, atol=1e-14)
    assert abs(pi.sum() - 1) < 1e-14 and np.all(pi > 0)
    with pytest.raises(ConfigError) as info:  # two closed classes
        law.stationary_distribution(np.eye(2))
    assert info.value.field == "switching.transition"


@pytest.mark.parametrize("a,b", [(0.3, 0.1), (0.9, 0.8), (0.05, 0.5)])
def test_occupation_variance_two_state_closed_form(a, b):
    """Pi = [[1-a, a], [b, 1-b]]: sigma^2 = pi_0 pi_1 (1 + lambda) / (1 - lambda), lambda = 1 - a - b."""
    Pi = np.array([[1 - a, a], [b, 1 - b]])
    lam = 1 - a - b
    pi1 = a / (a + b)
    want = pi1 * (1 - pi1) * (1 + lam) / (1 - lam)
    np.testing.assert_allclose(law.occupation_variance(Pi), [want, want], rtol=1e-12)


def test_occupation_variance_against_the_series():
    """sigma_k^2 = pi_k (1 - pi_k) + 2 pi_k sum_{t>=1} ((Pi^t)_kk - pi_k), the series summed directly."""
    pi = law.stationary_distribution(PI3)
    acc, P = np.zeros(3), np.eye(3)
    for _ in range(400):
        P = P @ PI3
        acc += np.diag(P) - pi
    np.testing.assert_allclose(law.occupation_variance(PI3), pi * (1 - pi) + 2 * pi * acc, rtol=1e-10)


def test_next_state_skips_zero_probability_states():
    cum = law.cumulative_rows(np.array([0.5, 0.0, 0.5]))
    u = np.array([0.0, 0.25, 0.4999, 0.5, 0.75, np.nextafter(1.0, 0.0)])
    np.testing.assert_array_equal(law.next_state(u, np.broadcast_to(cum, (6, 3))), [0, 0, 0, 2, 2, 2])


def _run_chain(sw: MarkovSwitching, B: int, T: int, seed: int) -> np.ndarray:
    """``(T, B)`` graph indices of B chains of T periods, started from ``sw.initial`` (stationary)."""
    rng = np.random.default_rng(seed)
    state = SwitchingState(sw, rng, B)
    path = np.empty((T, B), dtype=np.int64)
    path[0] = state.index
    for s in range(1, T):
        path[s] = state.step(rng)
    return path


def test_occupation_frequencies_match_stationary_distribution():
    """B independent stationary chains of T periods: n = B T periods in all, Var(pi_hat_k) = sigma_k^2 / n
    (law.occupation_variance, up to O(1/T) for finite chains); each |pi_hat_k - pi_k| <= 4 sigma_k / sqrt(n)."""
    sw = _switching()
    B, T = 200, 1000
    path = _run_chain(sw, B, T, seed=1)
    n = B * T
    freq = np.bincount(path.ravel(), minlength=3) / n
    se = np.sqrt(law.occupation_variance(PI3) / n)
    assert np.all(np.abs(freq - sw.stationary) <= 4 * se), (freq, sw.stationary, se)


def test_one_long_chain_occupation():
    """One chain of 20,000 periods started in graph 2 (the CLT does not depend on the start)."""
    sw = _switching(initial=[0.0, 0.0, 1.0])
    path = _run_chain(sw, 1, 20_000, seed=2)[:, 0]
    assert path[0] == 2
    freq = np.bincount(path, minlength=3) / path.size
    se = np.sqrt(law.occupation_variance(PI3) / path.size)
    assert np.all(np.abs(freq - sw.stationary) <= 4 * se), (freq, sw.stationary, se)


def test_transition_counts_match_Pi():
    """n_kl - Pi_kl n_k is a martingale with predictable variance Pi_kl (1 - Pi_kl) n_k (n_k: visits to k
    followed by a step), so n_kl / n_k has standard error sqrt(Pi_kl (1 - Pi_kl) / n_k). Forbidden moves
    (Pi_kl = 0) never happen."""
    path = _run_chain(_switching(), 200, 500, seed=3)
    counts = np.zeros((3, 3))
    np.add.at(counts, (path[:-1].ravel(), path[1:].ravel()), 1)
    n_k = counts.sum(axis=1, keepdims=True)
    se = np.sqrt(PI3 * (1 - PI3) / n_k)
    assert np.all(np.abs(counts / n_k - PI3) <= 4 * se), counts / n_k
    assert counts[2, 1] == 0


def test_batch_of_generators_equals_single_chains():
    """A batch with one generator per env equals each chain run alone from a generator seeded alike."""
    sw = _switching()
    seeds = [5, 6, 7, 8]
    batch_rngs = [np.random.default_rng(s) for s in seeds]
    batch = SwitchingState(sw, batch_rngs)
    single_rngs = [np.random.default_rng(s) for s in seeds]
    singles = [SwitchingState(sw, r, 1) for r in single_rngs]
    np.testing.assert_array_equal(batch.index, [s.index[0] for s in singles])
    for _ in range(50):
        batch.step(batch_rngs)
        for s, r in zip(singles, single_rngs, strict=True):
            s.step(r)
        np.testing.assert_array_equal(batch.index, [s.index[0] for s in singles])
    H = batch.consensus_matrices()
    for e, s in enumerate(singles):
        A, b = s.graphs()
        np.testing.assert_array_equal(H[e], consensus_matrix(A[0], b[0]))


def test_reset_and_step_masks():
    sw = _switching(initial=[1.0, 0.0, 0.0])
    rng = np.random.default_rng(9)
    state = SwitchingState(sw, rng, 6)
    np.testing.assert_array_equal(state.index, 0)
    state.step(rng)
    before = state.index.copy()
    mask = np.array([True, False, True, False, False, False])
    state.step([np.random.default_rng(1), np.random.default_rng(2)], mask)
    np.testing.assert_array_equal(state.index[~mask], before[~mask])
    state.reset(rng, mask)
    np.testing.assert_array_equal(state.index[mask], 0)
    # the whole batch's generators with a mask: only the masked envs' generators draw
    full = [np.random.default_rng(40 + e) for e in range(6)]
    state.step(full, mask)
    ref = np.random.default_rng(41)
    assert full[1].random() == ref.random()  # env 1 (unmasked) did not draw
    np.testing.assert_array_equal(state.index[mask], sw.next_index([np.random.default_rng(40),
                                                                    np.random.default_rng(42)], [0, 0]))
    with pytest.raises(ConfigError) as info:
        uniforms([rng], 2)
    assert info.value.field == "rngs"


def test_uniforms_one_generator_per_env_is_random_of_one():
    a = uniforms([np.random.default_rng(3)], 1)
    b = np.random.default_rng(3).random(1)
    np.testing.assert_array_equal(a, b)


# ---------------------------------------------------------------------- joint connectivity and splitting
def test_jointly_connected():
    assert not any(has_spanning_tree(SPLIT_A[k], SPLIT_B[k]) for k in range(3))
    assert law.jointly_connected(SPLIT_A, SPLIT_B)
    with pytest.raises(ConfigError) as info:
        law.jointly_connected(SPLIT_A[:2], SPLIT_B[:2])  # nobody carries 2 -> 3
    assert info.value.field == "switching.graphs" and "[2]" in str(info.value)
    assert not law.jointly_connected(SPLIT_A[:2], SPLIT_B[:2], raise_error=False)
    with pytest.raises(ConfigError) as info:
        MarkovSwitching(SPLIT_A[:2], SPLIT_B[:2], [[0.5, 0.5], [0.5, 0.5]])
    assert info.value.field == "switching.graphs"
    MarkovSwitching(SPLIT_A[:2], SPLIT_B[:2], [[0.5, 0.5], [0.5, 0.5]], require_joint=False)


@pytest.mark.parametrize("drop", [0.0, 0.5, 0.8, 1.0])
def test_random_switching_union_is_the_graph(drop):
    rng = np.random.default_rng(4)
    N = 8
    A = np.where(rng.random((N, N)) < 0.4, rng.uniform(0.5, 2, (N, N)), 0.0)
    np.fill_diagonal(A, 0.0)
    A[np.arange(1, N), np.arange(N - 1)] = 1.0  # a path from follower 0, pinned: a spanning tree
    b = np.zeros(N)
    b[0] = 2.0
    As, bs = law.random_switching(A, b, 4, np.random.default_rng(5), drop=drop)
    assert As.shape == (4, N, N) and bs.shape == (4, N)
    U, ub = law.union_graph(As, bs)
    np.testing.assert_array_equal(U, A)
    np.testing.assert_array_equal(ub, b)
    assert np.all((As == 0) | (As == A[None])) and np.all((bs == 0) | (bs == b[None]))
    assert law.jointly_connected(As, bs)
    if drop == 1.0:  # a partition: every edge in exactly one subgraph
        np.testing.assert_array_equal((As > 0).sum(axis=0), (A > 0).astype(int))
    if drop >= 0.8:
        assert not np.all(has_spanning_tree(As, bs))
    same = law.random_switching(A, b, 4, np.random.default_rng(5), drop=drop)
    np.testing.assert_array_equal(same[0], As)


def test_sticky_transition():
    Pi = law.sticky_transition(4, 0.7)
    law.check_transition(Pi, 4)
    np.testing.assert_allclose(np.diag(Pi), 0.7)
    np.testing.assert_allclose(law.stationary_distribution(Pi), 0.25)
    np.testing.assert_array_equal(law.sticky_transition(1, 0.3), [[1.0]])


def test_switching_config_validation_and_lookup():
    sw = _switching()
    assert sw.K == 3 and sw.N == 3
    np.testing.assert_allclose(sw.stationary @ PI3, sw.stationary, atol=1e-14)
    idx = np.array([2, 0, 1, 2])
    H = sw.consensus_matrices(idx)
    for e, k in enumerate(idx):
        np.testing.assert_array_equal(H[e], consensus_matrix(SPLIT_A[k], SPLIT_B[k]))
    for bad in ([0.5, 0.5], [0.5, 0.6, -0.1], [0.2, 0.2, 0.2]):
        with pytest.raises(ConfigError) as info:
            _switching(initial=bad)
        assert info.value.field == "switching.initial"
    with pytest.raises(ConfigError) as info:
        MarkovSwitching(SPLIT_A, SPLIT_B[:2], PI3)
    assert info.value.field == "switching.graphs"
    with pytest.raises(ConfigError) as info:  # reducible chain and no initial distribution
        _switching(np.eye(3))
    assert info.value.field == "switching.initial"


# ---------------------------------------------------------------------- proximity
def _loop_adjacency(p: np.ndarray, r: float, base: np.ndarray | None) -> np.ndarray:
    """The oracle: a double loop over pairs with Python floats."""
    B, N, d = p.shape
    A = np.zeros((B, N, N))
    for e in range(B):
        for i in range(N):
            for j in range(N):
                if i == j:
                    continue
                sq = sum((float(p[e, i, c]) - float(p[e, j, c])) ** 2 for c in range(d))
                if sq <= r * r:
                    A[e, i, j] = 1.0 if base is None else base[i, j]
    return A


@pytest.mark.parametrize("d", [1, 2, 3])
def test_proximity_against_double_loop(d):
    rng = np.random.default_rng(10 + d)
    p = rng.uniform(-1, 1, (3, 12, d))
    base = rng.uniform(0.5, 2.0, (12, 12))
    for r in (0.3, 0.7, 1.5):
        np.testing.assert_array_equal(law.proximity_adjacency(p, r, base), _loop_adjacency(p, r, base))
        np.testing.assert_array_equal(law.proximity_adjacency(p, r), _loop_adjacency(p, r, None))


def test_proximity_ties_at_exactly_r():
    """Integer positions, r = 5: distances (3, 4) and (5, 0) are exactly 5 and connected; (4, 4) is not."""
    rng = np.random.default_rng(20)
    p = rng.integers(0, 7, (4, 15, 2)).astype(float)
    p[:, 0] = [0.0, 0.0]
    p[:, 1] = [3.0, 4.0]
    p[:, 2] = [5.0, 0.0]
    p[:, 3] = [-4.0, -4.0]
    A = law.proximity_adjacency(p, 5.0)
    np.testing.assert_array_equal(A, _loop_adjacency(p, 5.0, None))
    assert np.all(A[:, 0, 1] == 1) and np.all(A[:, 0, 2] == 1) and np.all(A[:, 0, 3] == 0)
    sq = law.squared_distances(p)
    assert np.sum(sq == 25.0) > 4 * 2 * 2  # ties beyond the planted ones


@pytest.mark.parametrize("grid,r", [(None, 0.08), (1.0, 5.0), (0.1, 0.3), (0.1, 0.7)])
def test_proximity_kdtree_is_the_dense_graph_bitwise(grid, r):
    """The k-d tree path (candidates, then the same squared test) == the dense path, ties included (integer
    grid: exact ties; 0.1-grid: squared distances within round-off of r^2, checked present)."""
    rng = np.random.default_rng(23)
    p = rng.random((2, 300, 3)) if grid is None else rng.integers(0, 12, (2, 300, 3)) * grid
    base = rng.uniform(0.5, 2.0, (300, 300))
    dense = law.proximity_adjacency(p, r, base, method="dense")
    np.testing.assert_array_equal(law.proximity_adjacency(p, r, base, method="kdtree"), dense)
    np.testing.assert_array_equal(law.proximity_adjacency(p, r, base), dense)  # auto: N = 300 >= 256
    assert dense.any()
    if grid is not None:
        assert np.any(np.abs(law.squared_distances(p) - r * r) < 1e-12)
    g = ProximityGraph(r, np.ones(300), base, method="kdtree")
    np.testing.assert_array_equal(g.graphs(p)[0], dense)
    with pytest.raises(ConfigError) as info:
        ProximityGraph(r, np.ones(300), method="ball")
    assert info.value.field == "proximity.method"


def test_pair_fraction_estimates_the_edge_fraction():
    """Uniform points in the unit square: the fraction of pairs within r is pi r^2 less a border loss of
    about 8 r / (3 pi) of it; pair_fraction gives pi r^2 / box, within 15 % of the measured fraction."""
    rng = np.random.default_rng(24)
    p = rng.random((1, 1500, 2))
    r = 0.05
    A = law.proximity_adjacency(p, r, method="dense")
    measured = A.sum() / (1500 * 1499)
    est = law.pair_fraction(p, r)
    assert abs(est - np.pi * r * r) < 0.01 * np.pi * r * r  # the box is ~ the unit square
    assert abs(est - measured) < 0.15 * measured
    assert law.pair_fraction(np.zeros((2, 5, 3)), 1.0) == pytest.approx(4 / 3 * np.pi)  # extents floored at r


def test_proximity_symmetric_and_no_self_loops():
    rng = np.random.default_rng(21)
    p = rng.normal(size=(5, 10, 2))
    S = rng.uniform(0.5, 1.5, (10, 10))
    S = S + S.T
    for base in (None, S):
        A = law.proximity_adjacency(p, 1.0, base)
        np.testing.assert_array_equal(A, np.swapaxes(A, 1, 2))
        np.testing.assert_array_equal(A[:, np.arange(10), np.arange(10)], 0.0)


def test_proximity_leader_link():
    """Fixed by default (b(t) = bbar whatever the distances); with r_0, against the loop."""
    rng = np.random.default_rng(22)
    p = rng.uniform(-2, 2, (3, 6, 2))
    p0 = rng.uniform(-2, 2, (3, 2))
    bbar = np.array([1.0, 0.0, 2.0, 0.5, 0.0, 1.0])
    g = ProximityGraph(0.8, bbar)
    A, b = g.graphs(p)
    np.testing.assert_array_equal(b, np.broadcast_to(bbar, (3, 6)))
    r0 = 1.5
    _, b0 = ProximityGraph(0.8, bbar, leader_radius=r0).graphs(p, p0)
    want = np.array([[bbar[i] if sum((p[e, i] - p0[e]) ** 2) <= r0 * r0 else 0.0 for i in range(6)]
                     for e in range(3)])
    np.testing.assert_array_equal(b0, want)
    H = g.consensus_matrices(p)
    for e in range(3):
        np.testing.assert_allclose(H[e], consensus_matrix(A[e], b[e]), rtol=0, atol=1e-15)
    with pytest.raises(ConfigError) as info:
        ProximityGraph(0.8, bbar, leader_radius=r0).graphs(p)
    assert info.value.field == "leader_position"


@pytest.mark.parametrize("r", [0.0, -1.0, float("nan"), float("inf"), "1"])
def test_proximity_radius_refused(r):
    with pytest.raises(ConfigError) as info:
        ProximityGraph(r, [1.0, 0.0])
    assert info.value.field == "proximity.radius"
    with pytest.raises(ConfigError) as info:
        law.proximity_adjacency(np.zeros((1, 2, 2)), r)
    assert info.value.field == "proximity.radius"
    with pytest.raises(ConfigError) as info:
        ProximityGraph(1.0, [1.0, 0.0], leader_radius=r)
    assert info.value.field == "proximity.leader_radius"


# ---------------------------------------------------------------------- the documented env-step sketch
def test_env_step_sketch_on_the_paper_graph(uav_ugv):
    """docs/channels-and-graphs.md's step on the UAV-UGV scenario: with one graph (K = 1) and p = 0 it is
    impulse_basis with the fixed L + B for the firing followers; with loss and switching it runs per env."""
    from petic_env.graph_process import LossyChannel
    from petic_env.impulse import impulse_basis
    from petic_env.laws.channel import consensus_bracket_batched
    from petic_env.virtual_state import VirtualSpace

    sc = uav_ugv
    space = VirtualSpace([f.Phi for f in sc.followers], [f.Theta for f in sc.followers])
    N, m, B = space.N, space.m, 5
    rng = np.random.default_rng(30)
    y_hat = rng.normal(size=(B, N, m))
    fire = np.ones((B, N), dtype=bool)
    rngs = [np.random.default_rng(s) for s in range(B)]

    sw = MarkovSwitching(sc.adjacency[None], sc.pinning[None], [[1.0]])
    state = SwitchingState(sw, rngs)
    channel = LossyChannel(sc.adjacency, sc.pinning, 0.0)
    state.step(rngs)
    A, b = state.graphs()
    links, leader = channel.draw(rngs, fire, A, b)
    H = channel.consensus_matrices(links, leader, A, b)
    u = space.from_virtual(consensus_bracket_batched(y_hat, H))
    np.testing.assert_allclose(u, impulse_basis(space, y_hat, consensus_matrix(sc.adjacency, sc.pinning)),
                               rtol=1e-13, atol=1e-13)

    As, bs = law.random_switching(sc.adjacency, sc.pinning, 3, np.random.default_rng(31), drop=0.6)
    state = SwitchingState(MarkovSwitching(As, bs, law.sticky_transition(3, 0.7)), rngs)
    channel = LossyChannel(sc.adjacency, sc.pinning, 0.3)
    for _ in range(10):
        state.step(rngs)
        A, b = state.graphs()
        links, leader = channel.draw(rngs, fire, A, b)
        assert not (links & ~(A > 0)).any() and not (leader & ~(b > 0)).any()  # only existing messages
        H = channel.consensus_matrices(links, leader, A, b)
        u = space.from_virtual(consensus_bracket_batched(y_hat, H))
        assert u.shape == (B, sum(space.dims)) and np.all(np.isfinite(u))
