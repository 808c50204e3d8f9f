"""Certified gain synthesis: results pass the checker and are stable in a short Monte Carlo run."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from petic_env import ConfigError, simulate
from petic_env.synthesis import synthesize, write_preset
from petic_env.theory import analyse, bound_constant, mean_square_bound
from tests.conftest import make_controller, make_linear_scenario


def unstable_pair(horizon: float = 1.0):
    """Two followers of an unstable 2-D system; agent 0 hears agent 1 and the leader."""
    C = np.array([[0.0, 1.0], [0.5, 0.3]])
    D = np.array([[0.0, 0.2], [0.1, 0.1]])
    ctrl = make_controller(2, gains=[-0.3, -0.3], alpha=1.0, energy_offset=0.05, trigger_weight=1.0,
                           sampling_period=0.05, initial_threshold=1.2, trigger_threshold=1.05, decay_rate=0.1,
                           name="base")
    fs = [dict(C=C, D=D, initial_state=[1.0, 0.5], power=0.01), dict(C=C, D=D, initial_state=[-1.0, 1.0],
                                                                      power=0.02)]
    return make_linear_scenario(C0=C, D0=D, followers=fs, adjacency=[[0.0, 1.0], [0.0, 0.0]],
                                pinning=[1.0, 1.0], dt=0.01, horizon=horizon, controller=ctrl)


@pytest.fixture(scope="module")
def certified_pair():
    s = unstable_pair()
    res = synthesize(s, "petic", base="base", maxiter=15, seed=1)
    return s, res


def test_synthesized_parameters_pass_checker(certified_pair):
    s, res = certified_pair
    assert res.success, res.explanation
    rep = analyse(s, res.controller, case="petic")
    assert rep.certified
    assert np.all(res.controller.gains < 0)
    assert 0 < res.controller.decay_rate <= rep.quantities["gamma_bar uniform on [0,T]"]
    assert res.stages["after rounding"] > 0
    # stage 2 (cvxpy) never makes it worse than stage 1
    assert res.rate >= res.stages["differential_evolution (diagonal P)"] - 1e-6


def test_synthesized_parameters_stable_in_monte_carlo(certified_pair):
    s, res = certified_pair
    c = res.controller
    r = simulate(s, c, paths=400, seed=3, record_every=5)
    assert not r.diverged.any()
    rep = analyse(s, c)
    P = c.weight_matrix(4)
    M = bound_constant(rep.quantities["lambda"], c.decay_rate, c.sampling_period, c.initial_threshold, P)
    bound = mean_square_bound(r.times, M, c.decay_rate, r.mean_square[0])
    # statistical check: the lower 99.9 % limit never exceeds the bound
    assert np.all(r.mean_square - 3.09 * np.nan_to_num(r.mean_square_se) <= bound)
    assert r.mean_square[-1] < r.mean_square[0]


def test_write_preset_round_trip(certified_pair, tmp_path):
    s, res = certified_pair
    path = tmp_path / "s.yaml"
    new = write_preset(s, res.controller, str(path))
    from petic_env.scenario import Scenario

    back = Scenario.load(path)
    assert "certified" in back.controllers and "base" in back.controllers
    np.testing.assert_allclose(back.controller("certified").gains, new.controller("certified").gains)
    assert analyse(back, "certified", case="petic").certified


def test_infeasible_explains():
    s = unstable_pair()
    res = synthesize(s, "petic", base="base", maxiter=5, gain_max=0.01, use_sdp=False)
    assert not res.success
    assert "Assumption 6" in res.explanation and "lambda_1" in res.explanation
    assert res.rate <= 0


def test_delay_case_needs_reset_form():
    s = unstable_pair()
    with pytest.raises(ConfigError, match="reset"):
        synthesize(s, "petic-delay", base="base")
    with pytest.raises(ConfigError, match="case"):
        synthesize(s, "theorem3", base="base")


def test_delay_synthesis_small():
    s = unstable_pair()
    base = s.controller("base").replace(impulse_form="reset", actuation_delay=0.02, alpha=20.0,
                                        energy_offset=0.0, name="rbase")
    s = s.replace(controllers={"rbase": base})
    res = synthesize(s, "petic-delay", base="rbase", maxiter=10, use_sdp=False, gain_floor=0.2)
    assert res.success, res.explanation
    assert np.all(np.abs(res.controller.gains) >= 0.2 - 1e-9)
    rep = analyse(s, res.controller, case="petic-delay")
    assert rep.certified
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = simulate(s, res.controller, paths=200, seed=0, record_every=10)
    assert math.isfinite(r.mean_square[-1]) and r.mean_square[-1] < r.mean_square[0]


@pytest.mark.parametrize("preset,case", [("certified", "petic"), ("certified-delay", "petic-delay")])
def test_builtin_certified_presets(uav_ugv, preset, case):
    rep = analyse(uav_ugv, preset, case=case, horizon=20.0)
    assert rep.certified
    r = simulate(uav_ugv, preset, paths=100, horizon=1.0, seed=0, record_every=10)
    assert not r.diverged.any()
    c = uav_ugv.controller(preset)
    M = bound_constant(rep.quantities["lambda"], c.decay_rate, c.sampling_period, c.initial_threshold,
                       c.weight_matrix(24))
    bound = mean_square_bound(r.times, M, c.decay_rate, r.mean_square[0])
    assert np.all(r.mean_square - 3.09 * np.nan_to_num(r.mean_square_se) <= bound)
