"""Property-based tests of the environments' ``step()`` with arbitrary actions, through the public API only
(``petic_env.parallel_env``, the Gymnasium ids, ``PeticVectorEnv``).

The documented contract (``docs/environments.md``): an invalid action raises
:class:`~petic_env.errors.ConfigError` naming it and changes nothing; a valid one returns finite
observations and rewards, or flags the divergence (``infos[...]["diverged"]``): never a silent NaN,
never another exception type.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from fuzzing import fuzz_settings  # tests/ is on sys.path
from hypothesis import Phase, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import petic_env
from petic_env.envs import PeticVectorEnv
from petic_env.errors import ConfigError

SHORT = {"controller": "certified-delay", "horizon": 0.45}  # 5 sampling instants: episodes end inside a test

SHAPES = hnp.array_shapes(min_dims=0, max_dims=2, min_side=0, max_side=5)
#: Numbers of every kind (NaN, inf, huge, out of range), numeric arrays of any shape.
NUMERIC = st.one_of(st.booleans(), st.integers(-3, 3), st.integers(-10 ** 20, 10 ** 20),
                    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([1.0, 1.5, 2.0, -5.0, 5.0, 0.5]),
                    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=3),
                    hnp.arrays(st.sampled_from([np.float64, np.float32, np.int64, np.int8, np.uint8, np.bool_]),
                               SHAPES))
#: Everything else an action can be: None, text, complex numbers.
OTHER = st.one_of(st.none(), st.text(max_size=3), hnp.arrays(np.complex128, SHAPES), st.lists(st.none(), max_size=2))
VALUES = st.one_of(NUMERIC, OTHER)
KEYS = ("nobody",)

NO_SHRINK = {"phases": [Phase.explicit, Phase.reuse, Phase.generate]}  # an expected failure costs no shrinking


def _valid_value(mode: str):  # noqa: ANN202
    if mode == "trigger":
        return st.sampled_from([0, 1, np.int64(1), True])
    lo, hi = (1.0, 2.0) if mode == "threshold" else (-5.0, 5.0)
    return st.floats(lo, hi).map(lambda v: np.array([v], np.float32))


def _finite_or_flagged(obs, rewards, diverged: bool) -> None:  # noqa: ANN001
    values = [np.asarray(o, dtype=np.float64) for o in (obs.values() if isinstance(obs, dict) else [obs])]
    values += [np.asarray(r, dtype=np.float64) for r in (rewards.values() if isinstance(rewards, dict) else [rewards])]
    if not diverged:
        assert all(np.all(np.isfinite(v)) for v in values), "a NaN or inf without a divergence flag"


@pytest.fixture(scope="module", params=["trigger", "threshold", "gain"])
def parallel(request):  # noqa: ANN001, ANN201
    return petic_env.parallel_env(action_mode=request.param, **SHORT)


def _parallel_steps(env, data, values, extra_keys) -> None:  # noqa: ANN001
    env.reset(seed=data.draw(st.integers(0, 2 ** 31), label="seed"))
    mode = env.config.action_mode
    for _ in range(data.draw(st.integers(1, 6), label="steps")):
        if not env.agents:
            env.reset(seed=0)
        agents = list(env.agents)
        keys = data.draw(st.one_of(st.just(agents), st.lists(st.sampled_from([*agents, *extra_keys]), max_size=5)),
                         label="keys")
        actions = {k: data.draw(st.one_of(_valid_value(mode), values), label=f"action {k}") for k in keys}
        if data.draw(st.integers(0, 9), label="non-dict") == 0:
            actions = data.draw(values, label="not a dict")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")  # e.g. numpy's ComplexWarning: a value silently changed
                obs, rewards, terms, truncs, infos = env.step(actions)
        except ConfigError as exc:
            assert exc.field
            continue
        diverged = any(i.get("diverged", False) for i in infos.values())
        _finite_or_flagged(obs, rewards, diverged)


@fuzz_settings(40)
@given(data=st.data())
def test_parallel_env_numeric_actions(parallel, data):
    """Numbers of any kind and shape, missing and unknown agents."""
    _parallel_steps(parallel, data, NUMERIC, KEYS)


@settings(fuzz_settings(40), **NO_SHRINK)
@given(data=st.data())
def test_parallel_env_arbitrary_actions(parallel, data):
    """Anything as an action (None, text, complex), agent keys of any type."""
    _parallel_steps(parallel, data, VALUES, (*KEYS, 0, None))


GYM_IDS = ["petic_env/PETIC-Trigger-v0", "petic_env/PETIC-AgentTrigger-v0", "petic_env/PETIC-Threshold-v0",
           "petic_env/PETIC-Gain-v0"]


@pytest.fixture(scope="module", params=GYM_IDS)
def gym_env(request):  # noqa: ANN001, ANN201
    return gym.make(request.param, horizon=0.45)


def _gym_steps(env, data, values) -> None:  # noqa: ANN001
    env.reset(seed=data.draw(st.integers(0, 2 ** 31), label="seed"))
    done = False
    for _ in range(data.draw(st.integers(1, 6), label="steps")):
        if done:
            env.reset(seed=0)
        action = data.draw(st.one_of(st.just(env.action_space.sample()), values), label="action")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                warnings.filterwarnings("ignore", module="gymnasium")  # the passive checker's own notes
                obs, reward, term, trunc, info = env.step(action)
        except ConfigError as exc:
            assert exc.field
            continue
        done = term or trunc
        _finite_or_flagged(obs, reward, bool(info.get("diverged", False)))


@fuzz_settings(40)
@given(data=st.data())
def test_gym_view_numeric_actions(gym_env, data):
    """Numbers of any kind and shape."""
    _gym_steps(gym_env, data, NUMERIC)


@settings(fuzz_settings(40), **NO_SHRINK)
@given(data=st.data())
def test_gym_view_arbitrary_actions(gym_env, data):
    _gym_steps(gym_env, data, VALUES)


@pytest.fixture(scope="module", params=["agent_trigger", "threshold"])
def vector(request):  # noqa: ANN001, ANN201
    return PeticVectorEnv(num_envs=3, view=request.param, horizon=0.45)


@fuzz_settings(40)
@given(data=st.data())
def test_vector_env_arbitrary_actions(vector, data):
    env = vector
    env.reset(seed=data.draw(st.integers(0, 2 ** 31), label="seed"))
    for _ in range(data.draw(st.integers(1, 6), label="steps")):
        action = data.draw(st.one_of(st.just(env.action_space.sample()), VALUES), label="action")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                obs, reward, term, trunc, info = env.step(action)
        except ConfigError as exc:
            assert exc.field
            continue
        div = np.asarray(info.get("diverged", np.zeros(3, bool)))
        for b in range(3):
            _finite_or_flagged(obs[b], reward[b], bool(div[b]))
