"""Theory quantities (Assumptions 5-9, Theorems 1-2, Remarks 9 and 13) against hand computations."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from petic_env import ConfigError, Nonlinearity
from petic_env.cli import main
from petic_env.theory import (
    analyse,
    bound_constant,
    certified_rate,
    delayed_certified_rate,
    delayed_jump_gain,
    delayed_jump_gain_uniform,
    drift_rate,
    full_space_obstruction,
    jump_gain,
    jump_gain_uniform,
    mean_square_bound,
    power_for_theorem2,
    sampling_instants,
    system_matrices,
)
from tests.conftest import make_controller, make_linear_scenario


def scalar_scenario(c=0.4, d=0.5, b=2.0, lip=0.3, power=0.01):
    """One follower with n = m = 1: dz = (c z + f(z)) dt + d z dw, f(z) = lip * z."""
    f = dict(C=[[c]], D=[[d]], Xi=np.eye(1), Phi=np.eye(1), Theta=np.eye(1), offset=[0.0], initial_state=[1.0],
             nonlinearity=Nonlinearity(kind="linear", matrix=np.array([[lip]])), power=power)
    return make_linear_scenario(C0=[[c]], D0=[[d]], leader_x0=(0.0,), followers=[f], adjacency=[[0.0]],
                                pinning=[b])


def two_agent_scenario(powers=(0.0, 0.0)):
    """Two scalar followers: agent 0 hears agent 1, agent 1 hears the leader: L + B = [[1, -1], [0, 1]]."""
    fs = [dict(C=[[0.2]], D=[[0.1]], Xi=np.eye(1), Phi=np.eye(1), Theta=np.eye(1), offset=[0.0],
               initial_state=[1.0 + k], power=powers[k]) for k in range(2)]
    return make_linear_scenario(C0=[[0.2]], D0=[[0.1]], leader_x0=(0.0,), followers=fs,
                                adjacency=[[0.0, 1.0], [0.0, 0.0]], pinning=[0.0, 1.0])


# ---------------------------------------------------------------------- scalar agent
@pytest.mark.parametrize("p", [0.5, 1.0, 2.0])
def test_drift_rate_scalar(p):
    # Assumption 6: lambda = (2 p c + p d^2 + p^2 + L^2) / p
    c, d, L = 0.4, 0.5, 0.3
    mats = system_matrices(scalar_scenario(c, d, lip=L))
    assert mats.lipschitz.tolist() == [pytest.approx(L)]
    assert drift_rate(mats, p) == pytest.approx(2 * c + d * d + p + L * L / p)


def test_drift_rate_clipped_at_zero():
    mats = system_matrices(scalar_scenario(c=-3.0, d=0.1, lip=0.0))
    assert drift_rate(mats, 1.0) == 0.0  # lambda = max{0, -6 + 0.01 + 1}


def test_jump_gain_scalar():
    # lambda_1 = (e^{alpha tau} + k b)^2 for any p
    mats = system_matrices(scalar_scenario(b=2.0))
    a, tau, k = 3.0, 0.1, -0.4
    expected = (math.exp(0.3) - 0.8) ** 2
    assert jump_gain(mats, [k], a, tau, 0.7) == pytest.approx(expected)
    assert delayed_jump_gain(mats, [k], 0.7) == pytest.approx(0.64)


def test_rates_by_hand():
    lam, lam1, a, tau, psi2, D = 2.0, 0.5, 3.0, 0.1, 1.1, 0.05
    assert certified_rate(lam, lam1, a, tau, psi2, D) == pytest.approx(
        (0.6 - math.log(1.1) - math.log(0.5) - 0.1) / 0.05)
    # Remark 13
    assert delayed_certified_rate(lam, 1.2, 10.0, 0.2, psi2, D) == pytest.approx(
        ((4.0 - 2.0) * 0.05 - math.log(1.1) - math.log(1.2)) / 0.1)
    assert certified_rate(lam, 0.0, a, tau, psi2, D) == math.inf
    with pytest.raises(ConfigError, match="Delta"):
        certified_rate(lam, lam1, a, tau, psi2, 0.0)


def test_remark9_gamma_bar_gives_condition():
    lam, lam1, a, tau, psi2, D = 2.0, 0.5, 3.0, 0.1, 1.1, 0.05
    g = certified_rate(lam, lam1, a, tau, psi2, D)
    assert psi2 * lam1 * math.exp((lam + g) * D - 2 * a * tau) == pytest.approx(1.0)


def test_bound_constant_by_hand():
    P = np.diag([1.0, 4.0])
    assert bound_constant(2.0, 0.5, 0.1, 1.4, P) == pytest.approx(1.4 * math.exp(0.25) * 4.0)
    assert bound_constant(2.0, 0.5, 0.1, 1.4, 0.95) == pytest.approx(1.4 * math.exp(0.25))
    np.testing.assert_allclose(mean_square_bound([0.0, 1.0], 3.0, 0.5, 2.0), [6.0, 6.0 * math.exp(-0.5)])


def test_analyse_scalar_matches_hand():
    s = scalar_scenario(c=0.4, d=0.5, b=2.0, lip=0.3)
    ctrl = make_controller(1, gains=[-0.45], alpha=3.0, energy_offset=0.1, trigger_weight=1.0,
                           sampling_period=0.05, trigger_threshold=1.01, decay_rate=0.1)
    rep = analyse(s, ctrl, case="petic")
    lam = 0.8 + 0.25 + 1.0 + 0.09
    lam1 = (math.exp(0.3) - 0.9) ** 2
    gbar = (0.6 - math.log(1.01) - math.log(lam1) - lam * 0.05) / 0.05
    assert rep.quantities["lambda"] == pytest.approx(lam)
    assert rep.quantities["lambda_1"] == pytest.approx(lam1)
    assert rep.quantities["gamma_bar"] == pytest.approx(gbar)
    assert rep.assumptions["Assumption 6"] == (gbar > 0)
    assert rep.certified == (gbar > 0 and 0.1 <= rep.quantities["gamma_bar uniform on [0,T]"])


# ---------------------------------------------------------------------- two agents
def test_jump_gain_two_agents_both_signs():
    mats = system_matrices(two_agent_scenario())
    # X = I + diag(k)(L+B) = [[0.5, 0.5], [0, 0]]: X^T X has eigenvalues 0 and 0.5
    assert jump_gain(mats, [-0.5, -1.0], 1.0, 0.0, 1.0) == pytest.approx(0.5)
    # printed sign: -L + B = [[-1, 1], [0, 1]]: X = [[1.5, -0.5], [0, 0]], lambda_max = 2.5
    assert jump_gain(mats, [-0.5, -1.0], 1.0, 0.0, 1.0, H="-L+B") == pytest.approx(2.5)
    # P = diag(1, 4): lambda_max(X^T P X P^-1) of X = [[0.5, 0.5], [0, 0]]
    P = np.diag([1.0, 4.0])
    X = np.array([[0.5, 0.5], [0.0, 0.0]])
    expected = max(np.linalg.eigvals(X.T @ P @ X @ np.linalg.inv(P)).real)
    assert jump_gain(mats, [-0.5, -1.0], 1.0, 0.0, P) == pytest.approx(expected)
    assert expected == pytest.approx(0.25 + 0.25 / 4)  # trace of the rank-one product


def test_uniform_jump_gain_time_varying_weights():
    # weights e^{-alpha beta_i t}: at t = 1 with alpha = 1, beta = (1, 0): w = (e^-1, 1)
    mats = system_matrices(two_agent_scenario())
    k = np.array([-0.5, -1.0])
    w = np.array([math.exp(-1.0), 1.0])
    X = np.eye(2) + np.diag(w * k) @ np.array([[1.0, -1.0], [0.0, 1.0]])
    at1 = float(np.linalg.eigvalsh(X.T @ X)[-1])
    got = jump_gain_uniform(mats, k, 1.0, 0.0, np.array([1.0, 0.0]), 1.0, np.array([0.0, 1.0]))
    assert got == pytest.approx(max(0.5, at1))
    assert at1 > 0.5  # the jump weakens as energy is spent: the bound at t = 0 is not uniform
    # delayed: e^{2 alpha beta t} |W(t) J|^2, beta = min beta_i = 0
    Jt = np.diag(w * k) @ np.array([[1.0, -1.0], [0.0, 1.0]])
    got_d = delayed_jump_gain_uniform(mats, k, 1.0, 0.0, 0.0, np.array([1.0, 0.0]), 1.0, np.array([0.0, 1.0]))
    J0 = np.diag(k) @ np.array([[1.0, -1.0], [0.0, 1.0]])
    assert got_d == pytest.approx(max(np.linalg.eigvalsh(J0.T @ J0)[-1], np.linalg.eigvalsh(Jt.T @ Jt)[-1]))



def test_delayed_uniform_jump_gain_long_horizons_in_log_space():
    """Equal powers beta_i = beta: e^{2 alpha beta t}|W(t)J|^2 = e^{-2 alpha tau}|J|^2 at every t, also where
    e^{2 alpha beta t} alone overflows a double (2 alpha beta t = 4000 at t = 100 s)."""
    mats = system_matrices(two_agent_scenario())
    k = np.array([-0.5, -1.0])
    J0 = np.diag(k) @ np.array([[1.0, -1.0], [0.0, 1.0]])
    alpha, tau, beta = 2000.0, 1e-4, 0.01
    times = np.array([0.0, 1.0, 37.0, 100.0])
    got = delayed_jump_gain_uniform(mats, k, alpha, tau, beta, np.array([beta, beta]), 1.0, times)
    assert math.isfinite(got)
    assert got == pytest.approx(math.exp(-2 * alpha * tau) * np.linalg.eigvalsh(J0.T @ J0)[-1], rel=1e-9)

def test_sampling_instants():
    np.testing.assert_allclose(sampling_instants(0.25, 1.0), [0.0, 0.25, 0.5, 0.75, 1.0])


# ---------------------------------------------------------------------- subspace reading
def embedded_scenario():
    """Agent 0 with n = 2, agent 1 with n = 1 embedded in m = 2 (like a UGV without altitude)."""
    C2, D2 = np.array([[0.0, 1.0], [-1.0, -0.2]]), np.array([[0.0, 0.3], [0.0, 0.2]])
    f0 = dict(C=C2, D=D2, Xi=np.eye(2), Phi=np.eye(2), Theta=np.eye(2), initial_state=[1.0, 0.0],
              offset=np.zeros(2))
    f1 = dict(C=[[0.1]], D=[[0.0]], Xi=[[1.0, 0.0]], Phi=[[1.0], [0.0]], Theta=[[1.0, 0.0]], offset=[0.0],
              initial_state=[0.5])
    return make_linear_scenario(C0=C2, D0=D2, followers=[f0, f1], adjacency=[[0.0, 1.0], [1.0, 0.0]],
                                pinning=[1.0, 0.0])


def test_full_space_obstruction_and_range_reading():
    mats = system_matrices(embedded_scenario())
    a, tau = 2.0, 0.1
    assert full_space_obstruction(mats, a, tau) == pytest.approx(math.exp(0.4))
    for k in ([-0.5, -0.5], [-1.0, -0.3], [-0.2, -2.0]):
        full = jump_gain(mats, k, a, tau, 1.0, subspace="full")
        rng = jump_gain(mats, k, a, tau, 1.0, subspace="range")
        assert full >= math.exp(2 * a * tau) - 1e-12
        assert rng <= full + 1e-12
    assert full_space_obstruction(system_matrices(two_agent_scenario()), a, tau) is None


def test_range_reading_by_hand():
    # on range(Phi) = {(y00, y01, y10, 0)} the jump is e^{a tau} I + diag(k)(L+B) per component,
    # with agent 1 absent from the second component
    mats = system_matrices(embedded_scenario())
    k = np.array([-0.5, -0.25])
    H = np.array([[2.0, -1.0], [-1.0, 1.0]])  # L + B
    e = math.exp(0.2)
    X1 = e * np.eye(2) + np.diag(k) @ H           # first component (both agents)
    X2 = np.array([[e + k[0] * 2.0]])              # second component (agent 0 only)
    expected = max(np.linalg.eigvalsh(X1.T @ X1)[-1], X2[0, 0] ** 2)
    assert jump_gain(mats, k, 2.0, 0.1, 1.0, subspace="range") == pytest.approx(expected)


# ---------------------------------------------------------------------- example and errors
def test_example_lambda_by_blocks(uav_ugv):
    # P = p I: lambda = max over agents and axes of the 2x2 block formula of Assumption 6
    mats = system_matrices(uav_ugv)
    p = 0.95
    best = 0.0
    for f in uav_ugv.followers:
        L = f.nonlinearity.lipschitz
        M = f.C + f.C.T + f.D.T @ f.D + (p + L * L / p) * np.eye(f.dim)
        best = max(best, np.linalg.eigvalsh(M)[-1])
    assert drift_rate(mats, p) == pytest.approx(best)
    assert drift_rate(mats, p) == pytest.approx(10.933, abs=1e-3)


def test_power_for_theorem2(uav_ugv):
    assert power_for_theorem2(uav_ugv, "min") == pytest.approx(0.0047)
    assert power_for_theorem2(uav_ugv, "max") == pytest.approx(0.005)
    with pytest.raises(ConfigError, match="beta"):
        power_for_theorem2(uav_ugv, "mean")


def test_bad_input():
    mats = system_matrices(two_agent_scenario())
    with pytest.raises(ConfigError, match="P"):
        drift_rate(mats, np.eye(3))
    with pytest.raises(ConfigError, match="P"):
        drift_rate(mats, -1.0)
    with pytest.raises(ConfigError, match="subspace"):
        drift_rate(mats, 1.0, subspace="half")
    with pytest.raises(ConfigError, match="H"):
        jump_gain(mats, [-1.0, -1.0], 1.0, 0.0, 1.0, H="L-B")
    with pytest.raises(ConfigError, match="gains"):
        jump_gain(mats, [-1.0], 1.0, 0.0, 1.0)
    s = two_agent_scenario()
    with pytest.raises(ConfigError, match="case"):
        analyse(s, make_controller(2), case="theorem3")


def test_printed_presets_fail(uav_ugv):
    rep = analyse(uav_ugv, "petic")
    assert not rep.assumptions["Assumption 6"]
    assert rep.quantities["lambda_1"] == pytest.approx(60.437, abs=1e-2)
    assert not rep.certified
    assert not rep.assumptions["Assumption 2"]


def test_check_json(tmp_path, capsys):
    out = tmp_path / "check.json"
    assert main(["check", "--scenario", "uav_ugv", "--case", "petic", "--preset", "petic", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| lambda_1 | 0.98 |" in text
    data = json.loads(out.read_text())
    assert data["case"] == "petic" and data["certified"] is False
    rows = {r["quantity"]: r for r in data["rows"]}
    assert rows["lambda"]["printed"] == 10.99
    assert rows["lambda"]["computed"] == pytest.approx(10.933, abs=1e-3)
    cond = {c["condition"]: c for c in data["conditions"]}
    assert cond["Assumption 6"]["met"] is False and cond["Assumption 6"]["paper_claims_met"] is True
    out2 = tmp_path / "check_delay.json"
    assert main(["check", "--case", "petic-delay", "--preset", "petic-delay", "--H=-L+B", "--json", str(out2)]) == 0
    d2 = json.loads(out2.read_text())
    rows2 = {r["quantity"]: r for r in d2["rows"]}
    assert rows2["lambda_1_tilde"]["computed"] == pytest.approx(1.1694, abs=1e-3)
    assert {c["condition"]: c["met"] for c in d2["conditions"]}["Assumption 9"] is True


def test_check_defaults_to_the_certified_preset_of_the_case(tmp_path):
    for case, preset in (("petic", "certified"), ("petic-delay", "certified-delay")):
        out = tmp_path / f"{case}.json"
        assert main(["check", "--case", case, "--json", str(out)]) == 0
        data = json.loads(out.read_text())
        assert data["preset"] == preset and data["certified"] is True


def test_unreachable_followers(linear_scenario):
    from petic_env.theory import unreachable_followers

    s = linear_scenario(adjacency=((0.0, 1.0), (0.5, 0.0)), pinning=(1.0, 0.0))
    assert unreachable_followers(s) == []  # agent_1 hears agent_0, who hears the leader
    s = linear_scenario(adjacency=((0.0, 1.0), (0.0, 0.0)), pinning=(1.0, 0.0))
    assert unreachable_followers(s) == ["agent_1"]  # agent_0 hears agent_1, nobody passes the leader on to 1
    # the unreached follower makes L + B singular, the algebraic reason of the theorems' assumption
    from petic_env.topology import consensus_matrix

    assert abs(np.linalg.det(consensus_matrix(s.adjacency, s.pinning))) < 1e-12


def test_applicability_warnings(uav_ugv, linear_scenario, controller_factory):
    from petic_env.theory import applicability_warnings, default_preset

    assert default_preset(uav_ugv) == "certified"
    assert applicability_warnings(uav_ugv, "certified") == []
    assert applicability_warnings(uav_ugv, "certified-delay") == []
    (line,) = applicability_warnings(uav_ugv, "petic")
    assert "Theorem 1" in line and "Assumption 6" in line and "--preset petic" in line
    (line,) = applicability_warnings(uav_ugv, "petic-delay")
    assert "Theorem 2" in line and "Assumption 9" in line
    assert applicability_warnings(uav_ugv, "petic", trigger="none") == []  # no control: nothing to certify
    # physical model: Assumption 2 counts too (it fails for the example's UGVs)
    assert any("Assumption 2" in ln for ln in applicability_warnings(uav_ugv, "certified", model="physical"))
    s = linear_scenario(adjacency=((0.0, 1.0), (0.0, 0.0)), pinning=(1.0, 0.0),
                        controller=controller_factory(2, gains=[0.3, -0.3], name="pos"))
    lines = applicability_warnings(s, "pos")
    assert "agent_1 cannot be reached from the leader" in lines[0]
    assert "the gains k_i must be negative for (00), got [0.3, -0.3]" in lines[1]
