"""The safe learning modes (petic_env.shield, EnvConfig(shield=..., psi_bounds="certified")).

Theorems 1 and 2 bound the mean square, :math:`\\mathbb{E}|y(t)|^2 \\le M e^{-\\gamma t}|y(0)|^2`. Under a safe
mode that bound must hold whatever the policy does; the Monte Carlo tests run 1000 episodes of a random
policy (seeded) and check the sample mean at every sampling instant against the bound plus four standard
errors (the bound is on the expectation). The same policies without the safe mode break the bound by
orders of magnitude, which shows the tests can fail.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import petic_env as pe
from petic_env import shield, theory
from petic_env.envs.core import EnvConfig, PeticCore
from petic_env.envs.gym_view import actions_to_matrix, view_config
from petic_env.errors import ConfigError

SC = pe.load_scenario("uav_ugv")
EPISODES = 1000


def _monte_carlo(view: str, p_fire: float = 0.5, seed: int = 0, **kw):
    """``EPISODES`` episodes of a random policy (trigger: fire with ``p_fire``; Box views: uniform in the box);
    |y|^2 at every sampling instant, the times, |y(0)|^2, the core and the number of shield firings."""
    cfg = view_config(view, kw)
    B = EPISODES
    core = PeticCore(cfg, num_envs=B)
    core.reset(np.ones(B, bool), [np.random.default_rng(seed * 100_000 + b) for b in range(B)])
    rng = np.random.default_rng(seed + 1)
    y = core.loop.y
    y0 = float(np.einsum("im,im->", y[0], y[0]))
    low, high = cfg.action_bounds
    lo, hi = np.repeat(low, core.N), np.repeat(high, core.N)
    sq, ts, shield_fired = [], [], 0
    for _ in range(core.n_instants):
        if view == "trigger":
            a = (rng.random(B) < p_fire).astype(np.int64)
        else:
            a = rng.uniform(lo, hi, (B, lo.shape[0]))
        out = core.step(core.check_action(actions_to_matrix(view, a, B, core.N)))
        shield_fired += int(out["shield_fired"].any(axis=1).sum())
        y = core.loop.y
        sq.append(np.einsum("bim,bim->b", y, y))
        ts.append(float(core.loop.t[0]))
    return np.array(sq), np.array(ts), y0, core, shield_fired


def _excess(sq: np.ndarray, ts: np.ndarray, y0: float, cert: shield.Certificate, gamma: float) -> np.ndarray:
    """(mean - 4 SE) / bound at every instant: above 1 breaks the theorem's bound."""
    ms = sq.mean(axis=1)
    se = sq.std(axis=1, ddof=1) / math.sqrt(sq.shape[1])
    return (ms - 4 * se) / cert.bound(ts, gamma, y0)


SAFE = {  # view, env arguments, trigger probability of the random policy
    "trigger, shield petm, lazy policy": ("trigger", {"shield": "petm"}, 0.02),
    "trigger, shield petm, uniform policy": ("trigger", {"shield": "petm"}, 0.5),
    "gain, certified gains": ("gain", {"shield": "certified-gains"}, None),
    "impulse, both shields": ("impulse", {"shield": "petm+certified-gains"}, None),
    "threshold, certified bounds": ("threshold", {"psi_bounds": "certified"}, None),
    "delay, trigger, shield petm": ("trigger", {"shield": "petm", "controller": "certified-delay"}, 0.02),
}
UNSAFE = {  # the same policies without the safe mode
    "trigger, lazy policy": ("trigger", {}, 0.02),
    "gain, uniform gains": ("gain", {}, None),
    "impulse, uniform": ("impulse", {}, None),
    "threshold in [1, 10]": ("threshold", {"psi_bounds": (1.0, 10.0)}, None),
}


@pytest.mark.parametrize("name", list(SAFE))
def test_a_safe_mode_keeps_the_theorem_whatever_the_policy(name):
    view, kw, p = SAFE[name]
    sq, ts, y0, core, fired = _monte_carlo(view, p_fire=p if p is not None else 0.5, **kw)
    safe = core.config.safe
    assert core.loop.alive.all()                                         # no path diverges
    assert np.all(_excess(sq, ts, y0, safe["certificate"], safe["decay_rate"]) <= 1.0)
    if "petm" in kw.get("shield", ""):
        assert fired > 0                                                 # the shield did act


@pytest.mark.parametrize("name", list(UNSAFE))
def test_without_the_safe_mode_the_same_policies_break_the_bound(name):
    view, kw, p = UNSAFE[name]
    sq, ts, y0, core, _ = _monte_carlo(view, p_fire=p if p is not None else 0.5, **kw)
    cert = shield.certify(core.scenario, core.controller, core.config.T)
    gamma = cert.split()[1]
    with np.errstate(invalid="ignore", over="ignore"):
        assert np.nanmax(_excess(sq, ts, y0, cert, gamma)) > 10.0


def test_certificate_numbers_are_the_theory_modules():
    """margin, rate and threshold are Remark 9's (13's) quantities of petic_env.theory, and consistent."""
    for preset, case in (("certified", "petic"), ("certified-delay", "petic-delay")):
        c = SC.controller(preset)
        cert = shield.certify(SC, c)
        rep = theory.analyse(SC, c, case=case)
        key = "gamma_bar uniform on [0,T]" if case == "petic" else "gamma_bar_prime uniform on [0,T]"
        assert cert.rate(c.trigger_threshold) == pytest.approx(rep.quantities[key], rel=1e-9)
        psi, gamma = cert.split()
        assert cert.rate(psi) == pytest.approx(gamma, rel=1e-12)
        assert cert.max_threshold(gamma) == pytest.approx(psi, rel=1e-12)
        assert cert.bound_constant(c.decay_rate) == pytest.approx(rep.quantities["M"], rel=1e-9)


def test_gain_box_corners_keep_the_certificate():
    c = SC.controller("certified")
    cert = shield.certify(SC, c)
    gamma = cert.split()[1]
    lo, hi = shield.gain_box(SC, c, c.trigger_threshold, gamma)
    assert np.all(lo < c.gains) and np.all(c.gains < hi)
    import itertools

    times = theory.sampling_instants(c.sampling_period, SC.horizon)
    need = math.log(c.trigger_threshold) + gamma * c.sampling_period
    for corner in itertools.product(*zip(lo, hi, strict=True)):
        lam1 = shield._log_lam1(SC, c, np.array(corner), times)
        assert shield._margin(SC, c, cert.lam, lam1) >= need - 1e-12
    far = np.asarray(c.gains) * 3.0  # well outside: the certificate fails there
    assert shield._margin(SC, c, cert.lam, shield._log_lam1(SC, c, far, times)) < need


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"shield": "petm", "coordination": "independent"}, "coordination"),     # partial jumps are not certified
    ({"action_mode": "threshold", "psi_bounds": "certified", "coordination": "independent"}, "coordination"),
    ({"shield": "petm", "coordination": "sync"}, "coordination"),
    ({"shield": "certified-gains", "coordination": "synchronous"}, "shield"),  # not for the trigger mode
    ({"shield": "spline"}, "shield"),
    ({"psi_bounds": "certified", "coordination": "synchronous"}, "psi_bounds"),  # threshold mode only
    ({"shield_threshold": 1.01}, "shield_threshold"),                         # needs a safe mode
    ({"shield": "petm", "coordination": "synchronous", "shield_threshold": 2.0}, "shield_threshold"),
    ({"shield": "petm", "coordination": "synchronous", "shield_decay_rate": -1.0}, "shield_decay_rate"),
    ({"shield": "petm", "coordination": "synchronous", "controller": "petic"}, "controller"),  # not certified
    ({"reward": "square"}, "reward"),
    ({"terminal_weight": -1.0}, "terminal_weight"),
    ({"terminal_weight": "big"}, "terminal_weight"),
    ({"shield": "petm", "coordination": "synchronous", "max_cycles": "3"}, "max_cycles"),  # checked first
    ({"action_mode": "gain", "coordination": "synchronous", "shield": "certified-gains", "shield_threshold": 1.01},
     "shield_threshold"),                                                     # no PETM to take it
    ({"action_mode": "threshold", "coordination": "synchronous", "psi_bounds": "certified",
      "shield_threshold": 1.01}, "shield_threshold"),
    ({"shield": "petm", "coordination": "synchronous",
      "scenario": SC.replace(energy_model="per_update", update_cost=0.05)}, "scenario.energy_model"),
    ({"shield": "petm", "coordination": "synchronous",
      "controller": SC.controller("certified-delay").replace(impulse_form="additive")}, "controller.impulse_form"),
    ({"shield": "petm", "coordination": "synchronous",  # 2 alpha tau = 800: no overflow, just not certified
      "controller": SC.controller("certified").replace(alpha=2000.0, energy_offset=0.2)}, "controller"),
])
def test_safe_modes_are_validated(kwargs, field):
    with pytest.raises(ConfigError) as info:
        EnvConfig(**kwargs)
    assert info.value.field == field


def test_the_shield_reports_what_it_did():
    env = pe.parallel_env(shield="petm", coordination="synchronous")
    obs, infos = env.reset(seed=0)
    assert not any(i["shield_fired"] for i in infos.values())
    seen = False
    while env.agents:  # a policy that never fires: every impulse is the shield's
        obs, _, _, _, infos = env.step(dict.fromkeys(env.agents, 0))
        fired = infos["uav_0"]["fired"]
        assert infos["uav_0"]["shield_fired"] == fired
        seen |= fired
    assert seen
    env = pe.parallel_env(action_mode="gain", shield="certified-gains", coordination="synchronous")
    env.reset(seed=0)
    replaced = []
    while env.agents:
        _, _, _, _, infos = env.step(dict.fromkeys(env.agents, np.array([-4.0], np.float32)))  # outside the box
        replaced.append(infos["ugv_1"]["gains_replaced"] == infos["ugv_1"]["fired"])
    assert all(replaced)


def test_the_shield_with_the_psi_and_rate_of_the_paper_is_the_certified_petm():
    """With the preset's own threshold and rate the shield of a never-firing policy is the preset's PETM:
    the same events as the synchronous PETM reference policy."""
    from agents import make_reference_policy

    c = SC.controller("certified")
    a = pe.parallel_env(shield="petm", coordination="synchronous", shield_threshold=c.trigger_threshold,
                        shield_decay_rate=c.decay_rate)
    b = pe.parallel_env(coordination="synchronous")
    pol = make_reference_policy("petm", b)
    oa, _ = a.reset(seed=2)
    ob, _ = b.reset(seed=2)
    while a.agents:
        oa, _, _, _, ia = a.step(dict.fromkeys(a.agents, 0))
        ob, _, _, _, ib = b.step(pol.compute_action(ob))
        assert ia["uav_0"]["fired"] == ib["uav_0"]["fired"]


def test_certificates_are_memoised_per_scenario_object():
    """A freed scenario's certificates go with it (weak keys), so a new scenario, even one that reuses the freed
    object's ``id``, gets its own: here one with three times the diffusion of ``uav_0``, which is not certified."""
    import copy
    import dataclasses
    import gc

    c = SC.controller("certified")
    a = copy.copy(SC)
    shield.certify(a, c)
    n = len(shield._CACHE)
    del a
    gc.collect()
    assert len(shield._CACHE) == n - 1
    f0 = SC.followers[0]
    b = SC.replace(followers=(dataclasses.replace(f0, D=3.0 * f0.D), *SC.followers[1:]))
    assert shield.certify(b, c).margin < 0 < shield.certify(SC, c).margin

