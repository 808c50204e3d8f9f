"""The laws of petic_env.laws: one definition, the same values on numpy arrays, compiled scalars and torch.

Each law is evaluated on random inputs three ways: as Python on NumPy arrays (the reference engine),
compiled by numba on scalars (the fast engine) and on torch tensors (the torch engine). Apart from the
transcendental functions (NumPy, libm and torch each have their own ``exp``, ``tanh`` and ``sin``, which
differ in the last bit; the fast engine's sine is a polynomial, < 2 ulp) they must agree bitwise; and
the values must be the formulas of the paper, checked against expressions written out here.
"""

from __future__ import annotations

import numpy as np
import pytest

from petic_env.engines.noise import standard_normal
from petic_env.engines.rows import HAVE_NUMBA, njit
from petic_env.laws import impulse, nonlinearity, primitives, reward, sde, topology, trigger

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")

RNG = np.random.default_rng(0)
X = [RNG.normal(scale=3.0, size=200) for _ in range(6)]


def _compiled(law, n_args: int):  # noqa: ANN001, ANN202
    """A numba loop applying ``law`` elementwise to ``n_args`` float arrays."""
    if n_args == 2:
        @njit
        def f(a, b):
            return np.array([law(a[k], b[k]) for k in range(a.shape[0])])
    elif n_args == 3:
        @njit
        def f(a, b, c):
            return np.array([law(a[k], b[k], c[k]) for k in range(a.shape[0])])
    elif n_args == 4:
        @njit
        def f(a, b, c, d):
            return np.array([law(a[k], b[k], c[k], d[k]) for k in range(a.shape[0])])
    elif n_args == 5:
        @njit
        def f(a, b, c, d, e):
            return np.array([law(a[k], b[k], c[k], d[k], e[k]) for k in range(a.shape[0])])
    else:
        @njit
        def f(a, b, c, d, e, g):
            return np.array([law(a[k], b[k], c[k], d[k], e[k], g[k]) for k in range(a.shape[0])])
    return f


CASES = {
    "euler_maruyama": (sde.euler_maruyama, 5, lambda s, d, g, w, dt: s + d * dt + g * w),
    "milstein": (sde.milstein, 6, lambda s, d, g, h, w, dt: s + d * dt + g * w + 0.5 * h * (w * w - dt)),
    "energy_consumption": (topology.energy_consumption, 5, lambda t, o, p, n, c: o + p * t + c * n),
    "energy_weight": (topology.energy_weight, 2, lambda a, tau: np.exp(-a * tau)),
    "impulse_scale": (impulse.impulse_scale, 2, lambda k, w: k * w),
    "lyapunov_W": (trigger.lyapunov_W, 3, lambda q, g, t: np.exp(g * t) * q),
    "tracking_increment": (reward.tracking_increment, 2, lambda q, dt: q * dt),
    "reward": (reward.reward, 6, lambda wy, wc, wu, tr, m, e: -(wy * tr + wc * m + wu * e)),
}


TRANSCENDENTAL = {"energy_weight", "lyapunov_W"}  # exp: each library's own, equal to a few ulp
ULP4 = 4 * np.finfo(float).eps


def _same(got, want, name):  # noqa: ANN001, ANN202
    if name in TRANSCENDENTAL:
        np.testing.assert_allclose(got, want, rtol=ULP4, atol=0)
    else:
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("name", list(CASES))
def test_law_is_the_same_on_arrays_compiled_and_tensors(name):
    law, n, formula = CASES[name]
    args = [x * 0.1 if name in TRANSCENDENTAL else x for x in X[:n]]
    want = formula(*args)
    np.testing.assert_array_equal(law(*args), want)                      # NumPy arrays: the same expression
    _same(_compiled(law, n)(*args), want, name)                          # compiled scalars
    torch = pytest.importorskip("torch")
    _same(law(*[torch.as_tensor(a) for a in args]).numpy(), want, name)  # torch tensors


def test_delayed_state_slots_and_interpolation():
    """(000): the ring-buffer slots of max(k - l, 0) and max(k - l - 1, 0), the same for a step, an array of
    steps and compiled; the interpolation (1 - f) s0 + f s1, exactly s0 at f = 0 (even beside an inf)."""
    from numba import njit

    k, lag, L = np.arange(0, 12), 3, 5
    want0, want1 = np.maximum(k - lag, 0) % L, np.maximum(k - lag - 1, 0) % L
    got0, got1 = impulse.delay_slots(k, lag, L)
    np.testing.assert_array_equal(got0, want0)
    np.testing.assert_array_equal(got1, want1)
    slots = njit(lambda k, lag, L: impulse.delay_slots(k, lag, L))
    assert [slots(int(x), lag, L) for x in k] == list(zip(want0.tolist(), want1.tolist(), strict=True))
    assert impulse.delay_grid(0.0045, 0.003) == (1, pytest.approx(0.5), 3)
    assert impulse.delay_grid(0.0, 0.003) == (0, 0.0, 0)
    interp = njit(lambda a, b, f: impulse.delayed_state(a, b, f))
    assert interp(2.0, 4.0, 0.25) == 2.5 == impulse.delayed_state(2.0, 4.0, 0.25)
    assert interp(2.0, np.inf, 0.0) == 2.0
    np.testing.assert_array_equal(impulse.delayed_state(np.array([2.0, 1.0]), np.array([np.inf, 3.0]), 0.0),
                                  [2.0, 1.0])


def test_terminal_term_is_absent_without_its_weight():
    """w_T = 0 leaves the reward as it is, even where the log term is infinite (no 0 * inf = NaN); w_T > 0 adds
    -w_T * terminal, on arrays and compiled alike."""
    from numba import njit

    compiled = njit(lambda r, w, t: reward.with_terminal(r, w, t))
    r, term = np.array([-1.0, -2.0]), np.array([np.inf, -3.0])
    np.testing.assert_array_equal(reward.with_terminal(r, 0.0, term), r)
    assert compiled(-1.0, 0.0, np.inf) == -1.0
    np.testing.assert_array_equal(reward.with_terminal(r, 0.5, np.array([2.0, -3.0])), [-2.0, -0.5])
    assert compiled(-1.0, 0.5, 2.0) == -2.0


def test_client_reward_is_bounded_and_the_divergence_penalty():
    """What a client sees: within +-REWARD_BOUND, inf clipped to the bound, NaN and a diverged path the penalty;
    the same on arrays, compiled scalars and torch tensors."""
    R, P = reward.REWARD_BOUND, reward.DIVERGENCE_PENALTY
    assert P == -R and reward.WEIGHT_MAX == R and R < np.finfo(np.float32).max
    r = np.array([-0.5, 3.0, -4e23, 2e7, -np.inf, np.inf, np.nan, -0.5, 0.0])
    dead = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0])
    want = np.array([-0.5, 3.0, -R, R, -R, R, P, P, P])
    np.testing.assert_array_equal(reward.client_reward(r, dead), want)
    np.testing.assert_array_equal(reward.client_reward(r, dead.astype(bool)), want)
    np.testing.assert_array_equal(_compiled(reward.client_reward, 2)(r, dead), want)
    compiled_bool = njit(lambda a, d: reward.client_reward(a, d))
    assert compiled_bool(-4e23, False) == -R and compiled_bool(-0.5, True) == P and compiled_bool(-0.5, False) == -0.5
    torch = pytest.importorskip("torch")
    np.testing.assert_array_equal(reward.client_reward(torch.as_tensor(r), torch.as_tensor(dead > 0)).numpy(), want)


@pytest.mark.parametrize("reset", [False, True])
def test_impulse_jump_forms(reset):
    """(00)/(06): dz = k_i U_i; (15) as printed: z(t_s) = k_i U_i, i.e. dz = k_i U_i - z."""
    u, s, z = X[:3]
    want = u * s - z if reset else u * s
    np.testing.assert_array_equal(impulse.impulse_jump(u, s, z, reset), want)

    @njit
    def f(u, s, z):
        return np.array([impulse.impulse_jump(u[k], s[k], z[k], reset) for k in range(u.shape[0])])
    np.testing.assert_array_equal(f(u, s, z), want)


def test_firing_rules():
    W, psi, Ws, act = np.abs(X[0]), 1.0 + np.abs(X[1]), np.abs(X[2]), (X[3] > 0).astype(float)
    np.testing.assert_array_equal(trigger.fires(trigger.rule_code("petm"), W, psi, Ws, act), W > psi * Ws)
    np.testing.assert_array_equal(trigger.fires(trigger.rule_code("action"), W, psi, Ws, act), act != 0)
    assert trigger.fires(trigger.rule_code("periodic"), W, psi, Ws, act).all()
    assert not trigger.fires(trigger.rule_code("none"), W, psi, Ws, act).any()

    @njit
    def compiled(rule, W, psi, Ws, act):
        return np.array([trigger.fires(rule, W[k], psi[k], Ws[k], act[k]) for k in range(W.shape[0])])
    for rule in range(len(trigger.TRIGGER_RULES)):
        np.testing.assert_array_equal(compiled(rule, W, psi, Ws, act), trigger.fires(rule, W, psi, Ws, act))


def test_the_rules_that_read_W_and_the_forms_that_read_z_are_declared_in_the_laws():
    """The engines compute W(y(t)) only for ``trigger.RULES_READING_W`` and z(t_s^-) only for
    ``impulse.FORMS_READING_Z`` (``reads_W`` / ``reads_z``, compiled too): every rule whose decision changes with W,
    and every form whose jump changes with z, must be declared there (an undeclared one would read a stale buffer)."""
    assert set(trigger.RULES_READING_W) <= set(trigger.TRIGGER_RULES)
    assert set(impulse.FORMS_READING_Z) <= set(impulse.IMPULSE_FORMS)
    compiled_W = njit(lambda rule: trigger.reads_W(rule))
    compiled_z = njit(lambda form: impulse.reads_z(form))
    for name, code in trigger.TRIGGER_CODES.items():
        depends = bool(trigger.fires(code, 0.0, 1.0, 1.0, 0.0) != trigger.fires(code, 1e300, 1.0, 1.0, 0.0))
        assert trigger.reads_W(code) == depends == (name in trigger.RULES_READING_W), name
        assert compiled_W(code) == depends, name
    for name, code in impulse.IMPULSE_FORM_CODES.items():
        depends = bool(impulse.impulse_jump(1.0, 1.0, 0.0, code) != impulse.impulse_jump(1.0, 1.0, 5.0, code))
        assert impulse.reads_z(code) == depends == (name in impulse.FORMS_READING_Z), name
        assert compiled_z(code) == depends, name


def test_observation_size_is_the_fields_sizes():
    for m in (1, 3, 7):
        assert reward.observation_size(m) == sum(m if size == "m" else size for _, size in reward.OBSERVATION_FIELDS)


@pytest.mark.parametrize("m", [1, 3, 7])
def test_observation_layout_tiles_the_row_in_field_order(m):
    """The layout is the fields of OBSERVATION_FIELDS, in order, side by side: y at 0:m, e at m:2m, then the
    four scalars (hand-written for the paper's order)."""
    layout = reward.observation_layout(m)
    assert list(layout) == [name for name, _ in reward.OBSERVATION_FIELDS]
    assert [(sl.start, sl.stop) for sl in layout.values()] == [
        (0, m), (m, 2 * m), (2 * m, 2 * m + 1), (2 * m + 1, 2 * m + 2), (2 * m + 2, 2 * m + 3), (2 * m + 3, 2 * m + 4)]


def test_episode_end_and_agent_reward_laws():
    """episode_end: the last instant or a dead path; agent_reward: own reward, or the team's sum -- on numpy,
    compiled scalars and torch alike."""
    last = np.array([False, True, False, True])
    alive = np.array([True, True, False, False])
    np.testing.assert_array_equal(reward.episode_end(last, alive), [False, True, True, True])
    r, tot = np.array([1.0, -2.0]), np.array([5.0, 5.0])
    np.testing.assert_array_equal(reward.agent_reward(r, tot, False), r)
    np.testing.assert_array_equal(reward.agent_reward(r, tot, True), tot)

    @njit
    def compiled(last, alive, r, tot, team):
        ends = np.array([reward.episode_end(last[k], alive[k]) for k in range(last.shape[0])])
        got = np.array([reward.agent_reward(r[k], tot[k], team) for k in range(r.shape[0])])
        return ends, got
    ends, got = compiled(last, alive, r, tot, True)
    np.testing.assert_array_equal(ends, [False, True, True, True])
    np.testing.assert_array_equal(got, tot)
    torch = pytest.importorskip("torch")
    np.testing.assert_array_equal(reward.episode_end(torch.tensor(last), torch.tensor(alive)).numpy(),
                                  [False, True, True, True])


def test_observation_entry_and_ratio():
    tiny = np.finfo(np.float32).tiny
    x = np.array([0.0, -0.0, 1e-40, -1e-40, tiny, 3.0, -2e31, 5e35, np.inf, np.nan])
    got = reward.observation_entry(x, 1e30)
    np.testing.assert_array_equal(got[[0, 1, 2, 3]], 0.0)
    np.testing.assert_array_equal(np.signbit(got[[0, 1, 2, 3]]), np.signbit(x[[0, 1, 2, 3]]))
    np.testing.assert_array_equal(got[4:9], [tiny, 3.0, -1e30, 1e30, 1e30])
    assert np.isnan(got[9])
    W, Ws = np.array([1.0, 0.0, 2.0, 1e300, np.inf]), np.array([0.0, 0.0, 4.0, 1e-300, np.inf])
    with np.errstate(over="ignore", invalid="ignore"):
        r = reward.w_ratio(W, Ws, 1e30)
    np.testing.assert_array_equal(r, [1e30, 1.0, 0.5, 1e30, 1.0])

    @njit
    def compiled(x, W, Ws):
        return (np.array([reward.observation_entry(v, 1e30) for v in x]),
                np.array([reward.w_ratio(W[k], Ws[k], 1e30) for k in range(W.shape[0])]))
    c1, c2 = compiled(x, W, Ws)
    np.testing.assert_array_equal(c1, got)
    np.testing.assert_array_equal(np.signbit(c1), np.signbit(got))
    np.testing.assert_array_equal(c2, r)


# ---------------------------------------------------------------------- nonlinearity registry
@pytest.mark.parametrize("kind", [k.name for k in nonlinearity.ELEMENTWISE])
def test_every_kind_is_one_formula_on_every_engine(kind):
    """``term`` (numpy), the compiled dispatch ``elementwise`` and torch give the same a g(w x); g(0) = 0 and
    |g'| <= L_g (Assumption 3), checked numerically."""
    k = nonlinearity.elementwise_kind(kind)
    x = np.concatenate([X[0], [0.0, 1e-9, 50.0, -1e6]])
    a, w = 0.7, 1.3
    want = nonlinearity.term(kind, x, a, w)
    code = nonlinearity.kind_code(kind)

    @njit
    def compiled(x):
        return np.array([a * nonlinearity.elementwise(code, w * v) for v in x])
    np.testing.assert_allclose(compiled(x), want, rtol=ULP4, atol=4.5e-16 * a)
    torch = pytest.importorskip("torch")
    np.testing.assert_allclose(nonlinearity.term(kind, torch.as_tensor(x), a, w).numpy(), want, rtol=ULP4,
                               atol=4.5e-16 * a)
    assert k.g(np.zeros(1))[0] == 0.0
    v = np.linspace(-5, 5, 20001)
    slopes = np.abs(np.diff(k.g(v)) / np.diff(v))
    assert slopes.max() <= k.lipschitz_g * (1 + 1e-9)


def test_saturation_is_a_clip():
    """The worked example of docs/architecture.md: a clip(x / s, -1, 1), written with w = 1/s."""
    x = np.linspace(-3, 3, 13)
    np.testing.assert_array_equal(nonlinearity.term("saturation", x, 2.0, 1 / 1.5), 2.0 * np.clip(x / 1.5, -1, 1))


def test_unregistered_kinds_have_no_code():
    from petic_env.errors import ConfigError

    with pytest.raises(ConfigError, match="spline"):
        nonlinearity.kind_code("spline")


# ---------------------------------------------------------------------- the fast engine's primitives
def test_compiled_sine_is_libm():
    """The numba overload of :func:`primitives.sin` is ``math.sin``: bitwise numpy's sine (same libm)."""
    x = np.concatenate([np.linspace(-60, 60, 20_001), [1e5, -1e5, 0.0, -0.0, 5e-324, 3e5, 1e9, -7e12]])

    @njit
    def vsin(x):
        out = np.empty_like(x)
        for i in range(x.size):
            out[i] = primitives.sin(x[i])
        return out
    np.testing.assert_array_equal(vsin(x), np.sin(x))


@pytest.mark.parametrize("shape", [(1,), (7, 3), (40, 1000, 2)])
def test_compiled_normals_equal_numpy_generator(shape):
    """numba's Generator draws NumPy's numbers from the same state, and advances the Python object alike."""
    a, b = np.random.default_rng(11), np.random.default_rng(11)
    z = standard_normal(a, shape)
    np.testing.assert_array_equal(z, b.standard_normal(shape))
    assert a.standard_normal() == b.standard_normal()
