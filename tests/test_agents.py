"""Reference policies: decisions from observations, formats, and their closed-loop behaviour."""

from __future__ import annotations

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
