"""Reference policies: decisions from observations, formats, and their closed-loop behaviour."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import petic_env as pe
from agents import make_reference_policy
from petic_env.errors import ConfigError


def _rows(ratio, pending, since=0.0, m=6, N=4):
    rows = np.zeros((N, 2 * m + 4))
    rows[:, 2 * m + 1] = since
    rows[:, 2 * m + 2] = ratio
    rows[:, 2 * m + 3] = pending
    return rows


def test_petm_decision_rule():
    env = pe.parallel_env(controller="petic-delay")
    pol = make_reference_policy("petm", env)  # psi1 = 1.2, psi2 = 1.1
    np.testing.assert_array_equal(pol.compute_action(_rows([1.15, 1.25, 1.15, 1.05], 1)), [0, 1, 0, 0])
    np.testing.assert_array_equal(pol.compute_action(_rows([1.15, 1.25, 1.15, 1.05], 0)), [1, 1, 1, 0])


def test_formats_dict_rows_and_centralised():
    env = pe.parallel_env(controller="petic-delay")
    pol = make_reference_policy("always", env)
    obs, _ = env.reset(seed=0)
    assert pol.compute_action(obs) == {a: 1 for a in env.agents}
    genv = gym.make("petic_env/PETIC-Delay-Trigger-v0")
    gobs, _ = genv.reset(seed=0)
    gpol = make_reference_policy("never", genv)
    assert gpol.compute_action(gobs) == 0
    assert genv.action_space.contains(gpol.compute_action(gobs))
    tpol = make_reference_policy("petm", gym.make("petic_env/PETIC-Delay-Threshold-v0"))
    a = tpol.compute_action(np.stack([gobs, gobs]))
    assert a.shape == (2, 4) and np.all(a == np.float32(1.1))
    with pytest.raises(ConfigError, match="obs"):
        pol.compute_action(np.zeros(7))


def test_fixed_period_fires_every_period():
    env = pe.parallel_env(controller="petic-delay")
    pol = make_reference_policy("fixed", env, period=3)
    obs, _ = env.reset(seed=0)
    fired_at = []
    for k in range(1, 13):
        obs, _, _, _, info = env.step(pol.compute_action(obs))
        if info["uav_0"]["fired"]:
            fired_at.append(k)
    assert fired_at == [3, 6, 9, 12]


def assert_same_path(env_y: np.ndarray, sim_y: np.ndarray, backend: str) -> None:
    """The numpy env path repeats the reference engine's operations exactly; the compiled one to rounding."""
    if backend == "numpy":
        np.testing.assert_array_equal(env_y, sim_y)
    else:
        np.testing.assert_allclose(env_y, sim_y, rtol=1e-12, atol=1e-12 * np.abs(sim_y).max())


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_always_equals_fixed_period_simulation(backend):
    env = pe.parallel_env(controller="petic-delay", backend=backend)
    pol = make_reference_policy("always", env)
    obs, _ = env.reset(seed=3)
    while env.agents:
        obs, _, _, _, info = env.step(pol.compute_action(obs))
    res = pe.simulate(env.config.scenario, "petic-delay", trigger="periodic", paths=1, seed=3, keep_paths=1,
                      engine="reference" if backend == "numpy" else "fast")
    assert info["uav_0"]["updates"] == res.updates[0] == 55
    assert_same_path(env.core.loop.y[0], res.y[0, -1], backend)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_never_equals_no_control(backend):
    env = pe.parallel_env(controller="petic-delay", backend=backend)
    pol = make_reference_policy("never", env)
    obs, _ = env.reset(seed=4)
    while env.agents:
        obs, _, _, _, info = env.step(pol.compute_action(obs))
    res = pe.simulate(env.config.scenario, "petic-delay", trigger="none", paths=1, seed=4, keep_paths=1,
                      engine="reference" if backend == "numpy" else "fast")
    assert info["uav_0"]["updates"] == 0
    assert_same_path(env.core.loop.y[0], res.y[0, -1], backend)


def test_modes_without_meaning_raise():
    env = pe.parallel_env(controller="petic-delay", action_mode="gain")
    with pytest.raises(ConfigError, match="policy"):
        make_reference_policy("always", env).compute_action(_rows(1.0, 0))
    with pytest.raises(ConfigError, match="policy"):
        make_reference_policy("greedy", env)
    gains = make_reference_policy("petm", env).compute_action(_rows(1.0, 0))
    np.testing.assert_allclose(gains[:, 0], env.config.resolved.gains)


# ---------------------------------------------------------------------- the dynamic trigger (Girard, periodic)
def _dyn(**kw):
    from agents import DynamicPETMPolicy

    base = {"mode": "agent_trigger", "num_agents": 2, "virtual_dim": 1, "sampling_period": 0.1}
    return DynamicPETMPolicy(**{**base, **kw})


def _obs(ratio, since, pending=(0, 0)):
    """``(N, 6)`` rows of m = 1 followers: ``[y, e, weight, since, ratio, pending]``."""
    rows = np.zeros((len(ratio), 6))
    rows[:, 3], rows[:, 4], rows[:, 5] = since, ratio, pending
    return rows


def test_dynamic_trigger_hand_computed_steps():
    """Delta = 0.1, e^(-beta Delta) = 1/2, theta = 0.4 (theta_min = 0.2), psi = 1.5, eta_1 = 0:
    sigma = psi - ratio; fire iff sigma < -eta/theta; eta' = eta/2 + Delta sigma^+ (sigma^+ = psi - 1 after an update)."""
    pol = _dyn(psi1=1.5, psi2=1.5, beta=math.log(2.0) / 0.1, theta=0.4)
    assert pol.theta_min == pytest.approx(0.2)
    pol.reset()
    # t_1: sigma = (0.5, -0.1), eta = 0: the PETM's decisions
    np.testing.assert_array_equal(pol.compute_action(_obs([1.0, 1.6], [0.1, 0.1])), [0, 1])
    np.testing.assert_array_equal(pol.eta, [0.0, 0.0])
    # t_2 (B updated at t_1: since = Delta): eta = (0 + 0.1 * 0.5, 0 + 0.1 * (1.5 - 1)) = (0.05, 0.05);
    # sigma = (-0.1, 0.3): A is over the PETM's threshold but -0.1 >= -0.05/0.4 = -0.125: no event
    np.testing.assert_array_equal(pol.compute_action(_obs([1.6, 1.2], [0.2, 0.1])), [0, 0])
    np.testing.assert_allclose(pol.eta, [0.05, 0.05], rtol=1e-12)
    # t_3: eta = (0.025 - 0.01, 0.025 + 0.03) = (0.015, 0.055); sigma = (-0.3, 0.1): -0.3 < -0.0375, A fires
    np.testing.assert_array_equal(pol.compute_action(_obs([1.8, 1.4], [0.3, 0.2])), [1, 0])
    np.testing.assert_allclose(pol.eta, [0.015, 0.055], rtol=1e-12)
    # t_4 (A updated at t_3): eta = (0.0075 + 0.05, 0.0275 + 0.01)
    pol.compute_action(_obs([1.0, 1.0], [0.1, 0.3]))
    np.testing.assert_allclose(pol.eta, [0.0575, 0.0375], rtol=1e-12)
    # a pending follower uses psi_1; its reset margin is psi_2 - 1
    pol2 = _dyn(psi1=2.0, psi2=1.5, beta=math.log(2.0) / 0.1, theta=0.4)
    pol2.reset()
    np.testing.assert_array_equal(pol2.compute_action(_obs([1.8, 2.1], [0.1, 0.1], (1, 1))), [0, 1])
    pol2.compute_action(_obs([1.0, 1.0], [0.2, 0.1], (1, 0)))
    np.testing.assert_allclose(pol2.eta, [0.1 * 0.2, 0.1 * 0.5], rtol=1e-12)


@pytest.mark.parametrize("offset", [0.0, 1e-3])
def test_dynamic_trigger_theta_to_infinity_is_the_petm(offset):
    """theta = inf decides as the PETM (the mixed-threshold PETM with an offset) on every observation of a real
    trajectory; so does a huge finite theta, and the whole evaluation is the PETM's."""
    from gymnasium.utils import seeding

    from petic_env.envs.core import PeticCore
    from petic_env.envs.gym_view import actions_to_matrix, view_config
    from train.evaluation import evaluate_policy

    kw, view, seeds = {"task": "paper"}, "agent_trigger", [3, 4, 5]
    env = pe.envs.PeticGymEnv(view, **kw)
    petm = make_reference_policy("petm", env, psi=1.1, offset=offset)
    inf = make_reference_policy("dynamic", env, psi=1.1, offset=offset, theta=math.inf)
    huge = make_reference_policy("dynamic", env, psi=1.1, offset=offset, theta=1e12)
    finite = make_reference_policy("dynamic", env, psi=1.1, offset=offset)
    cfg = view_config(view, kw)
    core = PeticCore(cfg, num_envs=len(seeds))
    core.reset(np.ones(len(seeds), dtype=bool), [seeding.np_random(s)[0] for s in seeds])
    for p in (inf, huge, finite):
        p.reset((len(seeds),))
    fired = differ = 0
    for _ in range(200):
        state = core.global_state()
        a = petm.compute_action(state)
        np.testing.assert_array_equal(inf.compute_action(state), a)
        np.testing.assert_array_equal(huge.compute_action(state), a)
        f = finite.compute_action(state)
        assert np.all(f <= a)              # eta >= 0: the dynamic trigger fires only where the PETM does
        fired, differ = fired + int(a.sum()), differ + int((f != a).sum())
        core.step(core.check_action(actions_to_matrix(view, a, len(seeds), core.N)))
    assert fired > 0 and differ > 0        # not vacuous: the finite theta does skip events
    m_petm, m_inf = evaluate_policy(petm, view, kw, seeds), evaluate_policy(inf, view, kw, seeds)
    for name in ("messages", "updates", "sq_integral", "final_sq"):
        np.testing.assert_array_equal(m_inf[name], m_petm[name])


@pytest.mark.parametrize("seed", range(8))
def test_dynamic_trigger_eta_stays_nonnegative(seed):
    """Girard's property on random observation sequences: with theta >= Delta e^(beta Delta) and every decision
    carried out (plus updates nobody asked for), eta_k >= 0 at every instant, and the rule fires only where the
    static PETM (sigma < 0) does."""
    rng = np.random.default_rng(seed)
    N, delta = 5, float(rng.uniform(0.005, 0.2))
    beta = float(rng.choice([0.0, rng.uniform(0.1, 30.0)]))
    psi2 = 1.0 + float(rng.choice([0.0, rng.uniform(0.0, 1.0)]))
    pol = _dyn(num_agents=N, sampling_period=delta, beta=beta, psi2=psi2, psi1=psi2 + float(rng.uniform(0, 1)),
               eta0=float(rng.choice([0.0, rng.uniform(0.0, 1.0)])))
    pol.theta = pol.theta_min * float(rng.choice([1.0, rng.uniform(1.0, 50.0)]))
    pol.reset()
    since, pending = np.full(N, delta), np.ones(N)
    for _ in range(300):
        ratio = np.exp(rng.normal(0.0, 0.5, N)) * np.where(rng.random(N) < 0.05, 1e6, 1.0)
        fire = pol.compute_action(_obs(ratio, since, pending))
        assert np.all(pol.eta >= 0.0)
        sigma = np.where(pending > 0, pol.psi1, pol.psi2) - ratio
        assert np.all(sigma[fire > 0] < 0)
        updated = (fire > 0) | (rng.random(N) < 0.1)
        since = np.where(updated, delta, since + delta)
        pending = np.where(updated, 0.0, pending)


def test_dynamic_trigger_eta_can_go_negative_when_a_decision_is_dropped():
    """The documented exception: a fire decision that no update follows (a diverged env ignores it)."""
    pol = _dyn(psi1=1.5, psi2=1.5, beta=0.0, theta=0.1)
    pol.reset()
    assert pol.compute_action(_obs([3.0, 1.0], [0.1, 0.1]))[0] == 1
    pol.compute_action(_obs([3.0, 1.0], [0.2, 0.2]))  # A did not update
    assert pol.eta[0] < 0


def test_dynamic_trigger_reset_semantics():
    env = pe.envs.PeticGymEnv("agent_trigger", task="paper")
    pol = make_reference_policy("dynamic", env, eta0=0.25)
    core_obs, _ = env.reset(seed=0)
    state = np.stack([core_obs, core_obs])                    # two batched episodes at t = Delta
    with pytest.raises(ConfigError, match="^reset: .*call policy.reset"):
        pol.compute_action(state)                             # never reset
    pol.reset((3,))
    with pytest.raises(ConfigError, match=r"^reset: .*reset\(\(2,\)\)"):
        pol.compute_action(state)                             # another batch shape
    pol.reset((2,))
    np.testing.assert_array_equal(pol.eta, np.full((2, 4), 0.25))
    pol.compute_action(state)
    with pytest.raises(ConfigError, match="^reset: .*not later"):
        pol.compute_action(state)                             # the same instant twice
    pol.reset(2)                                              # an int is a batch of that many
    pol.compute_action(state)
    obs2, *_ = env.step(np.zeros(env.action_space.shape, dtype=env.action_space.dtype))
    pol.compute_action(np.stack([obs2, obs2]))
    with pytest.raises(ConfigError, match="^reset: .*new episode"):
        pol.compute_action(state)                             # back to t = Delta: a new episode without reset
    # stateless policies take reset too (a no-op), so a caller may reset any policy
    petm = make_reference_policy("petm", env)
    petm.reset((2,))
    np.testing.assert_array_equal(petm.compute_action(state), make_reference_policy("petm", env).compute_action(state))


def test_dynamic_trigger_same_seed_same_result_and_dict_observations():
    from train.evaluation import evaluate_policy

    kw = {"task": "paper"}
    pol = make_reference_policy("dynamic", pe.envs.PeticGymEnv("trigger", **kw))
    a, b = evaluate_policy(pol, "trigger", kw, [7, 8]), evaluate_policy(pol, "trigger", kw, [7, 8])  # reset each
    for name in ("messages", "sq_integral", "final_sq"):
        np.testing.assert_array_equal(a[name], b[name])
    # one parallel env, dict observations: reset() for one episode
    env = pe.parallel_env(task="paper")
    dyn = make_reference_policy("dynamic", env)
    obs, _ = env.reset(seed=7)
    dyn.reset()
    fired = 0
    while env.agents:
        act = dyn.compute_action(obs)
        fired += sum(act.values())
        obs, *_ = env.step(act)
    assert fired > 0 and np.all(dyn.eta >= 0)


def test_dynamic_trigger_defaults_and_arguments():
    from agents import DynamicPETMPolicy, parse_policy_name

    env = pe.envs.PeticGymEnv("trigger", task="paper")
    r = env.unwrapped.config.resolved
    pol = make_reference_policy("dynamic", env)
    assert isinstance(pol, DynamicPETMPolicy)
    assert pol.beta == r.decay_rate and pol.eta0 == 0.0 and (pol.psi1, pol.psi2) == (r.initial_threshold,
                                                                                      r.trigger_threshold)
    assert pol.theta == pytest.approx(max(1.0 / r.decay_rate, r.sampling_period * math.exp(r.decay_rate
                                                                                          * r.sampling_period)))
    slow = pe.envs.PeticGymEnv("trigger", task="paper-delay")        # beta Delta > 0.567: theta_min binds
    sp = make_reference_policy("dynamic", slow)
    assert sp.theta == pytest.approx(sp.theta_min) and sp.theta_min > 1.0 / sp.beta
    assert parse_policy_name("dynamic") == ("dynamic", None)
    for name, kw, fld in [("dynamic:2", {}, "policy"), ("dynamic", {"theta": 1e-4}, "theta"),
                          ("dynamic", {"beta": -1.0}, "beta"), ("dynamic", {"eta0": -0.1}, "eta0"),
                          ("dynamic", {"psi": 0.9}, "psi"), ("dynamic", {"k": 2}, "k"),
                          ("petm", {"theta": 1.0}, "theta"), ("burst", {"beta": 1.0}, "beta"),
                          ("fixed", {"eta0": 1.0}, "eta0")]:
        with pytest.raises(ConfigError, match=f"^{fld}: "):
            make_reference_policy(name, env, **kw)
    with pytest.raises(ConfigError, match="^policy: "):
        make_reference_policy("dynamic", pe.envs.PeticGymEnv("threshold", task="paper")).compute_action(
            np.zeros((1, 4 * 16 + 1)))
