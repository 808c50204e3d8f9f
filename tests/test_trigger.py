"""Periodic event-triggering mechanism, eqs. (007)/(07): W(y) = e^{gamma t} y^T P y, the firing
rule, and event times on the example (petic_env/trigger.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from petic_env import ClosedLoop, SimulationDiverged, simulate
from petic_env.trigger import PeriodicEventTrigger, lyapunov_W


def hand_W(y: np.ndarray, P: np.ndarray, gamma: float, t) -> np.ndarray:
    flat = y.reshape(y.shape[0], -1)
    return np.array([math.exp(gamma * float(np.broadcast_to(t, (len(flat),))[b])) * flat[b] @ P @ flat[b]
                     for b in range(len(flat))])


# ---------------------------------------------------------------------- W
def test_lyapunov_W_matrix_and_scalar_P():
    """W(y(t)) = e^{gamma t} y^T P y; a scalar p means P = p I."""
    rng = np.random.default_rng(0)
    y = rng.normal(size=(5, 3, 2))
    Q = rng.normal(size=(6, 6))
    P = Q @ Q.T + 6 * np.eye(6)
    np.testing.assert_allclose(lyapunov_W(y, P, 0.3, 2.0), hand_W(y, P, 0.3, 2.0), rtol=1e-13)
    np.testing.assert_allclose(lyapunov_W(y.reshape(5, 6), P, 0.3, 2.0), hand_W(y, P, 0.3, 2.0), rtol=1e-13)
    np.testing.assert_allclose(lyapunov_W(y, 0.95, 0.3, 2.0), hand_W(y, 0.95 * np.eye(6), 0.3, 2.0), rtol=1e-13)
    t = np.linspace(0.0, 1.0, 5)
    np.testing.assert_allclose(lyapunov_W(y, P, 0.3, t), hand_W(y, P, 0.3, t), rtol=1e-13)
    # a concrete number: y = (1, 2), P = diag(1, 3), gamma = ln 2, t = 1 -> 2 * (1 + 12) = 26
    assert lyapunov_W(np.array([[1.0, 2.0]]), np.diag([1.0, 3.0]), math.log(2.0), 1.0)[0] == pytest.approx(26.0)


# ---------------------------------------------------------------------- firing rule
def test_first_reference_is_psi1_W0():
    """Eq. (007): before the first event the level is psi_1 W(y(0)) (W at t = 0)."""
    P = np.diag([1.0, 2.0])
    tr = PeriodicEventTrigger(P, gamma=0.5, psi1=1.4, psi2=1.1)
    y0 = np.array([[1.0, 1.0], [2.0, 0.0]])
    tr.reset(y0)
    np.testing.assert_allclose(tr.reference, 1.4 * np.array([3.0, 4.0]))


def test_fires_iff_W_exceeds_reference_strictly():
    """fire = W(y(t)) > psi W(y(t_s)); exact equality does not fire."""
    tr = PeriodicEventTrigger(np.eye(1), gamma=1.0, psi1=4.0, psi2=1.5)
    tr.reset(np.ones((3, 1)))                       # W(y(0)) = 1, level 4
    fire, W = tr.check(np.array([[2.0], [2.0 - 1e-9], [2.0 + 1e-9]]), 0.0)
    np.testing.assert_array_equal(W, [4.0, (2.0 - 1e-9) ** 2, (2.0 + 1e-9) ** 2])
    assert fire.tolist() == [False, False, True]
    # at t > 0 the factor e^{gamma t} counts: y = 2 e^{-t/2} (1 -+ 1e-9)
    t = 0.7
    y = 2.0 * math.exp(-t / 2) * np.array([[1 - 1e-9], [1 + 1e-9], [0.0]])
    fire, W = tr.check(y, t)
    assert fire.tolist() == [False, True, False]
    np.testing.assert_allclose(W, [4.0 * (1 - 1e-9) ** 2, 4.0 * (1 + 1e-9) ** 2, 0.0], rtol=1e-13)


def test_reference_after_impulse_is_psi2_W_post():
    """Eq. (07): after an impulse at t_s the level is psi_2 W(y(t_s^+)) with W at time t_s;
    paths that did not fire keep their old level (and psi_1)."""
    P = 2.0
    tr = PeriodicEventTrigger(P, gamma=0.2, psi1=1.4, psi2=np.array([1.1, 1.2, 1.3]))
    tr.reset(np.array([[1.0], [1.0], [1.0]]))
    y_post = np.array([[0.5], [3.0], [0.1]])
    fired = np.array([True, False, True])
    tr.after_impulse(fired, y_post, 0.9)
    W_post = math.exp(0.2 * 0.9) * 2.0 * y_post[:, 0] ** 2
    np.testing.assert_allclose(tr.reference, [1.1 * W_post[0], 1.4 * 2.0, 1.3 * W_post[2]], rtol=1e-14)
    np.testing.assert_array_equal(tr.psi, [1.1, 1.4, 1.3])
    # a later fire of path 1 switches it to its psi_2
    tr.after_impulse(np.array([False, True, False]), y_post, 1.8)
    assert tr.psi[1] == 1.2
    assert tr.reference[1] == pytest.approx(1.2 * math.exp(0.2 * 1.8) * 2.0 * 9.0)


# ---------------------------------------------------------------------- on the example
def reference_petm_run(scenario, controller, paths: int, horizon: float, seed: int):
    """An independent PETIC loop built from ClosedLoop primitives and a hand-written W, drawing
    the noise in the same order as simulate (one standard normal block per step)."""
    loop = ClosedLoop(scenario, controller, paths)
    loop.reset(np.random.default_rng(seed))
    P = controller.weight_matrix(loop.N * loop.m)
    g = controller.decay_rate
    ref = controller.initial_threshold * hand_W(loop.y, P, g, 0.0)
    n_steps = math.ceil(horizon / scenario.dt - 1e-9)
    fired = []
    for step in range(1, n_steps + 1):
        loop.step()
        if step % loop.period_steps == 0:
            t = step * scenario.dt
            fire = (hand_W(loop.y, P, g, t) > ref) & loop.alive
            if fire.any():
                loop.apply_impulse(np.repeat(fire[:, None], loop.N, axis=1))
            ref = np.where(fire, controller.trigger_threshold * hand_W(loop.y, P, g, t), ref)
            fired.append(fire)
    return np.array(fired).T


def check_event_times(res, delta: float) -> None:
    for path in range(res.fired.shape[0]):
        ev = res.event_times(path)
        if ev.size == 0:
            continue
        ratio = ev / delta
        np.testing.assert_allclose(ratio, np.round(ratio), rtol=0, atol=1e-9)  # multiples of Delta
        assert ev[0] >= delta - 1e-12                                         # t_0 != 0
        assert np.all(np.diff(ev) >= delta - 1e-12)                          # no Zeno
    assert res.updates[:res.fired.shape[0]].tolist() == res.fired.sum(axis=1).tolist()  # fired: the kept paths


def test_petm_events_on_petic_delay(uav_ugv):
    """petic-delay preset (stable): events only at sampling instants, inter-event >= Delta, and the
    fired pattern equals an independent re-implementation of (007)/(07)."""
    c = uav_ugv.controller("petic-delay")
    res = simulate(uav_ugv, c, paths=32, horizon=3.0, seed=7, keep_paths=32)
    assert not res.diverged.any()
    check_event_times(res, c.sampling_period)
    assert res.updates.min() >= 1
    # not every sampling instant fires (it is event-triggered, not periodic)
    assert res.fired.mean() < 0.9
    np.testing.assert_array_equal(res.fired, reference_petm_run(uav_ugv, c, 32, 3.0, 7))
    # all four followers update together at each event
    np.testing.assert_array_equal(res.agent_updates, np.repeat(res.updates[:, None], 4, axis=1))
    # recorded W of the kept paths is e^{gamma t} y^T P y
    P = c.weight_matrix(24)
    for k in (0, 5):
        np.testing.assert_allclose(res.W[k], hand_W(res.y[k], P, c.decay_rate, res.times), rtol=1e-12)


def test_petm_events_on_petic_printed(uav_ugv):
    """petic preset as printed: many paths diverge (hence pytest.warns); the event-time
    properties hold on all of them, diverged ones included, and the pattern matches the
    reference loop."""
    c = uav_ugv.controller("petic")
    with pytest.warns(SimulationDiverged):
        res = simulate(uav_ugv, c, paths=32, horizon=1.5, seed=1, keep_paths=32)
    assert res.diverged.any()
    check_event_times(res, c.sampling_period)
    assert res.updates.max() >= 1
    np.testing.assert_array_equal(res.fired, reference_petm_run(uav_ugv, c, 32, 1.5, 1))
    # a diverged path stops firing after it is stopped
    for path in np.flatnonzero(res.diverged):
        ev = res.event_times(path)
        assert ev.size == 0 or ev[-1] <= res.diverged_time[path]


def test_petm_with_a_stable_local_controller(uav_ugv):
    """Test-local mild gains: no divergence on a longer horizon, same event-time properties."""
    c = uav_ugv.controller("petic").replace(gains=np.full(4, -0.2), name="mild")
    res = simulate(uav_ugv, c, paths=16, horizon=3.0, seed=2, keep_paths=16)
    assert not res.diverged.any()
    check_event_times(res, c.sampling_period)
    np.testing.assert_array_equal(res.fired, reference_petm_run(uav_ugv, c, 16, 3.0, 2))


def test_periodic_and_none_triggers(uav_ugv):
    c = uav_ugv.controller("petic-delay")
    res = simulate(uav_ugv, c, trigger="periodic", paths=4, horizon=0.9, seed=0)
    assert res.fired.all() and res.fired.shape == (4, 10)
    np.testing.assert_allclose(res.sample_times, c.sampling_period * np.arange(1, 11), rtol=1e-12)
    res = simulate(uav_ugv, c, trigger="none", paths=4, horizon=0.9, seed=0)
    assert not res.fired.any() and res.agent_updates.sum() == 0
