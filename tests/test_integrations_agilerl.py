"""AgileRL (the ``[agilerl]`` extra, its own environment): the vectorised PettingZoo env, state(), IPPO."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

pytest.importorskip("agilerl")

import petic_env as pe  # noqa: E402
from petic_env.integrations.agilerl import make_vec_env, train_ippo, vec_states  # noqa: E402


def test_vectorised_env_and_states():
    env = make_vec_env(2, controller="petic-delay", infos="lean")
    try:
        obs, _ = env.reset(seed=0)
        states = vec_states(env)
        assert states.shape == (2, 65)
        ref = pe.parallel_env(controller="petic-delay", infos="lean")
        ref.reset(seed=0)
        np.testing.assert_array_equal(states[0], ref.state())  # worker 0 seeded with 0
        for _ in range(120):
            env.step({a: np.ones(2, dtype=np.int64) for a in env.possible_agents})
        assert np.isfinite(vec_states(env)).all()
    finally:
        env.close()


def test_ippo_trains():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pop, fitness = train_ippo(2, max_steps=300, controller="petic-delay", horizon=1.0, infos="lean")
    ours = [f"{w.filename}:{w.lineno}: {w.message}" for w in caught
            if "petic_env" in w.filename and issubclass(w.category, DeprecationWarning | FutureWarning)]
    assert not ours, ours  # e.g. AgileRL 2.58's create_population(): use IPPO.population()
    steps = pop[0].steps[-1] if isinstance(pop[0].steps, list) else pop[0].steps
    assert len(pop) == 1 and steps >= 300
    assert all(math.isfinite(float(np.mean(f))) for f in fitness)
