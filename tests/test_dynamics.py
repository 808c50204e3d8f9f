"""Stacked SDE of the two model levels and its Euler-Maruyama / Milstein steps
(petic_env/dynamics.py): structure, one-step formulas, strong orders on geometric Brownian
motion, and physical == analysis under Assumption 2."""

from __future__ import annotations

import math

import numpy as np
import pytest

from petic_env import ConfigError, Follower, Leader, Nonlinearity, Scenario, simulate
from petic_env.dynamics import StackedModel, euler_maruyama_step, milstein_step


def gbm_scenario(a: float, b: float, x0: float, z0: float, noise: str = "shared") -> Scenario:
    """dX = a X dt + b X dW for the 1-dim leader and the 1-dim follower."""
    return Scenario(leader=Leader(C=[[a]], D=[[b]], initial_state=[x0]),
                    followers=(Follower(name="f", kind="f", C=[[a]], D=[[b]], Xi=[[1.0]], Phi=[[1.0]],
                                        Theta=[[1.0]], offset=[0.0], initial_state=[z0]),),
                    adjacency=[[0.0]], pinning=[1.0], dt=2 ** -10, horizon=1.0, noise=noise)


# ---------------------------------------------------------------------- structure
def test_stacked_model_structure(uav_ugv):
    """Block-diagonal drift/diffusion; analysis state [x0; z], physical state [x0; x]."""
    an = StackedModel.build(uav_ugv, "analysis")
    ph = StackedModel.build(uav_ugv, "physical")
    assert an.dim == ph.dim == 6 + 20
    np.testing.assert_array_equal(an.A[:6, :6], uav_ugv.leader.C)
    np.testing.assert_array_equal(an.A[6:12, 6:12], uav_ugv.followers[0].C)
    np.testing.assert_array_equal(an.G[22:, 22:], uav_ugv.followers[3].D)
    assert np.count_nonzero(an.A[:6, 6:]) == 0 and np.count_nonzero(an.G[6:12, 12:]) == 0
    np.testing.assert_array_equal(an.G2, an.G @ an.G)
    L = uav_ugv.leader.initial_state
    x = np.concatenate([f.initial_state for f in uav_ugv.followers])
    z0 = np.concatenate([f.initial_state - f.Xi @ L - f.offset for f in uav_ugv.followers])
    np.testing.assert_allclose(an.initial_state, np.concatenate([L, z0]), rtol=1e-15)
    np.testing.assert_array_equal(ph.initial_state, np.concatenate([L, x]))
    S_an, S_ph = an.initial_state[None], ph.initial_state[None]
    np.testing.assert_allclose(an.errors(S_an), z0[None], rtol=1e-15)
    np.testing.assert_allclose(ph.errors(S_ph), z0[None], rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(an.physical(S_an), S_ph, rtol=1e-14, atol=1e-14)
    np.testing.assert_array_equal(ph.physical(S_ph), S_ph)
    assert an.n_noise == 1 and an.expand_noise(np.ones((3, 1))).shape == (3, 1)


def test_independent_noise_index(uav_ugv):
    m = StackedModel.build(uav_ugv.replace(noise="independent"))
    assert m.n_noise == 5
    np.testing.assert_array_equal(m.noise_index, np.repeat(np.arange(5), [6, 6, 6, 4, 4]))
    dW = np.arange(10.0).reshape(2, 5)
    np.testing.assert_array_equal(m.expand_noise(dW)[1], np.repeat(dW[1], [6, 6, 6, 4, 4]))


def test_unknown_model_level(uav_ugv):
    with pytest.raises(ConfigError) as info:
        StackedModel.build(uav_ugv, "exact")
    assert info.value.field == "model"


# ---------------------------------------------------------------------- one step
def test_euler_maruyama_step_formula(uav_ugv):
    """S' = S + (C S + F(S)) dt + D S dW, block by block with the agents' own f."""
    m = StackedModel.build(uav_ugv)
    rng = np.random.default_rng(0)
    S = rng.normal(size=(3, m.dim))
    dW = rng.normal(size=(3, 1)) * 0.05
    out = euler_maruyama_step(m, S, dW, 0.003)
    agents = [uav_ugv.leader, *uav_ugv.followers]
    offs = np.concatenate([[0], np.cumsum([a.C.shape[0] for a in agents])])
    for a, lo, hi in zip(agents, offs[:-1], offs[1:], strict=True):
        s = S[:, lo:hi]
        expected = s + (s @ a.C.T + a.nonlinearity(s)) * 0.003 + (s @ a.D.T) * dW
        np.testing.assert_allclose(out[:, lo:hi], expected, rtol=1e-13, atol=1e-15)


def test_milstein_step_formula():
    """Milstein adds 1/2 D^2 S (dW^2 - dt); with a linear f too."""
    f = Nonlinearity(kind="linear", matrix=[[0.0, 0.5], [-0.5, 0.0]])
    sc = Scenario(leader=Leader(C=[[0.1, 1.0], [0.0, -0.3]], D=[[0.2, 0.1], [0.0, 0.4]],
                                initial_state=[1.0, 2.0]),
                  followers=(Follower(name="f", kind="f", C=[[-1.0]], D=[[0.7]], Xi=[[1.0, 0.0]],
                                      Phi=[[1.0]], Theta=[[1.0]], offset=[0.0], initial_state=[1.0]),),
                  adjacency=[[0.0]], pinning=[1.0], dt=0.01)
    sc = sc.replace(leader=Leader(C=sc.leader.C, D=sc.leader.D, initial_state=[1.0, 2.0], nonlinearity=f))
    m = StackedModel.build(sc)
    S = np.array([[1.0, -2.0, 0.5], [0.3, 0.0, -1.0]])
    dW = np.array([[0.1], [-0.2]])
    dt = 0.01
    G = m.G
    expected = S + (S @ m.A.T + np.concatenate([f(S[:, :2]), 0 * S[:, 2:]], axis=1)) * dt \
        + (S @ G.T) * dW + 0.5 * (S @ (G @ G).T) * (dW ** 2 - dt)
    np.testing.assert_allclose(milstein_step(m, S, dW, dt), expected, rtol=1e-14)
    # the Milstein correction vanishes when dW^2 = dt
    dW_eq = np.full((2, 1), math.sqrt(dt))
    np.testing.assert_allclose(milstein_step(m, S, dW_eq, dt), euler_maruyama_step(m, S, dW_eq, dt),
                               rtol=1e-14)


# ---------------------------------------------------------------------- strong order on GBM
def strong_errors(step, a: float, b: float, paths: int, fine_log2: int, levels, rng) -> np.ndarray:
    """Per-path |X_T^h - X_T| of the leader (X_0 = 1, T = 1) for h = 2^-k, k in ``levels``.
    The exact X_T = exp((a - b^2/2) T + b W_T) uses W_T = sum of the fine increments, and the
    coarse increments are sums of the fine ones (same Brownian path for every h)."""
    m = StackedModel.build(gbm_scenario(a, b, 1.0, 2.0))
    nf = 2 ** fine_log2
    dW = rng.standard_normal((paths, nf)) * math.sqrt(1.0 / nf)
    exact = np.exp((a - 0.5 * b * b) + b * dW.sum(axis=1))
    errs = []
    for k in levels:
        n = 2 ** k
        inc = dW.reshape(paths, n, nf // n).sum(axis=2)
        S = np.broadcast_to(m.initial_state, (paths, 2)).copy()
        for j in range(n):
            S = step(m, S, inc[:, j:j + 1], 1.0 / n)
        # the follower error (z(0) = 2 - 1 = 1, same C, D, same noise) follows the same path
        np.testing.assert_allclose(S[:, 1], m.initial_state[1] * S[:, 0], rtol=1e-12)
        errs.append(np.abs(S[:, 0] - exact))
    return np.array(errs).T  # (paths, len(levels))


def fitted_slope(errs: np.ndarray, levels) -> float:
    h = 2.0 ** -np.asarray(levels, float)
    return float(np.polyfit(np.log(h), np.log(errs.mean(axis=0)), 1)[0])


def bootstrap_se(errs: np.ndarray, levels, rng, n_boot: int = 200) -> float:
    n = errs.shape[0]
    return float(np.std([fitted_slope(errs[rng.integers(0, n, n)], levels) for _ in range(n_boot)], ddof=1))


@pytest.fixture(scope="module")
def gbm_errors():
    levels = (4, 5, 6, 7, 8)
    out = {}
    for name, step in (("euler", euler_maruyama_step), ("milstein", milstein_step)):
        out[name] = strong_errors(step, a=1.0, b=0.8, paths=2000, fine_log2=10, levels=levels,
                                  rng=np.random.default_rng(20240 + len(name)))
    return levels, out


@pytest.mark.parametrize(("scheme", "order"), [("euler", 0.5), ("milstein", 1.0)])
def test_strong_order(gbm_errors, scheme, order):
    """E|X_T^h - X_T| ~ h^order: Euler-Maruyama 1/2, Milstein 1 (GBM, a = 1, b = 0.8,
    h = 2^-4 .. 2^-8, 2000 paths). The tolerance 0.15 is at least 4 bootstrap standard errors
    of the fitted slope (asserted), the rest covers the pre-asymptotic bias."""
    levels, errs = gbm_errors
    slope = fitted_slope(errs[scheme], levels)
    se = bootstrap_se(errs[scheme], levels, np.random.default_rng(7))
    assert 4 * se < 0.15, f"too few paths for the tolerance: SE = {se:.3f}"
    assert abs(slope - order) < 0.15, f"{scheme}: slope {slope:.3f} (SE {se:.3f}), expected {order}"


def test_milstein_is_more_accurate_than_euler(gbm_errors):
    """At every h the Milstein strong error is below Euler's (by more than 4 SE at the finest h)."""
    levels, errs = gbm_errors
    diff = errs["euler"] - errs["milstein"]            # same Brownian paths: paired comparison
    se = diff.std(axis=0, ddof=1) / math.sqrt(diff.shape[0])
    assert np.all(diff.mean(axis=0) > 4 * se)


# ---------------------------------------------------------------------- model levels
def assumption2_scenarios(linear_scenario):
    """(a) Xi = I, C_i = C0, D_i = D0, no offset. (b) n0 = 3, followers of dim 2 with a selection
    Xi, C_i/D_i the leader's first block, a position offset in ker C_i ∩ ker D_i, an embedding
    into m = 3 with a non-selection Phi for the second follower."""
    a = linear_scenario()
    Cb = np.array([[0.0, 1.0], [0.0, -0.5]])
    Db = np.array([[0.0, 0.3], [0.0, 0.2]])
    C0 = np.zeros((3, 3))
    C0[:2, :2], C0[2, 2] = Cb, 0.4
    D0 = np.zeros((3, 3))
    D0[:2, :2], D0[2, 2] = Db, 0.25
    Xi = np.eye(2, 3)
    Phi2 = np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    b = linear_scenario(C0=C0, D0=D0, leader_x0=[0.5, -1.0, 2.0], followers=[
        dict(C=Cb, D=Db, Xi=Xi, Phi=np.eye(3, 2), Theta=np.eye(2, 3), offset=[1.5, 0.0],
             initial_state=[2.0, 0.5]),
        dict(C=Cb, D=Db, Xi=Xi, Phi=Phi2, Theta=np.linalg.pinv(Phi2), offset=[-2.0, 0.0],
             initial_state=[-1.0, 1.5])])
    for sc in (a, b):
        assert sc.assumption2().holds
    return a, b


@pytest.mark.parametrize("case", [0, 1])
@pytest.mark.parametrize(("trigger", "delay", "form", "scheme"), [
    ("petm", 0.0, "additive", "euler"),
    ("periodic", 0.0, "additive", "euler"),
    ("petm", 0.03, "reset", "euler"),
    ("periodic", 0.025, "additive", "milstein"),
])
def test_physical_equals_analysis_under_assumption2(linear_scenario, controller_factory, case, trigger,
                                                    delay, form, scheme):
    """With Xi C0 = C Xi, Xi D0 = D Xi, f = 0 and C x* = D x* = 0, z = x - Xi x0 - x* obeys
    exactly the analysis SDE, and the discrete schemes commute with the read-out: same seed,
    same y (to rounding), same events."""
    sc = assumption2_scenarios(linear_scenario)[case]
    c = controller_factory(2, gains=[-0.3, -0.45], sampling_period=0.05, trigger_threshold=1.05,
                           actuation_delay=delay, impulse_form=form)
    kw = dict(trigger=trigger, paths=16, keep_paths=16, horizon=2.0, seed=11, scheme=scheme)
    ra = simulate(sc, c, model="analysis", **kw)
    rp = simulate(sc, c, model="physical", **kw)
    assert ra.updates.sum() > 0
    np.testing.assert_array_equal(ra.fired, rp.fired)
    np.testing.assert_allclose(rp.y, ra.y, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(rp.x, ra.x, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(rp.mean_square, ra.mean_square, rtol=1e-9)


def test_offsets_outside_the_kernel_break_the_agreement(linear_scenario, controller_factory):
    """Control for the test above: C0 x* != 0 adds C x* to dz in the physical model only."""
    sc = linear_scenario(followers=[dict(initial_state=[2.0, 0.5], offset=[1.0, 0.0]),
                                    dict(initial_state=[-1.0, 1.5])])
    assert np.abs(sc.followers[0].C @ sc.followers[0].offset).max() > 0
    c = controller_factory(2, sampling_period=0.05)
    kw = dict(trigger="periodic", paths=4, keep_paths=4, horizon=1.0, seed=0)
    diff = np.abs(simulate(sc, c, model="analysis", **kw).y - simulate(sc, c, model="physical", **kw).y)
    assert diff.max() > 1e-2


def test_models_differ_on_the_example(uav_ugv):
    """uav_ugv violates Assumption 2 (and has f != 0, C x* != 0): the two levels differ."""
    assert uav_ugv.assumption2().holds is False
    kw = dict(paths=4, keep_paths=4, horizon=0.5, seed=0, trigger="periodic")
    ra = simulate(uav_ugv, "petic-delay", model="analysis", **kw)
    rp = simulate(uav_ugv, "petic-delay", model="physical", **kw)
    np.testing.assert_array_equal(ra.y[:, 0], rp.y[:, 0])  # same initial virtual state
    assert np.abs(ra.y[:, -1] - rp.y[:, -1]).max() > 1e-2


def test_levels_differ_with_independent_noise(linear_scenario, controller_factory):
    """Documented limit (docs/conventions.md #11): (03) needs one shared omega. With independent
    noise the true error has diffusion D_i x_i dw_i - Xi_i D_0 x_0 dw_0, which the analysis level
    (D_i z_i dw_i) does not reproduce, so the levels differ even under Assumption 2."""
    sc = linear_scenario(noise="independent")
    assert sc.assumption2().holds
    c = controller_factory(2, sampling_period=0.05)
    kw = dict(trigger="periodic", paths=8, keep_paths=8, horizon=1.0, seed=3)
    yp = simulate(sc, c, model="physical", **kw).y
    ya = simulate(sc, c, model="analysis", **kw).y
    np.testing.assert_array_equal(yp[:, 0], ya[:, 0])
    assert np.abs(yp[:, -1] - ya[:, -1]).max() > 1e-3
