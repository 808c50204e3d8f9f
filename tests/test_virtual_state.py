"""Virtual state space (section II-D): y_i = Phi_i z_i, z_i = Theta_i y_i (Remark 4),
and y staying in range(Phi) along simulations (petic_env/virtual_state.py)."""

from __future__ import annotations

import numpy as np
import pytest

from petic_env import simulate
from petic_env.virtual_state import VirtualSpace


def space_of(scenario) -> VirtualSpace:
    return VirtualSpace([f.Phi for f in scenario.followers], [f.Theta for f in scenario.followers])


def test_block_structure(uav_ugv):
    sp = space_of(uav_ugv)
    assert (sp.N, sp.m, sp.dims) == (4, 6, [6, 6, 4, 4])
    np.testing.assert_array_equal(sp.offsets, [0, 6, 12, 16, 20])
    assert sp.Phi.shape == (24, 20) and sp.Theta.shape == (20, 24)
    np.testing.assert_array_equal(sp.Theta @ sp.Phi, np.eye(20))  # Assumption 4, stacked
    np.testing.assert_array_equal(sp.Phi[12:18, 12:16], uav_ugv.followers[2].Phi)


def test_round_trip_z_to_y_to_z(uav_ugv):
    """Remark 4: from_virtual(to_virtual(z)) == z, for any batch shape."""
    sp = space_of(uav_ugv)
    z = np.random.default_rng(0).normal(size=(5, 3, 20))
    y = sp.to_virtual(z)
    assert y.shape == (5, 3, 4, 6)
    np.testing.assert_array_equal(sp.from_virtual(y), z)
    # agent-major layout: y[..., i, :] = Phi_i z_i
    parts = sp.split(z)
    for i, f in enumerate(uav_ugv.followers):
        np.testing.assert_array_equal(y[..., i, :], parts[i] @ f.Phi.T)


def test_round_trip_with_a_non_selection_embedding():
    """A general full-rank Phi_i with Theta_i = pinv(Phi_i)."""
    rng = np.random.default_rng(1)
    Phis = [rng.normal(size=(4, 2)), rng.normal(size=(4, 3)), np.eye(4)]
    Thetas = [np.linalg.pinv(P) for P in Phis]
    sp = VirtualSpace(Phis, Thetas)
    z = rng.normal(size=(10, 9))
    np.testing.assert_allclose(sp.from_virtual(sp.to_virtual(z)), z, rtol=1e-12, atol=1e-12)
    # y -> z -> y is the projection onto range(Phi): idempotent, and identity on range(Phi)
    y = rng.normal(size=(10, 3, 4))
    proj = sp.to_virtual(sp.from_virtual(y))
    np.testing.assert_allclose(sp.to_virtual(sp.from_virtual(proj)), proj, rtol=1e-12, atol=1e-12)
    assert not np.allclose(proj, y)


@pytest.mark.parametrize(("preset", "horizon", "model"), [
    ("petic-delay", 2.0, "analysis"),
    ("petic-delay", 1.0, "physical"),
    ("petic", 0.2, "analysis"),
])
def test_ugv_virtual_state_stays_in_range_of_phi(uav_ugv, preset, horizon, model):
    """The UGVs' Phi_i has zero rows 2 and 5 (no altitude); along the closed loop with impulses
    their virtual components 2 and 5 must stay exactly 0, and y_i = Phi_i Theta_i y_i."""
    res = simulate(uav_ugv, preset, paths=16, keep_paths=16, horizon=horizon, seed=3, model=model)
    assert res.updates.sum() > 0  # impulses actually happened
    assert not res.diverged.any()
    ugv_y = res.y[:, :, 2:4, :]                                  # (K, T, 2, 6)
    np.testing.assert_array_equal(ugv_y[..., [2, 5]], 0.0)
    assert np.abs(ugv_y[..., [0, 1, 3, 4]]).max() > 0
    for i, f in enumerate(uav_ugv.followers):
        np.testing.assert_allclose(res.y[:, :, i, :] @ (f.Phi @ f.Theta).T, res.y[:, :, i, :], rtol=0, atol=0)
