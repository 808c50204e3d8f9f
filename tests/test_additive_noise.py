"""Additive process noise (issue 23): :math:`dx_i = [\\dots]dt + D_i x_i\\,d\\omega + G_i\\,dw^a_i`.

Oracle: on a LINEAR scenario (no nonlinearity) with fixed impulses (the ``periodic`` rule, :math:`\\alpha = 0` so
the impulse map is a constant matrix :math:`J`), the Euler-Maruyama chain

.. math:: S_{k+1} = F S_k + \\mathcal{D} S_k\\,\\delta\\omega_k + \\mathcal{G}\\,\\delta w^a_k, \\qquad F = I + \\mathcal{C}\\,dt,

with :math:`\\delta\\omega_k, \\delta w^a_k` independent of each other and of :math:`S_k`, zero mean and variance
:math:`dt`, has the exact second-moment recursion (the cross terms have zero mean)

.. math:: M_{k+1} = F M_k F^T + dt\\,\\mathcal{D} M_k \\mathcal{D}^T + dt\\,\\mathcal{G}\\mathcal{G}^T,
          \\qquad M \\leftarrow J M J^T \\text{ at a sampling instant},

:math:`M_0 = S_0 S_0^T` (deterministic start; ``shared`` noise: one :math:`\\omega`, so :math:`\\mathcal{D}` is the
whole block-diagonal diffusion). :math:`J` is written here from eq. (00): :math:`z_i \\mathrel{+}= k_i \\Theta_i e_i`,
:math:`e = ((\\mathcal{L} + B) \\otimes I_m)\\Phi z`, the leader untouched. Each engine's Monte Carlo sample second
moment of the kept paths, and its recorded :math:`\\mathbb{E}|y|^2 = \\mathrm{tr}(\\Phi M_z \\Phi^T)`, must lie within
``Z`` standard errors of the sample moment (the sample standard deviation of :math:`S_a S_b` over the paths, over
:math:`\\sqrt{n}`) at every recorded time. The recursion is exact for the scheme, so there is no discretisation
error to allow for; the seed is fixed, so the test is deterministic.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

import petic_env as pe
from petic_env.engines.rows import HAVE_NUMBA
from petic_env.errors import ConfigError, SimulationDiverged
from petic_env.scenario import ControllerConfig, Follower, Leader, Scenario

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")

try:
    import torch  # noqa: F401

    ENGINES = ["reference", "fast", "torch"]
except ImportError:  # pragma: no cover
    ENGINES = ["reference", "fast"]

Z = 5.0          # standard errors allowed (hundreds of comparisons at a fixed seed)
PATHS = 4000
DT, DELTA, T = 0.01, 0.1, 1.0
GAINS = np.array([-0.6, -0.4])
G1 = np.array([[0.3, 0.0], [0.1, 0.2]])
G2 = np.array([[0.0, 0.0], [0.0, 0.25]])


def linear_scenario(G=(G1, G2), noise: str = "shared") -> Scenario:
    """Leader and two followers in R^2, linear, Xi = Phi = Theta = I; follower 1 hears the leader, 2 hears 1."""
    C0 = [[0.0, 1.0], [-1.0, 0.0]]
    D0 = [[0.1, 0.0], [0.0, 0.1]]
    Cs = ([[-0.5, 1.0], [0.0, -0.3]], [[-0.2, 0.0], [0.5, -0.4]])
    Ds = ([[0.3, 0.0], [0.0, 0.2]], [[0.1, 0.2], [0.0, 0.1]])
    fs = tuple(Follower(name=f"f{i}", kind="f", C=Cs[i], D=Ds[i], Xi=np.eye(2), Phi=np.eye(2), Theta=np.eye(2),
                        offset=[0.0, 0.0], initial_state=[1.0 - i, 0.5 + i], additive_noise=G[i])
               for i in range(2))
    c = ControllerConfig(gains=GAINS, alpha=0.0, energy_offset=0.0, trigger_weight=1.0, sampling_period=DELTA,
                         initial_threshold=1.0, trigger_threshold=1.0, decay_rate=0.1, name="fixed")
    return Scenario(leader=Leader(C=C0, D=D0, initial_state=[1.0, 0.0]), followers=fs,
                    adjacency=[[0.0, 0.0], [1.0, 0.0]], pinning=[1.0, 0.0], noise=noise, dt=DT, horizon=T,
                    controllers={"fixed": c}, name="linear_additive")


def exact_second_moments(sc: Scenario, n_steps: int, q: int, impulses: bool, pre: bool = False) -> np.ndarray:
    """``(n_steps + 1, D, D)``: :math:`M_k = \\mathbb{E} S_k S_k^T` of the Euler chain (module docstring), written
    from the scenario's matrices, not from an engine's; at a sampling instant after the jump (``pre``: before it)."""
    from scipy.linalg import block_diag

    L, F = sc.leader, sc.followers
    A = block_diag(L.C, *[f.C for f in F])
    Dm = block_diag(L.D, *[f.D for f in F])
    Gm = block_diag(np.zeros((L.dim, 0)), *[f.additive_noise if f.additive_noise is not None else np.zeros((f.dim, 0))
                                             for f in F])
    n0, nz = L.dim, sum(f.dim for f in F)
    H = np.diag(sc.pinning) + np.diag(sc.adjacency.sum(axis=1)) - sc.adjacency      # L + B
    K = np.kron(np.diag(GAINS), np.eye(2))                                              # k_i Theta_i (Theta = I)
    J = np.eye(n0 + nz)
    J[n0:, n0:] += K @ np.kron(H, np.eye(2))                                            # z += k_i e_i, Phi = I
    S0 = np.concatenate([L.initial_state] + [f.initial_state - f.Xi @ L.initial_state for f in F])
    Fm = np.eye(n0 + nz) + A * DT
    M = np.outer(S0, S0)
    out = [M]
    for k in range(1, n_steps + 1):
        M = Fm @ M @ Fm.T + DT * Dm @ M @ Dm.T + DT * Gm @ Gm.T
        before = M
        if impulses and k % q == 0:
            M = J @ M @ J.T
        out.append(before if pre else M)
    return np.array(out)


def _simulate(sc, engine, trigger="periodic", paths=PATHS, seed=11):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SimulationDiverged)
        return pe.simulate(sc, "fixed", trigger=trigger, paths=paths, seed=seed, keep_paths=paths, engine=engine,
                           record_every=5)


def _check_moments(S: np.ndarray, M: np.ndarray, what: str) -> None:
    """``S`` ``(n, T, D)`` sample paths, ``M`` ``(T, D, D)`` exact second moments: every entry within Z s.e."""
    prod = np.einsum("ntd,nte->tden", S, S)                       # (T, D, D, n): S_a S_b per path
    mean = prod.mean(axis=-1)
    se = prod.std(axis=-1, ddof=1) / np.sqrt(S.shape[0])
    ok = np.abs(mean - M) <= Z * se + 1e-12
    assert ok[1:].all(), (what, np.argwhere(~ok)[:5], float((np.abs(mean - M)[1:] / (se[1:] + 1e-300)).max()))


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("trigger", ["periodic", "none"])
def test_second_moment_matches_the_exact_euler_recursion(engine, trigger):
    sc = linear_scenario()
    res = _simulate(sc, engine, trigger)
    n_steps = round(T / DT)
    M = exact_second_moments(sc, n_steps, round(DELTA / DT), trigger == "periodic")
    steps = np.round(res.times / DT).astype(int)
    Mt = M[steps]                                                  # (T, D, D) at the recorded times
    S = np.concatenate([res.leader, res.z], axis=-1)               # (K, T, D): the analysis state [x0; z]
    _check_moments(S, Mt, engine)
    # the recorded E|y|^2 (all paths, Phi = I): tr(M_z), within Z of its own standard error
    ms = np.trace(Mt[:, 2:, 2:], axis1=1, axis2=2)
    assert np.all(np.abs(res.mean_square - ms)[1:] <= Z * res.mean_square_se[1:]), engine
    # and the test has power: the recursion without G (what an engine ignoring G would give) is rejected
    M0 = exact_second_moments(linear_scenario(G=(None, None)), n_steps, round(DELTA / DT), trigger == "periodic")
    ms0 = np.trace(M0[steps][:, 2:, 2:], axis1=1, axis2=2)
    assert np.abs(res.mean_square - ms0)[-1] > Z * res.mean_square_se[-1], engine


def test_env_engines_match_the_exact_recursion():
    """The env step (numba kernel and numpy core) with every agent firing at every instant is the periodic
    rule: its states after each step against the same recursion."""
    from petic_env.envs.core import EnvConfig, PeticCore

    sc = linear_scenario()
    n_inst = round(T / DELTA)
    q = round(DELTA / DT)
    M = exact_second_moments(sc, n_inst * q, q, True, pre=True)  # the env observes S(t^-) before its decision
    for backend, B in (("numba", 3000), ("numpy", 3000)):
        core = PeticCore(EnvConfig(scenario=sc, controller="fixed", backend=backend, horizon=T,
                                   action_mode="trigger", coordination="independent"), num_envs=B)
        core.reset(np.ones(B, bool), [np.random.default_rng(100 + b) for b in range(B)])
        states = [core.loop.S.copy()]                              # t = Delta (after the first period)
        for _ in range(n_inst - 1):
            core.step(np.ones((B, core.N)))
            states.append(core.loop.S.copy())
        S = np.stack(states, axis=1)                               # (B, n_inst, D)
        _check_moments(S, M[q::q][:n_inst], f"env-{backend}")


def test_zero_or_absent_additive_noise_changes_nothing_bit_for_bit():
    """With every G_i absent or zero no channel is drawn: the same seed gives bit-equal arrays (simulate on every
    engine, and the env), and the model has the paper's noise channels."""
    from petic_env.dynamics import StackedModel
    from petic_env.envs.core import EnvConfig, PeticCore

    base = pe.load_scenario("uav_ugv")
    zero = base.replace(followers=tuple(dataclasses.replace(f, additive_noise=np.zeros((f.dim, f.dim)))
                                        for f in base.followers))
    for sc in (base, zero):
        m = StackedModel.build(sc)
        assert (m.n_mult, m.n_add, m.n_noise) == (1, 0, 1)
    for engine in ENGINES:
        a = pe.simulate(base, paths=16, seed=5, horizon=0.3, engine=engine)
        b = pe.simulate(zero, paths=16, seed=5, horizon=0.3, engine=engine)
        for name in ("mean_square", "x", "z", "fired", "updates"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"{engine} {name}")
    for backend in ("numba", "numpy"):
        outs = []
        for sc in (base, zero):
            core = PeticCore(EnvConfig(scenario=sc, backend=backend, horizon=0.5), num_envs=3)
            core.reset(np.ones(3, bool), [np.random.default_rng(b) for b in range(3)])
            r = core.step(np.ones((3, core.N)))["reward"].copy()
            outs.append((core.loop.S.copy(), r))
        np.testing.assert_array_equal(outs[0][0], outs[1][0])
        np.testing.assert_array_equal(outs[0][1], outs[1][1])


def test_channels_are_appended_after_the_multiplicative_ones():
    from petic_env.dynamics import StackedModel

    sc = linear_scenario(noise="independent")
    m = StackedModel.build(sc)
    assert (m.n_mult, m.n_add, m.n_noise) == (3, 4, 7)
    assert np.array_equal(m.Gadd[2:4, 0:2], G1) and np.array_equal(m.Gadd[4:6, 2:4], G2) and not m.Gadd[:2].any()
    only2 = StackedModel.build(linear_scenario(G=(None, G2)))
    assert (only2.n_mult, only2.n_add) == (1, 2) and np.array_equal(only2.Gadd[4:6], G2)
    # both model levels: the error gets G_i dw^a_i (the leader has none)
    phys = StackedModel.build(sc, "physical")
    np.testing.assert_array_equal(phys.Gadd, m.Gadd)


def test_file_round_trip_and_validation():
    sc = linear_scenario()
    back = Scenario.from_dict(sc.to_dict())
    for f, g in zip(sc.followers, back.followers, strict=True):
        np.testing.assert_array_equal(f.additive_noise, g.additive_noise)
    assert "additive_noise" not in pe.load_scenario("uav_ugv").to_dict()["followers"][0]
    d = sc.to_dict()
    d["followers"][0]["additive_noise"] = [[1.0, 0.0, 0.0]]
    with pytest.raises(ConfigError, match=r"followers\[f0\]\.additive_noise"):
        Scenario.from_dict(d)
    d["followers"][0]["additive_noise"] = {"scaled_identity": 0.2, "size": 2}
    assert np.allclose(Scenario.from_dict(d).followers[0].additive_noise, 0.2 * np.eye(2))
    d["followers"][0]["additive_noise"] = [[float("nan"), 0.0], [0.0, 0.0]]
    with pytest.raises(ConfigError, match=r"followers\[0\]\.additive_noise"):  # a file's entry, by position
        Scenario.from_dict(d)


def test_yaml_file_accepts_additive_noise(tmp_path):
    sc = linear_scenario()
    path = tmp_path / "s.yaml"
    sc.save(path)
    back = Scenario.load(path)
    np.testing.assert_array_equal(back.followers[1].additive_noise, G2)


def test_certificates_are_refused_and_warned_with_additive_noise():
    from petic_env import shield, theory

    sc = linear_scenario()
    with pytest.raises(ConfigError, match=r"additive_noise"):
        shield.certify(sc, sc.controller("fixed"))
    assert any("additive process noise" in w for w in theory.applicability_warnings(sc, "fixed"))
