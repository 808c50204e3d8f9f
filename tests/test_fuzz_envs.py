"""Property-based tests of the environments' ``step()`` with arbitrary actions, through the public API only
(``petic_env.parallel_env``, the Gymnasium ids, ``PeticVectorEnv``).

The documented contract (``docs/environments.md``): an invalid action raises
:class:`~petic_env.errors.ConfigError` naming it and changes nothing; a valid one returns finite
observations and rewards, or flags the divergence (``infos[...]["diverged"]``): never a silent NaN,
never another exception type; rewards stay within the bound of :mod:`petic_env.laws.reward`. Reset options
and constructor arguments of any type either work or raise a ``ConfigError`` naming them (the
ParallelEnv warns about a reset option, which PettingZoo's API test passes): never a silently ignored value.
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
from petic_env.laws.reward import REWARD_BOUND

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
    for r in (rewards.values() if isinstance(rewards, dict) else [rewards]):  # bounded, diverged or not
        assert np.all(np.abs(np.asarray(r, dtype=np.float64)) <= 4 * REWARD_BOUND), "a reward beyond the bound"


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


#: Reset options: None, anything, dicts of any keys (the documented ones among them) and values.
MASKS = st.one_of(VALUES, hnp.arrays(np.bool_, st.sampled_from([(3,), (2,), (3, 1)])))
OPTIONS = st.one_of(st.none(), VALUES, st.dictionaries(
    st.one_of(st.sampled_from(["reset_mask", "options", "seed"]), st.text(max_size=3), st.integers(0, 2)),
    MASKS, max_size=3))


def _reset(env, options, **kw):  # noqa: ANN001, ANN202
    """``env.reset(options=options)``: the ConfigError's field, or None when it worked; with the warnings."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            env.reset(seed=0, options=options, **kw)
        except ConfigError as exc:
            return exc.field, caught
    return None, caught


@fuzz_settings(40)
@given(options=OPTIONS)
def test_parallel_env_reset_options(parallel, options):
    field, caught = _reset(parallel, options)
    if not isinstance(options, dict | type(None)):
        assert field == "options"
        return
    assert field is None
    for key in options or {}:  # not silently ignored: each key is named in a warning
        assert any(f"options.{key}" in str(w.message) for w in caught), key


@fuzz_settings(40)
@given(options=OPTIONS)
def test_gym_view_reset_options(gym_env, options):
    field, _ = _reset(gym_env, options)
    ok = options is None or (isinstance(options, dict) and set(options) <= {"reset_mask"})
    assert (field is None) == ok and (ok or field.startswith("options"))


@fuzz_settings(40)
@given(options=OPTIONS)
def test_vector_env_reset_options(vector, options):
    field, _ = _reset(vector, options)
    mask = options.get("reset_mask") if isinstance(options, dict) else None
    good_mask = isinstance(mask, np.ndarray) and mask.dtype == np.bool_ and mask.shape == (3,) and mask.any()
    ok = options is None or (isinstance(options, dict) and set(options) <= {"reset_mask"}
                             and ("reset_mask" not in options or good_mask))
    assert (field is None) == ok and (ok or field.startswith("options"))


BOOL_FIELDS = {"team_reward", "action_clipping"}
REAL_FIELDS = {"tracking_weight", "communication_weight", "effort_weight", "terminal_weight", "horizon",
               "divergence_bound", "shield_threshold", "shield_decay_rate"}
INT_FIELDS = {"noise_block", "max_cycles"}
STR_FIELDS = {"action_mode", "coordination", "model", "scheme", "backend", "infos", "reward", "shield"}
PAIR_FIELDS = {"psi_bounds", "gain_bounds"}
ARGUMENTS = sorted(BOOL_FIELDS | REAL_FIELDS | INT_FIELDS | STR_FIELDS | PAIR_FIELDS | {"scenario", "controller"})
#: Values of every type an argument can be given by mistake (and some right ones).
ARGUMENT_VALUES = st.one_of(
    st.text(max_size=4), st.sampled_from(["0.1", "no", "True", "1", "synchronous", "numpy", "petm", "certified"]),
    st.booleans(), st.sampled_from([np.True_, np.False_, np.float32(0.5), np.int64(3)]), st.none(),
    st.integers(-2, 5), st.integers(-10 ** 30, 10 ** 30), st.floats(allow_nan=True, allow_infinity=True),
    st.lists(st.floats(-3, 3), max_size=3), st.tuples(st.floats(0, 3), st.floats(0, 3)),
    hnp.arrays(st.sampled_from([np.float64, np.bool_, np.int64]), hnp.array_shapes(min_dims=0, max_dims=1, max_side=2)),
    st.complex_numbers(max_magnitude=3), st.dictionaries(st.text(max_size=2), st.integers(), max_size=2))


def _real(v) -> bool:  # noqa: ANN001
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool | np.bool_)


def _right_type(name: str, v) -> bool:  # noqa: ANN001
    """Whether a value that was accepted has the documented type (else it was silently converted)."""
    if name in BOOL_FIELDS:
        return isinstance(v, bool | np.bool_)
    if name in REAL_FIELDS:
        return _real(v) or (v is None and name in ("horizon", "shield_threshold", "shield_decay_rate"))
    if name in INT_FIELDS:
        return (isinstance(v, int | np.integer) and not isinstance(v, bool | np.bool_)) or \
            (v is None and name == "max_cycles")
    if name in STR_FIELDS:
        return isinstance(v, str) or (v is None and name in ("coordination", "shield"))
    if name in PAIR_FIELDS:
        return v == "certified" or (isinstance(v, tuple | list) and len(v) == 2 and all(_real(x) for x in v))
    return True  # scenario, controller: a name, a path or an object


@settings(fuzz_settings(40), **NO_SHRINK)
@given(name=st.sampled_from(ARGUMENTS), value=ARGUMENT_VALUES)
def test_constructor_arguments_of_any_type(name, value):
    """Every argument of a wrong type or value is a ConfigError naming it; what is accepted had the right type."""
    kw = {"horizon": 0.45, name: value}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # e.g. numpy's ComplexWarning or an overflow in a cast
            env = petic_env.parallel_env(**kw)
    except ConfigError as exc:
        assert exc.field.split(".")[0] == name, (exc.field, name, value)
        return
    assert _right_type(name, value), (name, value)
    if name in BOOL_FIELDS | (REAL_FIELDS - {"horizon"}) and value is not None:
        assert getattr(env.config, name) == value
