"""Impulse laws (00)/(000) in component and matrix form, and the paper's literal eq. (06)
ordering (petic_env/impulse.py)."""

from __future__ import annotations

import numpy as np
import pytest

from petic_env import ConfigError
from petic_env.impulse import consensus_error, impulse_increment, impulse_matrix, paper_matrix_form
from petic_env.topology import consensus_matrix, edge_weights, energy_consumption, paper_H
from petic_env.virtual_state import VirtualSpace


def space_of(scenario) -> VirtualSpace:
    return VirtualSpace([f.Phi for f in scenario.followers], [f.Theta for f in scenario.followers])


def weights_at(scenario, controller, t: float) -> np.ndarray:
    """e^{-alpha (tau + beta_i t)} at time t, (N,)."""
    beta = np.array([f.power for f in scenario.followers])
    return np.exp(-controller.alpha * (controller.energy_offset + beta * t))


def test_consensus_error_equals_hand_loop(uav_ugv):
    """e_i = sum_j a_ij (y_i - y_j) + b_i y_i, written out as a loop."""
    rng = np.random.default_rng(0)
    A = rng.uniform(size=(4, 4)) * (rng.uniform(size=(4, 4)) < 0.6)
    np.fill_diagonal(A, 0.0)
    b = np.array([0.7, 0.0, 1.3, 0.0])
    y = rng.normal(size=(3, 4, 5))
    expected = np.zeros_like(y)
    for batch in range(3):
        for i in range(4):
            acc = b[i] * y[batch, i]
            for j in range(4):
                acc = acc + A[i, j] * (y[batch, i] - y[batch, j])
            expected[batch, i] = acc
    np.testing.assert_allclose(consensus_error(y, A, b), expected, rtol=1e-13, atol=1e-14)
    # the same on the example's graph
    yy = rng.normal(size=(2, 4, 6))
    A, b = uav_ugv.adjacency, uav_ugv.pinning
    loop = np.array([[b[i] * yy[k, i] + sum(A[i, j] * (yy[k, i] - yy[k, j]) for j in range(4))
                      for i in range(4)] for k in range(2)])
    np.testing.assert_allclose(consensus_error(yy, A, b), loop, rtol=1e-13, atol=1e-14)


def test_impulse_increment_by_hand(uav_ugv):
    """k_i U_i = k_i e^{-alpha tau_i} Theta_i e_i per follower."""
    c = uav_ugv.controller("petic")
    sp = space_of(uav_ugv)
    y = np.random.default_rng(1).normal(size=(2, 4, 6))
    w = weights_at(uav_ugv, c, 0.45)
    kU = impulse_increment(sp, y, c.gains, w, uav_ugv.adjacency, uav_ugv.pinning)
    e = consensus_error(y, uav_ugv.adjacency, uav_ugv.pinning)
    parts = sp.split(kU)
    for i, f in enumerate(uav_ugv.followers):
        np.testing.assert_allclose(parts[i], c.gains[i] * w[i] * e[:, i] @ f.Theta.T, rtol=1e-13)
    # per-path gains/weights of shape (B, N)
    gains = np.stack([c.gains, 2 * c.gains])
    kU2 = impulse_increment(sp, y, gains, np.stack([w, w]), uav_ugv.adjacency, uav_ugv.pinning)
    np.testing.assert_allclose(kU2[0], kU[0], rtol=1e-15)
    np.testing.assert_allclose(kU2[1], 2 * kU[1], rtol=1e-13)


@pytest.mark.parametrize("in_range", [True, False])
@pytest.mark.parametrize("preset", ["petic", "petic-delay"])
def test_matrix_form_equals_component_form(uav_ugv, preset, in_range):
    """(I + J) y = y + Phi(k U(y)) for y in range(Phi) and for arbitrary y (additive form)."""
    c = uav_ugv.controller(preset)
    sp = space_of(uav_ugv)
    rng = np.random.default_rng(2)
    y = sp.to_virtual(rng.normal(size=(6, 20))) if in_range else rng.normal(size=(6, 4, 6))
    w = weights_at(uav_ugv, c, 1.234)
    M = impulse_matrix(sp, c.gains, w, uav_ugv.adjacency, uav_ugv.pinning, form="additive")
    kU = impulse_increment(sp, y, c.gains, w, uav_ugv.adjacency, uav_ugv.pinning)
    component = y.reshape(6, 24) + kU @ sp.Phi.T
    np.testing.assert_allclose(y.reshape(6, 24) @ M.T, component, rtol=1e-12, atol=1e-12)


def test_reset_form_matrix(uav_ugv):
    """Reset form (printed eq. (15)): y(t_s) = J y_hat = Phi(k U(y_hat))."""
    c = uav_ugv.controller("petic-delay")
    sp = space_of(uav_ugv)
    y_hat = sp.to_virtual(np.random.default_rng(3).normal(size=(4, 20)))
    w = weights_at(uav_ugv, c, 0.36)
    J = impulse_matrix(sp, c.gains, w, uav_ugv.adjacency, uav_ugv.pinning, form="reset")
    kU = impulse_increment(sp, y_hat, c.gains, w, uav_ugv.adjacency, uav_ugv.pinning)
    np.testing.assert_allclose(y_hat.reshape(4, 24) @ J.T, kU @ sp.Phi.T, rtol=1e-12, atol=1e-12)
    additive = impulse_matrix(sp, c.gains, w, uav_ugv.adjacency, uav_ugv.pinning, form="additive")
    np.testing.assert_allclose(additive - np.eye(24), J, rtol=0, atol=1e-15)


def test_matrix_form_explicit_structure():
    """N = 2, m = n = 1, Phi = Theta = 1: I + diag(k w) (L + B), by hand."""
    sp = VirtualSpace([np.eye(1), np.eye(1)], [np.eye(1), np.eye(1)])
    A = np.array([[0.0, 2.0], [0.0, 0.0]])
    b = np.array([0.0, 1.0])
    k, w = np.array([-0.5, -0.25]), np.array([0.8, 0.5])
    # L + B = [[2, -2], [0, 1]]
    expected = np.eye(2) + np.diag(k * w) @ np.array([[2.0, -2.0], [0.0, 1.0]])
    np.testing.assert_allclose(impulse_matrix(sp, k, w, A, b), expected, rtol=1e-15)


def test_paper_literal_ordering_differs_for_the_example(uav_ugv):
    """Eq. (06) literally (e^{-alpha Gamma} K H~ Phi Theta): projecting by Phi Theta *before* the
    coupling lets a UGV pick up its UAV neighbours' altitude components, so its virtual state
    leaves range(Phi_i); the component-form matrix keeps it in range. Same H = L + B in both, so
    only the ordering differs."""
    c = uav_ugv.controller("petic")
    sp = space_of(uav_ugv)
    w = weights_at(uav_ugv, c, 0.5)
    A, b = uav_ugv.adjacency, uav_ugv.pinning
    J = impulse_matrix(sp, c.gains, w, A, b, form="reset")
    J_paper = paper_matrix_form(sp, c.gains, w, consensus_matrix(A, b))
    assert not np.allclose(J, J_paper)
    y = sp.to_virtual(np.random.default_rng(4).normal(size=(3, 20))).reshape(3, 24)
    jump_paper = (y @ J_paper.T).reshape(3, 4, 6)
    jump = (y @ J.T).reshape(3, 4, 6)
    # UGVs (followers 2, 3): components 2 and 5 are outside range(Phi_i)
    assert np.abs(jump_paper[:, 2, [2, 5]]).min() > 0          # ugv_0 hears uav_0 (altitude leaks)
    np.testing.assert_array_equal(jump[:, 2:4, [2, 5]], 0.0)
    # the UAV rows agree (Phi_i = Theta_i = I for them)
    np.testing.assert_allclose(jump_paper[:, :2], jump[:, :2], rtol=1e-12, atol=1e-12)
    # and with the printed H = -L + B the literal form also flips the Laplacian's sign
    J_printed = paper_matrix_form(sp, c.gains, w, paper_H(A, b))
    assert not np.allclose(J_printed, J_paper)


def test_paper_form_agrees_when_every_phi_is_identity():
    """With Phi_i = Theta_i = I the orderings coincide: paper form (with L + B) = J."""
    rng = np.random.default_rng(5)
    N, m = 3, 4
    sp = VirtualSpace([np.eye(m)] * N, [np.eye(m)] * N)
    A = np.array([[0.0, 1.0, 0.0], [0.5, 0.0, 2.0], [0.0, 1.0, 0.0]])
    b = np.array([1.0, 0.0, 0.3])
    k = -rng.uniform(size=N)
    tau = energy_consumption(0.7, 0.1, np.array([0.1, 0.2, 0.3]))
    w = edge_weights(2.0, tau)
    np.testing.assert_allclose(paper_matrix_form(sp, k, w, consensus_matrix(A, b)),
                               impulse_matrix(sp, k, w, A, b, form="reset"), rtol=1e-13, atol=1e-15)


def test_unknown_impulse_form(uav_ugv):
    sp = space_of(uav_ugv)
    with pytest.raises(ConfigError) as info:
        impulse_matrix(sp, np.ones(4), np.ones(4), uav_ugv.adjacency, uav_ugv.pinning, form="multiplicative")
    assert info.value.field == "impulse_form"
