"""The env step's constants as one explicit plan (petic_env.envs.core.EnvStepPlan, env_step_plan).

The plan is built from the configuration alone (no PeticCore), frozen, equal across envs of one
configuration; PeticCore takes its constants from it and the compiled step (EnvKernel) is built from it,
its state bound by name (PeticCore.state_arrays).
"""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest

import petic_env as pe
from petic_env.engines.rows import HAVE_NUMBA
from petic_env.envs.core import EnvConfig, EnvStepPlan, PeticCore, StepRows, env_step_plan
from petic_env.errors import ConfigError

needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")


def test_the_plan_is_built_without_a_core(monkeypatch):
    def no_core(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        raise AssertionError("env_step_plan built a PeticCore")

    monkeypatch.setattr(PeticCore, "__init__", no_core)
    plan = env_step_plan(EnvConfig(action_mode="threshold"))
    assert isinstance(plan, EnvStepPlan) and isinstance(plan.rows, StepRows)
    assert plan.action_mode == "threshold" and plan.n_instants == EnvConfig(action_mode="threshold").episode_steps


def test_the_plan_is_frozen():
    plan = env_step_plan(EnvConfig())
    with pytest.raises(dataclasses.FrozenInstanceError):
        plan.q = 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        plan.rows.H_val = np.zeros(1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        plan.weights.tracking = 0.0
    for a in (plan.P, plan.P_ii, plan.H, plan.neighbours, plan.in_degree, plan.gain_box[0], plan.rows.qv,
              plan.rows.step_cols):
        with pytest.raises(ValueError, match="read-only"):
            a.flat[0] = 1
    with pytest.raises(TypeError):
        hash(plan)


def test_envs_of_one_config_have_equal_plans():
    a, b = pe.parallel_env(action_mode="gain"), pe.parallel_env(action_mode="gain")
    assert a.core.plan is not b.core.plan
    assert a.core.plan == b.core.plan == env_step_plan(EnvConfig(action_mode="gain"))
    assert a.core.plan != env_step_plan(EnvConfig(action_mode="threshold"))
    assert a.core.plan != env_step_plan(EnvConfig(action_mode="gain", effort_weight=0.5))
    assert pickle.loads(pickle.dumps(a.core.plan)) == a.core.plan


def test_the_core_takes_its_constants_from_the_plan():
    core = PeticCore(EnvConfig(action_mode="gain", shield="certified-gains"), num_envs=2)
    plan = core.plan
    assert core.P is plan.P and core.P_ii is plan.P_ii and core.neighbours is plan.neighbours
    assert core.in_degree is plan.in_degree and core._H is plan.H and core.gain_box is plan.gain_box
    assert (core.q, core.n_steps, core.n_instants, core.rule) == (plan.q, plan.n_steps, plan.n_instants, plan.rule)
    assert plan.gain_shield and np.isfinite(plan.gain_box[0]).all()
    assert np.array_equal(plan.H, core.loop._H)  # the closed loop's L + B
    assert plan.obs_offset("pending") == dict(plan.obs_layout)["pending"] == plan.obs_dim - 1


def test_an_unknown_field_or_a_bad_config_raises_by_name():
    plan = env_step_plan(EnvConfig())
    with pytest.raises(TypeError, match="bogus"):
        dataclasses.replace(plan, bogus=1)
    with pytest.raises(TypeError, match="bogus"):
        dataclasses.replace(plan.rows, bogus=1)
    with pytest.raises(TypeError, match="bogus"):
        EnvConfig(bogus=1)
    with pytest.raises(ConfigError, match="horizon") as err:
        env_step_plan(EnvConfig(horizon=1e-6))
    assert err.value.field == "horizon"


@needs_numba
def test_state_arrays_name_the_compiled_state():
    from petic_env.envs.kernel import ENV_STATE_FIELDS

    core = PeticCore(EnvConfig(controller="certified-delay"), num_envs=2)
    arrays = core.state_arrays()
    assert set(arrays) == set(ENV_STATE_FIELDS) - {"W_cur"}
    assert arrays["S"] is core.loop.S and arrays["S"].base is core.kernel.S_T
    assert arrays["hist"] is not None and arrays["kstep"] is core.loop.k and arrays["nbuf"] is core.noise.buf
    assert PeticCore(EnvConfig(), num_envs=1).state_arrays()["hist"] is None  # no actuation delay


@needs_numba
@pytest.mark.parametrize("kw", [{}, {"action_mode": "impulse", "shield": "petm+certified-gains"},
                                {"controller": "certified-delay", "reward": "log", "terminal_weight": 0.3}])
def test_a_kernel_built_from_a_plan_steps_like_the_env(kw):
    """An EnvKernel built from env_step_plan alone, bound to a second core's state, gives the env's step
    outputs bit for bit (same seeds, same actions)."""
    from petic_env.envs.kernel import EnvKernel

    B = 3
    config = EnvConfig(**kw)
    env, other = PeticCore(config, num_envs=B), PeticCore(config, num_envs=B)
    other.kernel = EnvKernel(env_step_plan(config), B)
    other._bind_kernel()
    rng = np.random.default_rng(5)
    for core in (env, other):
        core.reset(np.ones(B, dtype=bool), [np.random.default_rng(50 + b) for b in range(B)])
    assert np.array_equal(env.observations(), other.observations())
    low, high = np.repeat(config.action_bounds[0], env.N), np.repeat(config.action_bounds[1], env.N)
    for _ in range(10):
        a = rng.uniform(low, np.minimum(high, low + 3.0), env.action_shape)
        a[:, :env.N] = rng.integers(0, 2, (B, env.N)) if config.action_mode in ("trigger", "impulse") else \
            a[:, :env.N]
        one, two = env.step(a), other.step(a)
        assert one.keys() == two.keys()
        for name in one:
            assert np.array_equal(one[name], two[name]), name
        assert np.array_equal(env.global_state(), other.global_state())
        done = one["truncated"]
        if done.any():
            for core in (env, other):
                core.reset(done, [np.random.default_rng(99) for _ in range(B)])
