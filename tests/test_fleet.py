"""Fleet scenarios (petic_env/scenarios/fleet.py) and the structured certificate (synthesis.synthesize_uniform).

Oracles: the paper's printed UGV maps, binomial bounds on the type counts, an independent BFS for
the leader's reach, the edge count of the construction, the brute-force Rayleigh quotient of
theory.py's literal formulas for its block-wise fast path, and theory.analyse for the certificate.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
from scipy.linalg import orth

import petic_env
from petic_env import ConfigError
from petic_env import theory as th
from petic_env.scenarios import fleet
from petic_env.scenarios.fleet import (
    AGENT_TYPES,
    DEFAULT_MIX,
    certification_status,
    fleet_graph,
    fleet_scenario,
)


def leader_reaches_all(adjacency: np.ndarray, pinning: np.ndarray) -> bool:
    """BFS from the leader: it reaches i if b_i > 0, and j reaches i if a_ij > 0 (i receives from j)."""
    N = len(pinning)
    seen = [bool(pinning[i] > 0) for i in range(N)]
    queue = deque(i for i in range(N) if seen[i])
    while queue:
        j = queue.popleft()
        for i in range(N):
            if adjacency[i][j] > 0 and not seen[i]:
                seen[i] = True
                queue.append(i)
    return all(seen)


def n_edges(A: np.ndarray) -> int:
    return int(np.count_nonzero(np.triu(A, 1)))


# ---------------------------------------------------------------------- agent types
@pytest.mark.parametrize("name", list(AGENT_TYPES))
def test_agent_type_maps(name):
    kind = AGENT_TYPES[name]
    Phi, Theta = kind.phi, kind.theta
    assert Phi.shape == (6, kind.dim) and Theta.shape == (kind.dim, 6)
    np.testing.assert_array_equal(Theta @ Phi, np.eye(kind.dim))      # Assumption 4
    np.testing.assert_array_equal(Phi.T @ Phi, np.eye(kind.dim))      # orthonormal selection
    assert np.linalg.matrix_rank(Phi) == kind.dim


def test_agent_types_dimensions_and_printed_ugv(uav_ugv):
    dims = {k: t.dim for k, t in AGENT_TYPES.items()}
    assert dims["uav"] == 6 and dims["ugv"] == 4 and len(set(dims.values())) >= 3
    ugv = next(f for f in uav_ugv.followers if f.kind == "ugv")
    uav = next(f for f in uav_ugv.followers if f.kind == "uav")
    np.testing.assert_array_equal(AGENT_TYPES["ugv"].phi, ugv.Phi)     # printed in section IV
    np.testing.assert_array_equal(AGENT_TYPES["ugv"].theta, ugv.Theta)
    np.testing.assert_array_equal(AGENT_TYPES["uav"].phi, uav.Phi)
    rail = AGENT_TYPES["rail"]                                         # x-position and x-velocity
    np.testing.assert_array_equal(rail.theta, np.eye(6)[[0, 3]])


def test_followers_per_type_blocks():
    sc = fleet_scenario(24, seed=3, certify=False)
    for f in sc.followers:
        kind = AGENT_TYPES[f.kind]
        np.testing.assert_array_equal(f.Theta @ f.Phi, np.eye(f.dim))
        np.testing.assert_array_equal(f.Xi, kind.theta)
        assert f.dim == kind.dim and f.power == kind.power
        a = len(kind.axes)
        # [positions; velocities] order: position rows integrate velocity, diffusion blocks scaled by 0.3
        np.testing.assert_array_equal(f.C[:a, :a], 0)
        np.testing.assert_array_equal(f.C[:a, a:], np.eye(a))
        assert np.all((f.C[a:, :a].diagonal() >= -0.9) & (f.C[a:, :a].diagonal() <= 0.6))
        assert np.all((f.C[a:, a:].diagonal() >= 0.01) & (f.C[a:, a:].diagonal() <= 0.9))
        assert np.all((f.D[:a, a:].diagonal() >= 1.5 * 0.3) & (f.D[:a, a:].diagonal() <= 1.9 * 0.3))


# ---------------------------------------------------------------------- mix
@pytest.mark.parametrize("seed", [0, 1])
def test_mix_frequencies_binomial(seed):
    """Counts of each type over N = 256 i.i.d. draws are B(N, q): within 4 standard errors sqrt(N q (1 - q))."""
    N = 256
    sc = fleet_scenario(N, seed=seed, certify=False)
    total = sum(DEFAULT_MIX.values())
    kinds = [f.kind for f in sc.followers]
    for name, w in DEFAULT_MIX.items():
        q = w / total
        se = math.sqrt(N * q * (1 - q))
        assert abs(kinds.count(name) - N * q) <= 4 * se, (name, kinds.count(name), N * q, se)


def test_custom_mix_and_single_type():
    sc = fleet_scenario(40, mix={"rail": 1.0}, certify=False)
    assert {f.kind for f in sc.followers} == {"rail"}
    sc = fleet_scenario(200, mix={"uav": 3, "rail": 1}, seed=5, certify=False)
    kinds = [f.kind for f in sc.followers]
    assert "ugv" not in kinds
    q, N = 0.75, 200
    assert abs(kinds.count("uav") - N * q) <= 4 * math.sqrt(N * q * (1 - q))


# ---------------------------------------------------------------------- graph
@pytest.mark.parametrize("N", [1, 2, 3, 17, 256])
@pytest.mark.parametrize("graph", ["ring_chords", "random_geometric"])
def test_leader_reaches_every_follower(N, graph):
    sc = fleet_scenario(N, seed=N, graph=graph, certify=False)
    A, b = sc.adjacency, sc.pinning
    assert A.shape == (N, N)
    np.testing.assert_array_equal(A, A.T)
    assert np.all(np.diag(A) == 0)
    assert leader_reaches_all(A, b)
    assert int(b.sum()) == max(1, round(0.25 * N))
    assert th.unreachable_followers(sc) == []


@pytest.mark.parametrize("N,degree", [(16, 2.0), (16, 4.0), (64, 6.0), (256, 4.0), (256, 3.0)])
def test_ring_chords_edge_count(N, degree):
    """The ring has N edges and round(N (d - 2) / 2) chords are added: N d / 2 edges (up to rounding)."""
    A = fleet_graph(N, "ring_chords", degree=degree, rng=np.random.default_rng(1))
    assert abs(n_edges(A) - N * degree / 2) <= 0.5
    mean_degree = A.sum() / N
    assert abs(mean_degree - degree) <= 1.0 / N
    assert leader_reaches_all(A, np.eye(N)[0])


def test_ring_chords_degree_capped_at_complete_graph():
    A = fleet_graph(6, "ring_chords", degree=50.0, rng=np.random.default_rng(0))
    assert n_edges(A) == 15


@pytest.mark.parametrize("seed", [0, 7])
def test_random_geometric_edge_count(seed):
    """Pairs of uniform points in the unit square lie within r with probability pi r^2 - 8 r^3 / 3 + r^4 / 2;
    the count is near its mean (6 sqrt(mean) for the spread), plus the few edges that join components."""
    N, d = 256, 4.0
    A = fleet_graph(N, "random_geometric", degree=d, rng=np.random.default_rng(seed))
    r = math.sqrt(d / (math.pi * N))
    mean = N * (N - 1) / 2 * (math.pi * r ** 2 - 8 * r ** 3 / 3 + r ** 4 / 2)
    assert mean - 6 * math.sqrt(mean) <= n_edges(A) <= mean + 6 * math.sqrt(mean) + N / 8
    assert leader_reaches_all(A, np.eye(N)[0])


# ---------------------------------------------------------------------- determinism
def _fingerprint(sc) -> list[np.ndarray]:
    out = [sc.adjacency, sc.pinning, sc.controller("bench").gains]
    for f in sc.followers:
        out += [f.C, f.D, f.Phi, f.offset, f.initial_state, np.array(f.nonlinearity.amplitude)]
    return out


def test_same_seed_same_scenario_different_seed_different():
    fleet._fleet.cache_clear()
    a = fleet_scenario(48, seed=11, certify=False)
    fleet._fleet.cache_clear()
    b = fleet_scenario(48, seed=11, certify=False)
    assert a is not b
    assert [f.name for f in a.followers] == [f.name for f in b.followers]
    for x, y in zip(_fingerprint(a), _fingerprint(b), strict=True):
        np.testing.assert_array_equal(x, y)
    c = fleet_scenario(48, seed=12, certify=False)
    assert not np.array_equal(a.adjacency, c.adjacency)
    assert not np.array_equal(a.followers[0].initial_state, c.followers[0].initial_state)
    assert fleet_scenario(48, seed=11, certify=False) is fleet_scenario(48, seed=11, certify=False)  # cached


def test_generated_scenario_unchanged():
    from petic_env.scenarios.generated import generated_scenario

    a, b = generated_scenario(6, "random", seed=2), generated_scenario(6, "random", seed=2)
    for x, y in zip(_fingerprint(a), _fingerprint(b), strict=True):
        np.testing.assert_array_equal(x, y)
    assert [f.kind for f in a.followers] == ["uav", "ugv"] * 3


# ---------------------------------------------------------------------- validation
@pytest.mark.parametrize("kwargs,field", [
    ({"n_followers": 0}, "n_followers"),
    ({"n_followers": fleet.MAX_FOLLOWERS + 1}, "n_followers"),
    ({"n_followers": 3.0}, "n_followers"),
    ({"n_followers": True}, "n_followers"),
    ({"seed": -1}, "seed"),
    ({"seed": "0"}, "seed"),
    ({"mix": {"boat": 1.0}}, "mix"),
    ({"mix": {}}, "mix"),
    ({"mix": {"uav": 0.0}}, "mix"),
    ({"mix": {"uav": -1.0}}, "mix.uav"),
    ({"mix": {"uav": float("nan")}}, "mix.uav"),
    ({"mix": [("uav", 1.0)]}, "mix"),
    ({"graph": "star"}, "graph"),
    ({"degree": 1.5}, "degree"),
    ({"degree": float("inf")}, "degree"),
    ({"graph": "random_geometric", "degree": 0.0}, "degree"),
    ({"pinned_fraction": 0.0}, "pinned_fraction"),
    ({"pinned_fraction": 1.5}, "pinned_fraction"),
    ({"diffusion_scale": -0.1}, "diffusion_scale"),
    ({"kappa": 2.5}, "kappa"),
    ({"name": "bad name"}, "name"),
    ({"certify": 1}, "certify"),
])
def test_bad_inputs_name_the_field(kwargs, field):
    args = {"n_followers": 8, "certify": False} | kwargs
    n = args.pop("n_followers")
    with pytest.raises(ConfigError) as info:
        fleet_scenario(n, **args)
    assert info.value.field == field, str(info.value)
    assert str(info.value).startswith(f"{field}: ")


def test_unknown_type_message_lists_types():
    with pytest.raises(ConfigError, match="rail"):
        fleet_scenario(4, mix={"boat": 1.0})


# ---------------------------------------------------------------------- theory fast path vs literal formulas
def _literal_lambda1(sc, c, times):
    """The Rayleigh quotient of theory's docstrings, on range(Phi) = range(orth(Phi)), with dense products."""
    mats = th.system_matrices(sc)
    U = orth(mats.Phi)
    P = c.weight_matrix(mats.size)
    J = th.jump_matrix(mats, c.gains)
    powers = np.array([f.power for f in sc.followers])
    best = 0.0
    for t in times:
        w = np.repeat(th._energy_weights(c.alpha, c.energy_offset, powers, float(t)), mats.m)
        X = np.eye(mats.size) + w[:, None] * J
        Q, Pv = U.T @ X.T @ P @ X @ U, U.T @ P @ U
        from scipy.linalg import eigh
        best = max(best, float(eigh(0.5 * (Q + Q.T), Pv, eigvals_only=True)[-1]))
    return math.exp(2 * c.alpha * c.energy_offset) * best


@pytest.mark.parametrize("which", ["uav_ugv", "fleet"])
def test_range_fast_path_matches_literal(which, uav_ugv):
    if which == "uav_ugv":
        sc, c = uav_ugv, uav_ugv.controller("certified")   # full P
    else:
        sc = fleet_scenario(10, seed=4, certify=False)
        c = sc.controller("bench")
    mats = th.system_matrices(sc)
    times = np.array([0.0, 1.3, 5.0])
    powers = np.array([f.power for f in sc.followers])
    fast = th.jump_gain_uniform(mats, c.gains, c.alpha, c.energy_offset, powers, c.trigger_weight, times)
    assert fast == pytest.approx(_literal_lambda1(sc, c, times), rel=1e-9)
    U = orth(mats.Phi)
    P = c.weight_matrix(mats.size)
    Q = th.drift_matrix(mats, P)
    from scipy.linalg import eigh
    literal = max(0.0, float(eigh(U.T @ Q @ U, U.T @ P @ U, eigvals_only=True)[-1]))
    assert th.drift_rate(mats, P) == pytest.approx(literal, rel=1e-9)
    np.testing.assert_allclose(mats.U.T @ mats.U, np.eye(mats.U.shape[1]), atol=1e-12)
    np.testing.assert_allclose(mats.U @ mats.U.T, U @ U.T, atol=1e-12)   # same subspace


# ---------------------------------------------------------------------- certificate
def test_certified_fleet_of_32_passes_theorem1():
    fleet._fleet.cache_clear()
    sc = fleet_scenario(32)
    assert set(sc.controllers) == {"bench", "certified"}
    c = sc.controller("certified")
    assert np.all(c.gains < 0) and np.ptp(c.gains) == 0
    bench = sc.controller("bench")
    for k in ("alpha", "energy_offset", "sampling_period", "initial_threshold", "trigger_threshold"):
        assert getattr(c, k) == getattr(bench, k)
    rep = th.analyse(sc, "certified")
    assert rep.certified, rep.assumptions
    q = rep.quantities
    assert 0 < c.decay_rate <= min(q["gamma_bar"], q["gamma_bar uniform on [0,T]"])
    assert th.applicability_warnings(sc, "certified") == []
    assert th.default_preset(sc) == "certified"
    assert certification_status(sc).startswith("certified")


def test_bench_only_where_theorem1_cannot_be_met():
    """A ring with one pinned follower is badly conditioned (kappa ~ N^2): no certificate, and the reason."""
    sc = fleet_scenario(64, degree=2.0, pinned_fraction=1 / 64)
    assert set(sc.controllers) == {"bench"}
    status = certification_status(sc)
    assert status.startswith("not certified") and "Assumption 6" in status and "kappa" in status
    rep = th.analyse(sc, "bench")
    assert not rep.assumptions["Assumption 6"]


def test_certification_status_without_registry():
    sc = fleet_scenario(6, seed=2)
    other = sc.replace(name="renamed_fleet")
    assert certification_status(other).startswith("certified")
    bench_only = other.replace(controllers={"bench": sc.controller("bench")})
    status = certification_status(bench_only)  # synthesized again: it exists, but is not in the scenario
    assert status.startswith("not certified") and "certify=True" in status
    assert certification_status(fleet_scenario(6, seed=2, certify=False)).startswith("not certified (not attempted)")


def test_large_fleets_skip_certification(monkeypatch):
    monkeypatch.setattr(fleet, "CERTIFY_MAX_FOLLOWERS", 4)
    sc = fleet_scenario(5, seed=99)
    assert set(sc.controllers) == {"bench"}
    assert certification_status(sc).startswith("not certified (not attempted): N = 5 > CERTIFY_MAX_FOLLOWERS")


def test_synthesize_uniform_refuses_theorem2():
    from petic_env.synthesis import synthesize_uniform

    with pytest.raises(ConfigError) as info:
        synthesize_uniform(fleet_scenario(4, certify=False), "petic-delay")
    assert info.value.field == "case"


# ---------------------------------------------------------------------- env
def test_parallel_env_runs_on_a_fleet():
    sc = fleet_scenario(8)
    env = petic_env.parallel_env(scenario=sc, controller="bench")
    obs, _ = env.reset(seed=0)
    assert sorted(obs) == sorted(f.name for f in sc.followers)
    rng = np.random.default_rng(0)
    for _ in range(3):
        actions = {}
        for a in env.agents:
            space = env.action_space(a)
            space.seed(int(rng.integers(2 ** 31)))
            actions[a] = space.sample()
        obs, rew, term, trunc, _ = env.step(actions)
        assert all(np.all(np.isfinite(o)) for o in obs.values())
        assert all(math.isfinite(r) for r in rew.values())
    env.close()
