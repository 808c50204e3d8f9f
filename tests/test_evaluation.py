"""The convergence-aware metrics of train/evaluation.py against analytic oracles (hand-made trajectories)."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from petic_env.errors import ConfigError  # noqa: E402
from train.evaluation import (  # noqa: E402
    METRICS,
    PolicyBound,
    bound_violation,
    convergence,
    evaluate_policy,
    fitted_decay_rate,
    policy_bound,
    policy_bound_check,
    reference_bound,
)


def test_fitted_rate_of_an_exact_exponential_is_exact():
    t = np.linspace(0.009, 5.0, 555)
    for gamma, c in ((3.7, 2.0), (0.0, 1.0), (-1.5, 1e-3), (40.0, 5.0)):
        sq = c * np.exp(-gamma * t)
        assert fitted_decay_rate(t, sq) == pytest.approx(gamma, rel=1e-9, abs=1e-9)
    # rows of paths, each its own rate; only the second half counts (a different first half changes nothing)
    sq = np.stack([np.exp(-2.0 * t), np.where(t < 2.5, 1e6, np.exp(-5.0 * t))])
    np.testing.assert_allclose(fitted_decay_rate(t, sq), [2.0, 5.0], rtol=1e-9)


def test_fitted_rate_is_the_least_squares_slope():
    rng = np.random.default_rng(3)
    t = np.linspace(0, 1, 101)
    sq = np.exp(rng.normal(size=t.size) - 2 * t)
    half = t >= 0.5
    slope = np.polyfit(t[half], np.log(sq[half]), 1)[0]
    assert fitted_decay_rate(t, sq) == pytest.approx(-slope, rel=1e-10)
    with pytest.raises(ConfigError, match="times"):
        fitted_decay_rate(np.array([0.0, 1.0]), np.array([1.0, 2.0]), start_fraction=0.9)


def test_converged_and_time_to_eps_on_hand_made_trajectories():
    t = np.arange(1, 9) * 0.5  # 0.5 .. 4.0
    sq0 = 1.0
    sq = np.array([
        [1.0, 1e-2, 1e-7, 1e-8, 1e-9, 1e-9, 1e-9, 1e-9],   # below from t = 1.5 on
        [1e-7, 1e-7, 1e-2, 1e-7, 1e-7, 1e-3, 1e-7, 1e-7],  # first crossing 0.5, stays below from 3.5
        [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1e-7],         # only the last instant
        [1e-9, 1e-9, 1e-9, 1e-9, 1e-9, 1e-9, 1e-9, 1e-5],  # comes back above at T: not converged
        [1e-9, 1e-9, 1e-9, np.nan, 1e-9, 1e-9, 1e-9, 1e-9],  # a NaN counts as above
        [1e-6, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6],  # exactly at the level: below (<=)
    ])
    conv, tte = convergence(t, sq, sq0, eps=1e-6)
    np.testing.assert_array_equal(conv, [1, 1, 1, 0, 1, 1])
    np.testing.assert_array_equal(tte, [1.5, 3.5, 4.0, np.nan, 2.5, 0.5])
    # the level scales with |y(0)|^2 per episode
    conv, tte = convergence(t, sq[:2], np.array([1.0, 1e-3]), eps=1e-6)
    np.testing.assert_array_equal(conv, [1, 0])
    with pytest.raises(ConfigError, match="eps"):
        convergence(t, sq, sq0, eps=0.0)


def test_bound_violation_on_a_trajectory_crossing_the_bound_at_a_known_instant():
    # |y|^2 = e^{-t} against the bound M e^{-3t} with M = e^{2}: above exactly when t > 1
    t = np.linspace(0.1, 4.0, 40)
    sq = np.exp(-t)[None]
    pb = PolicyBound(gamma=3.0, M=math.exp(2.0), certified=True, source="test")
    frac = bound_violation(sq, pb(t, 1.0))
    assert frac[0] == pytest.approx(np.mean(t > 1.0 + 1e-12))
    assert frac[0] == pytest.approx(30 / 40)
    # a path that stays below never violates; a NaN bound gives nan
    assert bound_violation(0.5 * pb(t, 1.0)[None], pb(t, 1.0))[0] == 0.0
    assert np.isnan(bound_violation(sq, np.full(t.size, np.nan))[0])


def test_policy_bound_check_counts_real_excesses_only():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, 50)
    bound = np.ones(t.size)
    noise = rng.normal(0, 0.1, size=(400, t.size))
    below = policy_bound_check(0.9 + noise, bound)
    assert below["above_by_z_se"] == 0.0
    above = policy_bound_check(1.2 + noise, bound)
    assert above["above_by_z_se"] == 1.0 and above["above"] == 1.0
    assert above["max_ratio"] == pytest.approx((1.2 + noise).mean(axis=0).max())


def test_policy_bounds_of_the_shield_the_certified_petm_and_the_rest(uav_ugv):
    from agents import make_reference_policy
    from petic_env.envs import PeticGymEnv
    from petic_env.envs.gym_view import view_config
    from petic_env.shield import certify

    safe_cfg = view_config("agent_trigger", {"shield": "petm"})
    pb = policy_bound(safe_cfg, object(), "agent_trigger")
    assert pb.certified and pb.source == "shield" and pb.gamma == pytest.approx(safe_cfg.safe["decay_rate"])
    cfg = view_config("trigger", {})
    cert = certify(cfg.scenario, cfg.resolved, cfg.T)
    pol = make_reference_policy("petm", PeticGymEnv("trigger"))
    pol.psi2 = 1.1  # inside (1, e^m): certified at the rate the margin leaves
    pb = policy_bound(cfg, pol, "trigger")
    assert pb.certified and pb.gamma == pytest.approx((cert.margin - math.log(1.1)) / cfg.resolved.sampling_period)
    assert pb.M == pytest.approx(cert.bound_constant(pb.gamma))
    pol.psi2 = 1.0  # the preset's own rate binds
    assert policy_bound(cfg, pol, "trigger").gamma == pytest.approx(cfg.resolved.decay_rate)
    pol.psi2 = 2.0  # beyond e^m: the reference bound, not certified
    ref = reference_bound(cfg)
    assert policy_bound(cfg, pol, "trigger") == ref and not ref.certified
    # followers firing alone (agent_trigger, independent) are not covered
    assert not policy_bound(view_config("agent_trigger", {}), pol, "agent_trigger").certified


def test_evaluate_policy_reports_the_new_columns_consistently():
    from agents import make_reference_policy
    from petic_env.envs import PeticGymEnv

    kw = {"controller": "certified-delay", "horizon": 0.9}
    env = PeticGymEnv("trigger", **kw)
    seeds = [5, 6, 7]
    m = evaluate_policy(make_reference_policy("petm", env), "trigger", kw, seeds, record=True)
    assert set(METRICS) <= set(m)
    conv, tte = convergence(m["times"], m["sq"], m["sq0"], 1e-6)
    np.testing.assert_array_equal(m["converged"], conv)
    np.testing.assert_array_equal(m["final_sq"], m["sq"][:, -1])
    np.testing.assert_allclose(m["decay_rate"], fitted_decay_rate(m["times"], m["sq"]))
    np.testing.assert_allclose(m["bound_violation"], bound_violation(m["sq"], m["bound"](m["times"], m["sq0"])))
    assert m["fired0"].shape == (m["times"].shape[1], 4)
    assert m["fired0"].any(axis=1).sum() == m["updates"][0]
    # never firing: nothing converges, every instant is counted
    never = evaluate_policy(make_reference_policy("never", env), "trigger", kw, seeds)
    assert np.all(never["converged"] == 0) and np.all(np.isnan(never["time_to_eps"]))
    assert np.all(never["updates"] == 0) and np.all(never["shield_updates"] == 0)
    # under the shield a never-asking policy is the shield's PETM: every update is the shield's
    skw = {**kw, "shield": "petm"}
    shielded = evaluate_policy(make_reference_policy("never", PeticGymEnv("trigger", **skw)), "trigger", skw, seeds)
    np.testing.assert_array_equal(shielded["shield_updates"], shielded["updates"])
    assert np.all(shielded["updates"] > 0) and np.all(np.isfinite(shielded["certified_rate"]))


def test_the_steady_state_cost_is_the_second_half_of_the_integral():
    """``late=True``: the integral over [T/2, T] is summed on its own and the whole integral is unchanged; with
    the error decaying (the paper's task under the PETM) the second half is a tiny part of it, with persistent
    excitation (``noisy``) a visible one."""
    from agents import make_reference_policy
    from petic_env.envs import PeticGymEnv
    from train.evaluation import evaluate_policy

    for task, share in (("paper", (0.0, 1e-6)), ("noisy", (1e-4, 0.5))):
        env = PeticGymEnv("agent_trigger", task=task)
        pol = make_reference_policy("petm", env)
        plain = evaluate_policy(pol, "agent_trigger", {"task": task}, [1, 2])
        both = evaluate_policy(pol, "agent_trigger", {"task": task}, [1, 2], late=True)
        np.testing.assert_allclose(both["sq_integral"], plain["sq_integral"], rtol=1e-12)
        frac = both["sq_integral_late"] / both["sq_integral"]
        assert np.all((share[0] < frac) & (frac < share[1])), (task, frac)


def test_evaluate_policy_resets_a_stateful_policy_once_before_the_first_step():
    """The stateful-policy protocol: ``reset((E,))`` once, before the first ``compute_action``; a policy without
    ``reset`` is called as before."""
    from agents import make_reference_policy
    from petic_env.envs import PeticGymEnv

    kw, seeds = {"task": "paper", "horizon": 0.09}, [1, 2, 3]
    inner = make_reference_policy("petm", PeticGymEnv("trigger", **kw))
    calls = []

    class Stateful:
        def reset(self, batch_shape):
            calls.append(("reset", tuple(batch_shape)))

        def compute_action(self, state):
            calls.append(("act", state.shape))
            return inner.compute_action(state)

    class Stateless:
        def compute_action(self, state):
            return inner.compute_action(state)

    m = evaluate_policy(Stateful(), "trigger", kw, seeds)
    assert calls[0] == ("reset", (3,)) and [c[0] for c in calls[1:]] == ["act"] * 10
    plain = evaluate_policy(Stateless(), "trigger", kw, seeds)
    np.testing.assert_array_equal(m["messages"], plain["messages"])
