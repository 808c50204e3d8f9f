"""Lossy channels (petic_env/laws/channel.py, petic_env/graph_process.py: LossyChannel).

Oracles: the delivered fraction against 1 - p within 4 binomial standard errors, the documented draw order
rebuilt with explicit loops, a 3-agent effective bracket by hand, p = 0 against consensus_matrix, and a batch
of per-env generators against the envs alone.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from petic_env import ConfigError
from petic_env.graph_process import LossyChannel
from petic_env.impulse import consensus_bracket
from petic_env.laws.channel import (
    consensus_bracket_batched,
    delivered_counts,
    delivery_mask,
    delivery_masks,
    effective_consensus_matrices,
)
from petic_env.topology import consensus_matrix

# 3 followers: 1 hears the leader (b = 2) and 2 (a = 1); 2 hears 1 (0.5) and 3 (1.5); 3 hears 2 (3).
A3 = np.array([[0.0, 1.0, 0.0], [0.5, 0.0, 1.5], [0.0, 3.0, 0.0]])
B3 = np.array([2.0, 0.0, 0.0])


def _graph(N: int, rng: np.random.Generator, density: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    A = np.where(rng.random((N, N)) < density, rng.uniform(0.5, 2.0, (N, N)), 0.0)
    np.fill_diagonal(A, 0.0)
    b = np.where(rng.random(N) < 0.5, 1.0, 0.0)
    return A, b


@pytest.mark.parametrize("p", [0.1, 0.3])
def test_delivered_fraction_within_binomial_error(p):
    """Each of n messages is delivered with probability 1 - p independently, so the delivered count is
    Binomial(n, 1 - p): the fraction has mean 1 - p and standard error sqrt(p (1 - p) / n). Checked for the
    follower links and the leader links separately, each within 4 standard errors."""
    N, B = 16, 400
    fire = np.ones((B, N), dtype=bool)
    hears = ~np.eye(N, dtype=bool)
    pinned = np.ones(N, dtype=bool)
    links, leader = delivery_mask(np.random.default_rng(1), fire, hears, pinned, p)
    assert not links[:, np.arange(N), np.arange(N)].any()  # no self-messages
    for delivered, n in ((links.sum(), B * N * (N - 1)), (leader.sum(), B * N)):
        se = math.sqrt(p * (1 - p) / n)
        assert abs(delivered / n - (1 - p)) <= 4 * se, (delivered / n, 1 - p, se)


def test_lost_fraction_per_link_is_uniform():
    """Every single link (i, j) is lost with probability p: over B envs each link's delivered fraction is
    within 4 standard errors sqrt(p (1 - p) / B) of 1 - p (a mis-ordered draw would bias some links)."""
    N, B, p = 5, 4000, 0.3
    links, leader = delivery_mask(np.random.default_rng(2), np.ones((B, N), bool), ~np.eye(N, dtype=bool),
                                  np.ones(N, bool), p)
    se = math.sqrt(p * (1 - p) / B)
    frac = links.mean(axis=0)[~np.eye(N, dtype=bool)]
    assert np.all(np.abs(frac - (1 - p)) <= 4 * se), frac
    assert np.all(np.abs(leader.mean(axis=0) - (1 - p)) <= 4 * se)


def test_draw_order_is_the_documented_one():
    """Rebuild the mask with loops: env b, receiver i (firing only), then the leader (if pinned), then
    followers j ascending (if heard), each taking the next uniform of one rng.random(n) call."""
    rng = np.random.default_rng(3)
    N, B, p = 6, 4, 0.4
    A, b = _graph(N, rng)
    fire = rng.random((B, N)) < 0.6
    links, leader = delivery_mask(np.random.default_rng(7), fire, A > 0, b > 0, p)
    n = int(sum(fire[e, i] * ((b[i] > 0) + (A[i] > 0).sum()) for e in range(B) for i in range(N)))
    u = iter(np.random.default_rng(7).random(n))
    want_links, want_leader = np.zeros((B, N, N), bool), np.zeros((B, N), bool)
    for e in range(B):
        for i in range(N):
            if not fire[e, i]:
                continue
            if b[i] > 0:
                want_leader[e, i] = next(u) >= p
            for j in range(N):
                if A[i, j] > 0:
                    want_links[e, i, j] = next(u) >= p
    assert next(u, None) is None
    np.testing.assert_array_equal(links, want_links)
    np.testing.assert_array_equal(leader, want_leader)


def test_only_firing_receivers_draw():
    """The generator advances by exactly the number of messages to firing receivers, whatever p."""
    fire = np.array([[True, False, True]])
    rng = np.random.default_rng(4)
    delivery_mask(rng, fire, A3 > 0, B3 > 0, 0.25)  # messages: follower 0 -> 2 (leader, 1), follower 2 -> 1
    ref = np.random.default_rng(4)
    ref.random(3)
    assert rng.random() == ref.random()
    links, leader = delivery_mask(np.random.default_rng(5), np.zeros((2, 3), bool), A3 > 0, B3 > 0, 0.5)
    assert not links.any() and not leader.any()


def test_same_state_same_mask_and_coupling_in_p():
    """Same generator state -> same mask; from one seed a message lost at p is lost at every p' > p."""
    rng = np.random.default_rng(6)
    A, b = _graph(10, rng, 0.7)
    fire = rng.random((8, 10)) < 0.7
    m1 = delivery_mask(np.random.default_rng(9), fire, A > 0, b > 0, 0.1)
    m1b = delivery_mask(np.random.default_rng(9), fire, A > 0, b > 0, 0.1)
    m3 = delivery_mask(np.random.default_rng(9), fire, A > 0, b > 0, 0.3)
    for x, y, z in zip(m1, m1b, m3, strict=True):
        np.testing.assert_array_equal(x, y)
        assert np.all(z <= x) and (x.sum() > z.sum())


def test_p_zero_delivers_everything():
    """p = 0: every message of a firing follower arrives and H is L + B; rows of non-firing followers are 0."""
    rng = np.random.default_rng(8)
    A, b = _graph(7, rng)
    fire = np.ones((3, 7), dtype=bool)
    fire[1, [2, 5]] = False
    links, leader = delivery_mask(rng, fire, A > 0, b > 0, 0.0)
    np.testing.assert_array_equal(links, fire[:, :, None] & (A > 0)[None])
    np.testing.assert_array_equal(leader, fire & (b > 0)[None])
    H = effective_consensus_matrices(A, b, links, leader)
    full = consensus_matrix(A, b)
    np.testing.assert_allclose(H[0], full, rtol=0, atol=1e-15)
    np.testing.assert_allclose(H[2], full, rtol=0, atol=1e-15)
    keep = np.ones(7, bool)
    keep[[2, 5]] = False
    np.testing.assert_allclose(H[1][keep], full[keep], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(H[1][~keep], 0.0)


def test_effective_bracket_by_hand():
    """3 followers, y = (1, 4, -2) (m = 1), all firing. Lost: 2's message from 3 (delta_23 = 0) and the
    leader's to 1 (delta_10 = 0). By hand:
    e_1 = 1 * (1 - 4) + 2 * 0 * 1            = -3
    e_2 = 0.5 * (4 - 1) + 1.5 * 0 * (4 + 2)  = 1.5
    e_3 = 3 * (-2 - 4)                       = -18
    (lossless: e = (-3 + 2, 1.5 + 9, -18) = (-1, 10.5, -18))."""
    y = np.array([[[1.0], [4.0], [-2.0]]])                     # (1, 3, 1)
    links = np.array([[[False, True, False], [True, False, False], [False, True, False]]])
    leader = np.array([[False, False, False]])
    H = effective_consensus_matrices(A3, B3, links, leader)
    H_unpinned = effective_consensus_matrices(A3, B3, links, np.array([[False, True, True]]))
    np.testing.assert_array_equal(H, H_unpinned)               # 2 and 3 are not pinned: no term either way
    np.testing.assert_allclose(consensus_bracket_batched(y, H)[0, :, 0], [-3.0, 1.5, -18.0], rtol=1e-15)
    full = np.ones((1, 3, 3), bool), np.ones((1, 3), bool)
    H_full = effective_consensus_matrices(A3, B3, *full)
    np.testing.assert_allclose(consensus_bracket_batched(y, H_full)[0, :, 0], [-1.0, 10.5, -18.0], rtol=1e-15)
    np.testing.assert_array_equal(delivered_counts(links, leader), [[1, 1, 1]])


def test_batched_bracket_is_the_fixed_one_per_env():
    rng = np.random.default_rng(10)
    H = rng.normal(size=(4, 5, 5))
    y = rng.normal(size=(4, 5, 3))
    got = consensus_bracket_batched(y, H)
    for e in range(4):
        np.testing.assert_allclose(got[e], consensus_bracket(y[e:e + 1], H[e])[0], rtol=1e-13, atol=1e-14)


def test_batch_of_generators_equals_single_envs():
    """delivery_masks(rngs) row b == delivery_mask(rngs[b]) on env b alone, for generators seeded alike."""
    rng = np.random.default_rng(11)
    A, b = _graph(9, rng, 0.6)
    fire = rng.random((5, 9)) < 0.5
    seeds = [21, 22, 23, 24, 25]
    links, leader = delivery_masks([np.random.default_rng(s) for s in seeds], fire, A > 0, b > 0, 0.3)
    for e, s in enumerate(seeds):
        l1, ld1 = delivery_mask(np.random.default_rng(s), fire[e:e + 1], A > 0, b > 0, 0.3)
        np.testing.assert_array_equal(links[e], l1[0])
        np.testing.assert_array_equal(leader[e], ld1[0])


def test_time_varying_graph_per_env():
    """hears (B, N, N) / pinned (B, N): env b's messages are those of its own graph."""
    rng = np.random.default_rng(12)
    graphs = [_graph(6, rng) for _ in range(3)]
    A = np.stack([g[0] for g in graphs])
    b = np.stack([g[1] for g in graphs])
    fire = np.ones((3, 6), bool)
    ch = LossyChannel(graphs[0][0], graphs[0][1], 0.0)
    links, leader = ch.draw(rng, fire, A, b)
    np.testing.assert_array_equal(links, A > 0)
    np.testing.assert_array_equal(leader, b > 0)
    H = ch.consensus_matrices(links, leader, A, b)
    for e in range(3):
        np.testing.assert_allclose(H[e], consensus_matrix(A[e], b[e]), rtol=0, atol=1e-15)


def test_lossy_channel_config():
    ch = LossyChannel(A3.tolist(), B3.tolist(), 0.2)
    assert ch.N == 3 and ch.packet_loss == 0.2
    fire = np.ones((2, 3), bool)
    a = ch.draw([np.random.default_rng(1), np.random.default_rng(2)], fire)
    b = delivery_masks([np.random.default_rng(1), np.random.default_rng(2)], fire, A3 > 0, B3 > 0, 0.2)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


@pytest.mark.parametrize("p", [1.0, -0.1, 1.5, float("nan"), "0.1", True])
def test_packet_loss_out_of_range(p):
    with pytest.raises(ConfigError) as info:
        LossyChannel(A3, B3, p)
    assert info.value.field == "packet_loss"
    with pytest.raises(ConfigError) as info:
        delivery_mask(np.random.default_rng(0), np.ones((1, 3), bool), A3 > 0, B3 > 0, p)
    assert info.value.field == "packet_loss"


def test_shape_errors():
    with pytest.raises(ConfigError):
        delivery_mask(np.random.default_rng(0), np.ones((1, 4), bool), A3 > 0, B3 > 0, 0.1)
    with pytest.raises(ConfigError) as info:
        delivery_masks([np.random.default_rng(0)], np.ones((2, 3), bool), A3 > 0, B3 > 0, 0.1)
    assert info.value.field == "rngs"
