"""Closed-loop simulation (petic_env/simulate.py): exact second moment against the
Euler-Maruyama recursion, impulse application, delay history, energy model, divergence
handling, determinism and argument validation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.linalg import block_diag

from petic_env import ClosedLoop, ConfigError, Follower, Leader, Scenario, SimulationDiverged, simulate
from petic_env.impulse import impulse_increment, impulse_matrix
from petic_env.topology import consensus_matrix

# ---------------------------------------------------------------------- exact second moment
PHI2 = np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


@pytest.fixture(scope="module")
def moment_case(linear_scenario, controller_factory):
    """Two followers (n_i = 2) and a leader (n0 = 2), Xi = I, C_i = C0, D_i = D0 (Assumption 2),
    f = 0, m = 3: follower 1 embedded by a selection, follower 2 by a general full-rank Phi with
    Theta = pinv(Phi). Time-varying weights: beta = (0.5, 1.0), alpha = 1, tau = 0.1."""
    D0 = np.array([[0.0, 0.3], [0.1, 0.4]])
    sc = linear_scenario(D0=D0, dt=0.01, horizon=1.0, followers=[
        dict(Phi=np.eye(3, 2), Theta=np.eye(2, 3), initial_state=[2.0, 0.5], power=0.5),
        dict(Phi=PHI2, Theta=np.linalg.pinv(PHI2), initial_state=[-1.0, 1.5], power=1.0)])
    c = controller_factory(2, gains=[-0.3, -0.4], alpha=1.0, energy_offset=0.1, sampling_period=0.1)
    paths = 20000
    res = simulate(sc, c, trigger="periodic", paths=paths, keep_paths=paths, horizon=1.0,
                   record_every=100, seed=5, model="analysis")
    return sc, c, res


def second_moment_recursion(sc, c, n_steps: int, *, weights: bool = True, noise: bool = True):
    """S = E[z z^T] of the Euler-Maruyama scheme with deterministic z(0):
    between impulses S <- (I + A dt) S (I + A dt)^T + dt G S G^T (one shared Wiener process),
    at t_s = s Delta: S <- J S J^T, J = I + diag(k_i w_i(t_s)) Theta ((L + B) x I_m) Phi,
    w_i(t) = exp(-alpha (tau + beta_i t)). Returns (E[z z^T], E[z])."""
    F = sc.followers
    A = block_diag(*[f.C for f in F])
    G = block_diag(*[f.D for f in F])
    Phi = block_diag(*[f.Phi for f in F])
    Theta = block_diag(*[f.Theta for f in F])
    H = consensus_matrix(sc.adjacency, sc.pinning)
    beta = np.array([f.power for f in F])
    dims = [f.dim for f in F]
    z0 = np.concatenate([f.initial_state - f.Xi @ sc.leader.initial_state - f.offset for f in F])
    S, mean = np.outer(z0, z0), z0.copy()
    I = np.eye(len(z0))
    Fdt = I + A * sc.dt
    period = round(c.sampling_period / sc.dt)
    for k in range(1, n_steps + 1):
        S = Fdt @ S @ Fdt.T + (sc.dt * G @ S @ G.T if noise else 0.0)
        mean = Fdt @ mean
        if k % period == 0:
            w = np.exp(-c.alpha * (c.energy_offset + beta * k * sc.dt)) if weights else np.ones(len(F))
            J = I + np.diag(np.repeat(c.gains * w, dims)) @ Theta @ np.kron(H, np.eye(sc.virtual_dim)) @ Phi
            S, mean = J @ S @ J.T, J @ mean
    return S, mean


def test_exact_second_moment(moment_case):
    """Monte Carlo E[y y^T](T) over 20000 paths equals Phi S Phi^T from the exact recursion, every
    entry within 4 standard errors computed from the sample; the mean as well."""
    sc, c, res = moment_case
    assert res.fired.all() and res.fired.shape[1] == 10
    S, mean = second_moment_recursion(sc, c, n_steps=100)
    Phi = block_diag(*[f.Phi for f in sc.followers])
    exact = Phi @ S @ Phi.T
    y = res.y[:, -1].reshape(res.y.shape[0], -1)            # (paths, N m)
    outer = np.einsum("pi,pj->pij", y, y)
    mc = outer.mean(axis=0)
    se = outer.std(axis=0, ddof=1) / math.sqrt(len(y))
    live = se > 0
    # component 2 of follower 1 is outside range(Phi_1): identically zero in both
    np.testing.assert_array_equal(mc[~live], 0.0)
    np.testing.assert_allclose(exact[~live], 0.0, atol=1e-15)
    assert np.all(np.abs(mc - exact)[live] <= 4 * se[live]), np.abs(mc - exact)[live] / se[live]
    m_se = y.std(axis=0, ddof=1) / math.sqrt(len(y))
    ok = m_se > 0
    assert np.all(np.abs(y.mean(axis=0) - Phi @ mean)[ok] <= 4 * m_se[ok])


def test_exact_mean_square_and_discrimination(moment_case):
    """E|y(T)|^2 = tr(Phi S Phi^T) within 4 SE (the result's own mean_square_se); the same check
    rejects the recursion without the energy weights or without the Ito term, so it has power."""
    sc, c, res = moment_case
    Phi = block_diag(*[f.Phi for f in sc.followers])
    ms, se = res.mean_square[-1], res.mean_square_se[-1]
    y = res.y[:, -1].reshape(res.y.shape[0], -1)
    np.testing.assert_allclose(ms, np.einsum("pi,pi->p", y, y).mean(), rtol=1e-12)
    assert abs(ms - np.trace(Phi @ second_moment_recursion(sc, c, 100)[0] @ Phi.T)) <= 4 * se
    for wrong in (dict(weights=False), dict(noise=False)):
        tr = np.trace(Phi @ second_moment_recursion(sc, c, 100, **wrong)[0] @ Phi.T)
        assert abs(ms - tr) > 10 * se, wrong


# ---------------------------------------------------------------------- impulse application
def test_apply_impulse_equals_matrix_form(uav_ugv):
    """ClosedLoop.apply_impulse on all agents at t = 3 dt: y^+ = (I + J(t)) y^-, with
    J from impulse_matrix and weights e^{-alpha (tau + beta_i t)}."""
    c = uav_ugv.controller("petic")
    loop = ClosedLoop(uav_ugv, c, 5)
    loop.reset(np.random.default_rng(0))
    for _ in range(3):
        loop.step()
    assert loop.at_sampling_instant().all()
    t = 3 * uav_ugv.dt
    beta = np.array([f.power for f in uav_ugv.followers])
    w = np.exp(-c.alpha * (c.energy_offset + beta * t))
    np.testing.assert_allclose(loop.energy_weights(), np.broadcast_to(w, (5, 4)), rtol=1e-14)
    M = impulse_matrix(loop.space, c.gains, w, uav_ugv.adjacency, uav_ugv.pinning)
    y_minus = loop.y.reshape(5, 24).copy()
    x0_before = loop.S[:, :6].copy()
    loop.apply_impulse(np.ones((5, 4), dtype=bool))
    np.testing.assert_allclose(loop.y.reshape(5, 24), y_minus @ M.T, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(loop.S[:, :6], x0_before)  # the leader is not controlled
    np.testing.assert_array_equal(loop.updates, 1)


def test_apply_impulse_masks_agents(uav_ugv):
    """Only the masked followers jump; the increment uses everybody's y (their neighbours')."""
    c = uav_ugv.controller("petic")
    loop = ClosedLoop(uav_ugv, c, 2)
    loop.reset(np.random.default_rng(1))
    loop.step()
    z_before, y_before = loop.z.copy(), loop.y.copy()
    mask = np.array([[True, False, False, True], [False, False, False, False]])
    jump = loop.apply_impulse(mask)
    kU = impulse_increment(loop.space, y_before, c.gains, loop.energy_weights(), uav_ugv.adjacency,
                           uav_ugv.pinning)
    coords = np.repeat(mask, loop.space.dims, axis=1)
    np.testing.assert_allclose(jump, np.where(coords, kU, 0.0), rtol=1e-14)
    np.testing.assert_allclose(loop.z, z_before + jump, rtol=1e-14)
    np.testing.assert_array_equal(loop.updates, mask.astype(int))


def test_reset_form_sets_the_error(uav_ugv):
    """Reset form (printed eq. (15)): z_i(t_s) = k_i U_i(y(t_s - tau_s)), independent of z(t_s^-)."""
    c = uav_ugv.controller("petic-delay")
    loop = ClosedLoop(uav_ugv, c, 3)
    loop.reset(np.random.default_rng(2))
    for _ in range(30):
        loop.step()
    y_hat = loop.delayed_virtual()
    loop.apply_impulse(np.ones((3, 4), dtype=bool))
    kU = impulse_increment(loop.space, y_hat, c.gains, loop.energy_weights(), uav_ugv.adjacency,
                           uav_ugv.pinning)
    np.testing.assert_allclose(loop.z, kU, rtol=1e-12, atol=1e-12)


def test_step_with_given_increments_and_active_mask(uav_ugv):
    """step(dW) applies the scheme with those increments; inactive paths keep state and time."""
    from petic_env.dynamics import euler_maruyama_step

    loop = ClosedLoop(uav_ugv, uav_ugv.controller("petic-delay"), 3)
    loop.reset(np.random.default_rng(0))
    S0 = loop.S.copy()
    dW = np.array([[0.01], [-0.02], [0.03]])
    loop.step(dW, active=np.array([True, False, True]))
    expected = euler_maruyama_step(loop.model, S0, dW, uav_ugv.dt)
    np.testing.assert_allclose(loop.S[[0, 2]], expected[[0, 2]], rtol=1e-15)
    np.testing.assert_array_equal(loop.S[1], S0[1])
    assert loop.k.tolist() == [1, 0, 1]


# ---------------------------------------------------------------------- delay history
@pytest.mark.parametrize("delay", [0.03, 0.025, 0.004, 0.0])
def test_delayed_virtual_state(linear_scenario, controller_factory, delay):
    """y(t - tau_s) from the history: the state lag = tau_s/dt steps back when tau_s is a multiple
    of dt, else the linear interpolation (1 - f) y[k - l] + f y[k - l - 1], l = floor, f = frac;
    before t = tau_s the initial value. Impulses are recorded in the history (y right-continuous)."""
    sc = linear_scenario(dt=0.01)
    c = controller_factory(2, sampling_period=0.05, actuation_delay=delay, impulse_form="reset",
                           gains=[-0.5, -0.8])
    loop = ClosedLoop(sc, c, 3)
    loop.reset(np.random.default_rng(3))
    ys = [loop.y.copy()]
    lag = delay / sc.dt
    li = int(math.floor(lag + 1e-9))
    frac = lag - li if lag - li > 1e-9 else 0.0
    for k in range(1, 41):
        loop.step()
        hist = ys + [loop.y]                      # hist[j] = y at step j (post-impulse for j < k)
        expected = (1 - frac) * hist[max(k - li, 0)] + frac * hist[max(k - li - 1, 0)]
        np.testing.assert_allclose(loop.delayed_virtual(), expected, rtol=1e-13, atol=1e-14)
        if k % 5 == 0:
            loop.apply_impulse(np.ones((3, 2), dtype=bool))
        ys.append(loop.y.copy())
    assert np.abs(ys[-1] - ys[0]).max() > 0


def test_delay_lag_of_the_example(uav_ugv):
    """tau_s = 0.04, dt = 0.003: 13 1/3 steps -> interpolate between 13 and 14 steps back."""
    loop = ClosedLoop(uav_ugv, uav_ugv.controller("petic-delay"), 2)
    assert loop._lag_int == 13 and loop._lag_frac == pytest.approx(1 / 3)
    loop.reset(np.random.default_rng(0))
    ys = [loop.y.copy()]
    for _ in range(20):
        loop.step()
        ys.append(loop.y.copy())
    np.testing.assert_allclose(loop.delayed_virtual(), (2 / 3) * ys[20 - 13] + (1 / 3) * ys[20 - 14],
                               rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------- energy models
def test_per_update_energy_weights(linear_scenario, controller_factory):
    """per_update: after n_i impulses, w_i = exp(-alpha (tau + beta_i t + c n_i)); the impulse
    itself uses the count before it. The linear model ignores the count."""
    cost = 0.3
    base = linear_scenario(dt=0.01, followers=[dict(initial_state=[2.0, 0.5], power=0.5),
                                               dict(initial_state=[-1.0, 1.5], power=1.0)])
    sc = base.replace(energy_model="per_update", update_cost=cost)
    c = controller_factory(2, alpha=2.0, energy_offset=0.1, sampling_period=0.05)
    loop = ClosedLoop(sc, c, 2)
    loop.reset(np.random.default_rng(4))
    beta = np.array([0.5, 1.0])
    masks = [np.array([[True, False], [True, True]]), np.array([[True, True], [False, True]]),
             np.array([[True, False], [False, True]])]
    counts = np.zeros((2, 2))
    for r, mask in enumerate(masks):
        for _ in range(5):
            loop.step()
        t = loop.t[:, None]
        w_expected = np.exp(-c.alpha * (c.energy_offset + beta * t + cost * counts))
        np.testing.assert_allclose(loop.energy_weights(), w_expected, rtol=1e-14)
        y = loop.y.copy()
        jump = loop.apply_impulse(mask)
        kU = impulse_increment(loop.space, y, c.gains, w_expected, sc.adjacency, sc.pinning)
        np.testing.assert_allclose(jump, np.where(np.repeat(mask, 2, axis=1), kU, 0.0), rtol=1e-13)
        counts += mask
        np.testing.assert_array_equal(loop.updates, counts)
        assert r < 1 or not np.allclose(loop.energy_weights()[0], loop.energy_weights()[1])
    np.testing.assert_allclose(loop.energy_weights(),
                               np.exp(-c.alpha * (c.energy_offset + beta * loop.t[:, None] + cost * counts)),
                               rtol=1e-14)
    lin = ClosedLoop(base, c, 2)
    lin.reset(np.random.default_rng(4))
    lin.step()
    lin.apply_impulse(np.ones((2, 2), dtype=bool))
    np.testing.assert_allclose(lin.energy_weights(),
                               np.broadcast_to(np.exp(-c.alpha * (c.energy_offset + beta * 0.01)), (2, 2)),
                               rtol=1e-14)


def test_per_update_changes_the_trajectory(linear_scenario, controller_factory):
    sc = linear_scenario()
    c = controller_factory(2, sampling_period=0.05)
    kw = dict(trigger="periodic", paths=4, keep_paths=4, horizon=0.5, seed=0)
    a = simulate(sc, c, **kw)
    b = simulate(sc.replace(energy_model="per_update", update_cost=0.5), c, **kw)
    np.testing.assert_array_equal(a.y[:, :6], b.y[:, :6])   # identical up to the first impulse
    assert np.abs(a.y[:, -1] - b.y[:, -1]).max() > 1e-3
    np.testing.assert_array_equal(b.agent_updates, 10)


# ---------------------------------------------------------------------- divergence
def gbm_follower_scenario(D: float = 1.0, C: float = 0.0, dt: float = 0.01) -> Scenario:
    """Leader at rest at 0; one follower dz = C z dt + D z dW with z(0) = 1."""
    from petic_env import ControllerConfig

    c = ControllerConfig(gains=[0.0], alpha=0.0, energy_offset=0.0, trigger_weight=1.0, sampling_period=0.1,
                         initial_threshold=1.0, trigger_threshold=1.0, decay_rate=1.0, name="zero")
    return Scenario(leader=Leader(C=[[0.0]], D=[[0.0]], initial_state=[0.0]),
                    followers=(Follower(name="f", kind="f", C=[[C]], D=[[D]], Xi=[[1.0]], Phi=[[1.0]],
                                        Theta=[[1.0]], offset=[0.0], initial_state=[1.0]),),
                    adjacency=[[0.0]], pinning=[1.0], dt=dt, horizon=1.0, controllers={"zero": c})


def test_divergence_bound_flags_freezes_and_excludes():
    """A path crossing divergence_bound is flagged at the first crossing, frozen at its last value
    (finite), excluded from mean_square / live_paths, gets no more impulses; others continue."""
    sc = gbm_follower_scenario()
    bound, paths = 4.0, 200
    kw = dict(trigger="periodic", paths=paths, keep_paths=paths, horizon=1.0, seed=8)
    with pytest.warns(SimulationDiverged, match="diverged"):
        res = simulate(sc, "zero", divergence_bound=bound, **kw)
    free = simulate(sc, "zero", divergence_bound=1e300, **kw)   # same noise, never stopped
    div = res.diverged
    assert 0 < div.sum() < paths
    assert np.isnan(res.diverged_time[~div]).all() and np.isfinite(res.diverged_time[div]).all()
    assert np.isfinite(res.x).all() and np.abs(res.x).max() <= bound
    steps = np.rint(res.diverged_time / sc.dt)
    z_free = free.z[:, :, 0]                                   # (paths, T)
    z = res.z[:, :, 0]
    for p in np.flatnonzero(div):
        j = int(steps[p])
        # the unconstrained path first exceeds the bound at step j
        assert np.abs(z_free[p, j]) > bound and np.abs(z_free[p, :j]).max() <= bound
        np.testing.assert_array_equal(z[p, :j], z_free[p, :j])  # identical before
        np.testing.assert_array_equal(z[p, j:], z[p, j - 1])    # frozen after
        assert res.agent_updates[p, 0] == (j - 1) // 10          # no impulses once stopped
    np.testing.assert_array_equal(z[~div], z_free[~div])        # the others are untouched
    np.testing.assert_array_equal(res.agent_updates[~div], 10)
    # live paths and mean squares over the live ones only
    for k in range(len(res.times)):
        live = ~div | (steps > k)
        assert res.live_paths[k] == live.sum()
        sq = res.y[live, k].reshape(live.sum(), -1) ** 2
        np.testing.assert_allclose(res.mean_square[k], sq.sum(axis=1).mean(), rtol=1e-12)
        np.testing.assert_allclose(res.mean_square_se[k], sq.sum(axis=1).std(ddof=1) / math.sqrt(live.sum()),
                                   rtol=1e-10)
    assert np.isfinite(res.mean_square).all()
    assert json.dumps(res.to_json_dict())  # serialisable, with the diverged paths listed
    assert res.to_json_dict()["diverged_paths"] == np.flatnonzero(div).tolist()


def test_non_finite_states_are_stopped():
    """Overflow to inf is caught too (bound = inf): values stay finite, mean_square is NaN only once
    no path is left alive."""
    sc = gbm_follower_scenario(D=0.0, C=3000.0, dt=0.01)      # z_k = 31^k (no noise)
    with pytest.warns(SimulationDiverged), np.errstate(over="ignore", invalid="ignore"):
        res = simulate(sc, "zero", trigger="none", paths=3, keep_paths=3, horizon=3.0,
                       divergence_bound=math.inf, seed=0)
    assert res.diverged.all()
    assert np.isfinite(res.x).all()
    j = int(np.rint(res.diverged_time[0] / sc.dt))
    frozen = res.z[:, -1, 0]
    np.testing.assert_allclose(frozen, 31.0 ** (j - 1), rtol=1e-10)   # the last finite value
    assert frozen.min() > 1e300                                   # stopped only at the overflow
    np.testing.assert_array_equal(res.z[:, j - 1:, 0], frozen[:, None] * np.ones((1, len(res.times) - j + 1)))
    assert res.live_paths[j - 1] == 3 and res.live_paths[j] == 0
    assert np.isnan(res.mean_square[j:]).all() and np.isfinite(res.mean_square[:100]).all()


# ---------------------------------------------------------------------- determinism
def test_same_seed_same_arrays(uav_ugv):
    kw = dict(paths=6, keep_paths=6, horizon=0.6)
    a = simulate(uav_ugv, "petic-delay", seed=1, **kw)
    b = simulate(uav_ugv, "petic-delay", seed=1, **kw)
    g = simulate(uav_ugv, "petic-delay", rng=np.random.default_rng(1), **kw)
    d = simulate(uav_ugv, "petic-delay", seed=2, **kw)
    for name in ("y", "x", "z", "W", "fired", "mean_square", "agent_updates"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        np.testing.assert_array_equal(getattr(a, name), getattr(g, name))
    assert not np.array_equal(a.y, d.y)
    np.testing.assert_array_equal(a.y[:, 0], d.y[:, 0])   # same initial value
    assert np.all(np.abs(a.y[:, -1] - d.y[:, -1]).max(axis=(1, 2)) > 0)


def test_independent_noise_runs_and_differs(uav_ugv, linear_scenario, controller_factory):
    """noise='independent' runs, is seeded too, and differs from 'shared'. Oracle: two followers
    with the same C, D and the same z(0), uncontrolled, have z_1 == z_2 for all t under one
    shared Wiener process, and not under independent ones."""
    kw = dict(paths=6, keep_paths=6, horizon=0.6, seed=1, trigger="periodic")
    shared = simulate(uav_ugv, "petic-delay", **kw)
    indep = simulate(uav_ugv.replace(noise="independent"), "petic-delay", **kw)
    assert np.isfinite(indep.y).all() and not indep.diverged.any()
    assert not np.allclose(shared.y[:, -1], indep.y[:, -1])
    np.testing.assert_array_equal(indep.y, simulate(uav_ugv.replace(noise="independent"), "petic-delay", **kw).y)
    twins = linear_scenario(followers=[dict(initial_state=[2.0, 0.5]), dict(initial_state=[2.0, 0.5])])
    c = controller_factory(2)
    kw = dict(trigger="none", paths=4, keep_paths=4, horizon=0.5, seed=2)
    r_sh = simulate(twins, c, **kw)
    r_in = simulate(twins.replace(noise="independent"), c, **kw)
    np.testing.assert_array_equal(r_sh.z_of(0), r_sh.z_of(1))
    assert np.abs(r_in.z_of(0)[:, -1] - r_in.z_of(1)[:, -1]).min() > 1e-6


# ---------------------------------------------------------------------- result and arguments
def test_result_layout(uav_ugv):
    res = simulate(uav_ugv, "petic-delay", paths=5, keep_paths=3, horizon=0.3, record_every=7, seed=0)
    n_steps = 100
    np.testing.assert_allclose(res.times, np.r_[np.arange(0, n_steps + 1, 7), n_steps] * uav_ugv.dt)
    assert res.y.shape == (3, len(res.times), 4, 6) and res.x.shape == (3, len(res.times), 26)
    assert res.z.shape == (3, len(res.times), 20) and res.fired.shape == (3, 3) and res.updates.shape == (5,)
    assert res.z_of(2).shape[-1] == 4 and res.x_of(0).shape[-1] == 6 and res.leader.shape[-1] == 6
    # x_i = z_i + Xi_i x_0 + x_i*
    f = uav_ugv.followers[2]
    np.testing.assert_allclose(res.x_of(2), res.z_of(2) + res.leader @ f.Xi.T + f.offset, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(res.x[:, 0], np.broadcast_to(
        np.concatenate([uav_ugv.leader.initial_state] + [g.initial_state for g in uav_ugv.followers]), (3, 26)),
        rtol=1e-14)
    assert res.meta["horizon"] == pytest.approx(0.3) and res.agent_names == uav_ugv.agent_names
    assert res.live_paths.tolist() == [5] * len(res.times)


def test_reset_paths(uav_ugv):
    loop = ClosedLoop(uav_ugv, uav_ugv.controller("petic-delay"), 3)
    loop.reset(np.random.default_rng(0))
    for _ in range(20):
        loop.step()
    loop.apply_impulse(np.ones((3, 4), dtype=bool))
    mask = np.array([False, True, False])
    S_other = loop.S[~mask].copy()
    loop.reset_paths(mask)
    np.testing.assert_array_equal(loop.S[1], loop.model.initial_state)
    assert loop.k.tolist() == [20, 0, 20] and loop.updates[1].sum() == 0
    np.testing.assert_array_equal(loop.S[~mask], S_other)
    np.testing.assert_allclose(loop.delayed_virtual()[1], loop.y[1], rtol=1e-14)


@pytest.mark.parametrize(("kwargs", "field"), [
    (dict(trigger="pettm"), "trigger"),
    (dict(model="exact"), "model"),
    (dict(scheme="rk4"), "scheme"),
    (dict(paths=0), "paths"),
    (dict(paths=2.5), "paths"),
    (dict(horizon=-1.0), "horizon"),
    (dict(horizon=float("nan")), "horizon"),
    (dict(horizon=1e300), "horizon"),
    (dict(threads=0), "threads"),
    (dict(threads=10_000), "threads"),
    (dict(threads=1, engine="reference"), "threads"),
    (dict(record_every=0), "record_every"),
    (dict(divergence_bound=0.0), "divergence_bound"),
    (dict(controller="petic-typo"), "controller"),
])
def test_simulate_argument_errors(uav_ugv, kwargs, field):
    kwargs = {"controller": "petic-delay", **kwargs}
    controller = kwargs.pop("controller")
    with pytest.raises(ConfigError) as info:
        simulate(uav_ugv, controller, **kwargs)
    assert info.value.field == field and str(info.value).startswith(field + ": ")


def test_simulate_controller_errors(linear_scenario, controller_factory, uav_ugv):
    with pytest.raises(ConfigError) as info:
        simulate(linear_scenario())                                    # no presets
    assert info.value.field == "controller"
    with pytest.raises(ConfigError) as info:
        simulate(uav_ugv, controller_factory(4, sampling_period=0.01))  # 0.01 / 0.003 not whole
    assert info.value.field == "controller.sampling_period"
    res = simulate(uav_ugv, paths=1, horizon=0.01)                     # default: the certified preset
    assert res.meta["controller"] == "certified"


@pytest.mark.parametrize("engine", ["fast", "reference"])
def test_kept_paths_are_distinct_paths_of_the_first_block(uav_ugv, engine):
    """keep_paths larger than the first block keeps that block's paths (no duplicated rows, no error)."""
    r = simulate(uav_ugv, "certified", paths=4, horizon=0.03, path_block=2, keep_paths=4, engine=engine)
    assert r.x.shape[0] == 2
    assert not np.allclose(r.x[0, -1], r.x[1, -1])


def test_progress_bar_moves_within_one_block(uav_ugv, monkeypatch):
    """The fast engine reports after each kernel call, not once per block of paths."""
    import tqdm.auto

    calls = []
    real = tqdm.auto.tqdm

    class Spy(real):
        def update(self, n=1):  # noqa: ANN001, ANN202
            calls.append(n)
            return super().update(n)

    monkeypatch.setattr(tqdm.auto, "tqdm", Spy)
    simulate(uav_ugv, "certified", paths=4096, horizon=3.0, progress=True)  # one block, 128 steps a call
    assert len([n for n in calls if n > 0]) >= 7 and sum(calls) == 4096 * 1000



def test_horizon_below_dt_is_refused_naming_horizon(uav_ugv):
    """``ceil(T / dt)`` would make a horizon below ``dt`` one step of ``dt``: refused, naming the minimum."""
    from petic_env.errors import ConfigError
    from petic_env.simulate import estimate_seconds, path_steps_per_second

    with pytest.raises(ConfigError, match=r"^horizon: expected a horizon >= dt = 0.003 s") as exc:
        simulate(uav_ugv, "petic", paths=1, horizon=0.001)
    assert exc.value.field == "horizon"
    assert simulate(uav_ugv, "petic", paths=1, horizon=0.003).meta["steps"] == 1  # dt itself is fine
    # the estimate behind the CLI's --yes refusal: conservative rates per engine, growing with the block
    assert path_steps_per_second("fast", 1) < path_steps_per_second("fast", 100) < path_steps_per_second("fast", 10**6)
    assert estimate_seconds(10**9, 1667, "fast") > 86_400 > estimate_seconds(10**6, 1667, "fast")
