"""Named nonlinearities (Assumption 3): f(0) = 0, the Lipschitz constants, the stacked
evaluator and the file mapping (petic_env/nonlinearity.py)."""

from __future__ import annotations

import numpy as np
import pytest

from petic_env import ConfigError, Nonlinearity
from petic_env.nonlinearity import StackedNonlinearity

SINE = Nonlinearity(kind="sine", amplitude=(0.5, 0.7, 0.5), frequency=(0.3, 0.5, 0.9),
                    inputs=(0, 1, 2), outputs=(3, 4, 5))            # the paper's UAV f_i
TANH_SHARED = Nonlinearity(kind="tanh", amplitude=(2.0, -1.0, 0.5), frequency=(1.5, 2.0, -3.0),
                           inputs=(0, 0, 1), outputs=(1, 2, 3))     # two terms read input 0
LINEAR = Nonlinearity(kind="linear", matrix=np.array([[0.0, 2.0, 0.0], [-1.0, 0.5, 0.0], [0.3, 0.0, -1.2]]))


def ratios(f: Nonlinearity, rng: np.random.Generator, dim: int, n: int = 20000, scale: float = 3.0):
    """|f(x) - f(x')| / |x - x'| for random pairs."""
    x = rng.normal(scale=scale, size=(n, dim))
    xp = x + rng.normal(scale=rng.choice([1e-3, 0.1, 1.0, 5.0], size=(n, 1)), size=(n, dim))
    return np.linalg.norm(f(x) - f(xp), axis=1) / np.linalg.norm(x - xp, axis=1)


@pytest.mark.parametrize(("f", "L"), [
    (SINE, 0.45),                                     # max |a_k w_k| with distinct inputs
    (TANH_SHARED, np.sqrt(3.0 ** 2 + 2.0 ** 2)),     # input 0 feeds two outputs: sqrt(sum (a w)^2)
    (Nonlinearity(), 0.0),
])
def test_lipschitz_constants_by_hand(f, L):
    assert f.lipschitz == pytest.approx(L, rel=1e-15)


def test_linear_lipschitz_is_spectral_norm():
    assert LINEAR.lipschitz == pytest.approx(np.linalg.svd(LINEAR.matrix, compute_uv=False)[0], rel=1e-14)


@pytest.mark.parametrize(("f", "dim"), [(SINE, 6), (TANH_SHARED, 4), (LINEAR, 3)])
def test_lipschitz_bound_holds_on_random_pairs(f, dim):
    """|f(x) - f(x')| <= L |x - x'| on 20000 random pairs (a sup bound: no statistics needed)."""
    r = ratios(f, np.random.default_rng(1), dim)
    assert r.max() <= f.lipschitz * (1 + 1e-12)


@pytest.mark.parametrize(("f", "dim"), [(SINE, 6), (TANH_SHARED, 4), (LINEAR, 3)])
def test_lipschitz_bound_is_nearly_attained(f, dim):
    """The constant is tight: near x = 0 along the worst direction the ratio is L (1 - O(eps^2))."""
    eps = 1e-4
    if f.kind == "linear":
        _, _, vt = np.linalg.svd(f.matrix)
        d = vt[0]
    else:
        slopes = np.asarray(f.amplitude) * np.asarray(f.frequency)
        col = np.zeros(dim)
        np.add.at(col, list(f.inputs), slopes ** 2)
        d = np.eye(dim)[np.argmax(col)]
    x, xp = np.zeros((1, dim)), eps * d[None]
    ratio = np.linalg.norm(f(x) - f(xp)) / np.linalg.norm(x - xp)
    assert ratio == pytest.approx(f.lipschitz, rel=1e-6)
    # and random pairs come close (within 5 %), i.e. the constant is not loose by a factor
    assert ratios(f, np.random.default_rng(2), dim, scale=0.05).max() >= 0.95 * f.lipschitz


@pytest.mark.parametrize("f", [SINE, TANH_SHARED, LINEAR, Nonlinearity()])
def test_vanishes_at_zero(f):
    """Assumption 3: f(0) = 0."""
    dim = 3 if f.kind == "linear" else 6
    np.testing.assert_array_equal(f(np.zeros((2, dim))), 0.0)


def test_elementwise_formula():
    """sine: component outputs[k] = a_k sin(w_k x[inputs[k]]), others 0."""
    x = np.array([[0.4, -1.3, 2.2, 7.0, 8.0, 9.0]])
    expected = np.array([[0, 0, 0, 0.5 * np.sin(0.3 * 0.4), 0.7 * np.sin(0.5 * -1.3), 0.5 * np.sin(0.9 * 2.2)]])
    np.testing.assert_allclose(SINE(x), expected, rtol=1e-15)
    np.testing.assert_allclose(TANH_SHARED(np.array([1.0, 0.5, 0.0, 0.0]))[..., 1:],
                               [2 * np.tanh(1.5), -np.tanh(2.0), 0.5 * np.tanh(-1.5)], rtol=1e-15)


def test_linear_kind_is_matrix_product():
    x = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_allclose(LINEAR(x), x @ LINEAR.matrix.T, rtol=1e-15)


def test_sine_on_positions_builds_the_paper_term():
    f = Nonlinearity.sine_on_positions([0.5, 0.7, 0.5], [0.3, 0.5, 0.9], dim=6)
    assert f.to_dict() == SINE.to_dict()
    g = Nonlinearity.sine_on_positions([0.5, 0.7], [0.3, 0.5], dim=4)
    assert g.inputs == (0, 1) and g.outputs == (2, 3)


def test_stacked_equals_per_block_evaluation():
    """StackedNonlinearity on the concatenated state equals evaluating every block on its slice."""
    blocks = [Nonlinearity(), SINE, LINEAR, TANH_SHARED,
              Nonlinearity(kind="sine", amplitude=(1.0,), frequency=(2.0,), inputs=(1,), outputs=(0,))]
    dims = [2, 6, 3, 4, 2]
    offsets = np.concatenate([[0], np.cumsum(dims)[:-1]])
    D = int(sum(dims))
    stacked = StackedNonlinearity(blocks, offsets, D)
    S = np.random.default_rng(3).normal(scale=2.0, size=(7, D))
    expected = np.concatenate([f(S[:, o:o + n]) for f, o, n in zip(blocks, offsets, dims, strict=True)],
                              axis=1)
    np.testing.assert_allclose(stacked(S), expected, rtol=1e-14, atol=1e-15)
    assert not stacked.is_zero
    assert StackedNonlinearity([Nonlinearity(), Nonlinearity()], [0, 3], 5).is_zero
    np.testing.assert_array_equal(StackedNonlinearity([Nonlinearity()], [0], 2)(S[:, :2]), 0.0)


def test_dict_round_trip_and_bare_kind():
    for f in (SINE, TANH_SHARED, LINEAR, Nonlinearity()):
        g = Nonlinearity.from_dict(f.to_dict(), "f")
        assert g.to_dict() == f.to_dict()
    assert Nonlinearity.from_dict("none", "f").kind == "none"
    assert Nonlinearity.from_dict(None, "f").kind == "none"


@pytest.mark.parametrize(("kwargs", "field"), [
    (dict(kind="cosine"), "kind"),
    (dict(kind="sine", amplitude=(1.0,), frequency=(1.0, 2.0), inputs=(0,), outputs=(1,)), "frequency"),
    (dict(kind="sine"), "amplitude"),
    (dict(kind="sine", amplitude=(1.0, 1.0), frequency=(1.0, 1.0), inputs=(0, 1), outputs=(2, 2)), "outputs"),
    (dict(kind="tanh", amplitude=(float("nan"),), frequency=(1.0,), inputs=(0,), outputs=(1,)), "amplitude"),
    (dict(kind="linear"), "matrix"),
    (dict(kind="linear", matrix=np.ones((2, 3))), "matrix"),
    (dict(kind="none", amplitude=(1.0,)), "kind"),
])
def test_invalid_nonlinearities(kwargs, field):
    with pytest.raises(ConfigError) as info:
        Nonlinearity(**kwargs)
    assert info.value.field == field


def test_from_dict_prefixes_the_field():
    with pytest.raises(ConfigError) as info:
        Nonlinearity.from_dict({"kind": "sine", "amplitude": [1.0], "frequency": [1.0], "inputs": [0],
                                "outputs": [0], "phase": [0.0]}, "followers[0].nonlinearity")
    assert info.value.field == "followers[0].nonlinearity.phase"
    with pytest.raises(ConfigError) as info:
        Nonlinearity.from_dict({"kind": "cosine"}, "leader.nonlinearity")
    assert info.value.field == "leader.nonlinearity.kind"
    with pytest.raises(ConfigError) as info:
        SINE.validate_dim(4, "followers[2].nonlinearity")
    assert info.value.field == "followers[2].nonlinearity.outputs"
