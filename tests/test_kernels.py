"""The compiled batched simulator (petic_env.kernels) against the reference closed loop (petic_env.simulate)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

import petic_env as pe
from petic_env.dynamics import StackedModel
from petic_env.errors import ConfigError, SimulationDiverged
from petic_env.kernels import HAVE_NUMBA, simulate_batched, standard_normal, vsin
from petic_env.scenarios.generated import generated_scenario

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")

SC = pe.load_scenario("uav_ugv")
BENCH = SC.controller("petic").replace(gains=[-0.2] * 4, name="bench")


def _compare(ref, fast, rtol=1e-10):
    np.testing.assert_allclose(fast.mean_square, ref.mean_square, rtol=rtol, atol=0)
    # the reference's two-pass std of identical paths at t = 0 is round-off (~1e-14), the kernel's is 0
    np.testing.assert_allclose(fast.mean_square_se, ref.mean_square_se, rtol=1e-8,
                               atol=1e-12 * float(np.nanmax(ref.mean_square)))
    np.testing.assert_array_equal(fast.live_paths, ref.live_paths)
    np.testing.assert_array_equal(fast.fired, ref.fired)
    np.testing.assert_array_equal(fast.agent_updates, ref.agent_updates)
    np.testing.assert_array_equal(fast.diverged, ref.diverged)
    np.testing.assert_array_equal(np.isnan(fast.diverged_time), np.isnan(ref.diverged_time))
    np.testing.assert_allclose(fast.times, ref.times)


@pytest.mark.parametrize("shape", [(1,), (7, 3), (40, 1000, 2)])
def test_compiled_normals_equal_numpy_generator(shape):
    """numba's Generator draws NumPy's numbers from the same state, and advances the Python object alike."""
    a, b = np.random.default_rng(11), np.random.default_rng(11)
    z = standard_normal(a, shape)
    np.testing.assert_array_equal(z, b.standard_normal(shape))
    assert a.standard_normal() == b.standard_normal()


def test_vectorised_sine_matches_numpy():
    x = np.concatenate([np.linspace(-60, 60, 200_001), [1e5, -1e5, 3e5, 1e9, 0.0, -0.0]])
    np.testing.assert_allclose(vsin(x), np.sin(x), rtol=0, atol=4.5e-16)


def test_sine_shortcut_for_tiny_arguments_is_the_polynomial_value():
    """Below ``_SIN_TINY`` the sine returns ``x + 0.0`` without evaluating the polynomial; the oracle is the
    same polynomial evaluated on ``x`` (fdlibm's kernels, written out here), bitwise and with the sign of zero,
    over log-uniform magnitudes from 5e-324 to the threshold, both signs, and the edge values."""
    from numba import njit

    from petic_env import kernels as k

    @njit
    def poly(x):  # the polynomial path of _sin_poly, without the shortcut
        n = math.floor(x * k._INVPIO2 + 0.5)
        r = ((x - n * k._PIO2_1) - n * k._PIO2_2) - n * k._PIO2_3
        z = r * r
        s = r + (z * r) * (k._S1 + z * (k._S2 + z * (k._S3 + z * (k._S4 + z * (k._S5 + z * k._S6)))))
        co = 1.0 - 0.5 * z + z * z * (k._C1 + z * (k._C2 + z * (k._C3 + z * (k._C4 + z * (k._C5 + z * k._C6)))))
        q = int(n) & 3
        v = co if (q & 1) else s
        return -v if (q & 2) else v

    rng = np.random.default_rng(3)
    mag = 10.0 ** rng.uniform(-324, np.log10(k._SIN_TINY), 200_000)
    edge = [0.0, 5e-324, np.finfo(float).tiny, k._SIN_TINY, np.nextafter(k._SIN_TINY, 0), 2e-8, 1e-7, 0.5]
    x = np.concatenate([mag, -mag, edge, -np.array(edge)])
    got, want = vsin(x), np.array([poly(v) for v in x])
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(np.signbit(got), np.signbit(want))


@pytest.mark.parametrize("controller,trigger", [(BENCH, "periodic"), (BENCH, "petm"), ("petic-delay", "petm"),
                                                ("petic-delay", "periodic"), (BENCH, "none")])
@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_equals_reference_simulate(controller, trigger, backend):
    kw = dict(trigger=trigger, paths=13, seed=5, horizon=0.4)
    ref = pe.simulate(SC, controller, **kw)
    _compare(ref, simulate_batched(SC, controller, backend=backend, chunk=4, **kw))


def test_equals_reference_record_every_milstein_physical_independent():
    sc = SC.replace(noise="independent")
    kw = dict(trigger="petm", paths=9, seed=2, horizon=0.35, record_every=4, scheme="milstein", model="physical")
    _compare(pe.simulate(sc, "petic-delay", **kw), simulate_batched(sc, "petic-delay", **kw))


def test_divergence_matches_reference():
    kw = dict(trigger="periodic", paths=6, seed=0, horizon=0.6)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SimulationDiverged)
        ref = pe.simulate(SC, "petic", **kw)
        fast = simulate_batched(SC, "petic", **kw)
    assert ref.diverged.all()
    np.testing.assert_array_equal(fast.diverged_time, ref.diverged_time)
    _compare(ref, fast)


def test_generated_scenario_matches_reference():
    sc = generated_scenario(8, "random", seed=3)
    kw = dict(trigger="periodic", paths=5, seed=1, horizon=0.2)
    _compare(pe.simulate(sc, "bench", **kw), simulate_batched(sc, "bench", **kw))


def test_float32_within_tolerance_of_float64():
    kw = dict(trigger="periodic", paths=64, seed=11, horizon=1.0, record_every=3)
    r64 = simulate_batched(SC, BENCH, **kw)
    r32 = simulate_batched(SC, BENCH, dtype="float32", **kw)   # same (float64-drawn) noise, rounded
    np.testing.assert_allclose(r32.mean_square, r64.mean_square, rtol=2e-5)
    scale = np.abs(r64.final_state).max()
    assert np.abs(r32.final_state - r64.final_state).max() <= 1e-4 * scale
    fast = simulate_batched(SC, BENCH, dtype="float32", noise="fast", **kw)  # its own stream: statistically equal
    assert np.isfinite(fast.mean_square).all()


def test_float32_flushes_subnormals_over_the_full_horizon():
    """With fixed-period impulses the float32 paths decay below 1.2e-38 within T = 5 s; without the flush to
    zero (petic_env.fpenv) about 30 % of the final state entries are left subnormal (each operation on them
    a ~20x slower microcode assist); with it they are 0. The E|y|^2 record (float64 sums) is unaffected:
    it stays within float32 tolerance of the float64 path."""
    kw = dict(trigger="periodic", paths=64, seed=11, horizon=5.0, record_every=3)
    r32 = simulate_batched(SC, BENCH, dtype="float32", **kw)
    a = np.abs(r32.final_state)
    tiny = np.finfo(np.float32).tiny
    assert np.count_nonzero(a == 0) > 0
    assert np.count_nonzero((a > 0) & (a < tiny)) == 0
    r64 = simulate_batched(SC, BENCH, **kw)
    assert np.count_nonzero(np.abs(r64.final_state) < tiny) > 0  # float64 resolves them (gradual underflow)
    # E|y|^2 after k steps: within 2 k (16 u) relative (twice the state's relative error of at most 16
    # roundings per SDE step, 12 on a component's longest chain plus slack; u = 2^-24)
    k = np.rint(r64.times / SC.dt)
    bound = 2 * k * 16 * (np.finfo(np.float32).eps / 2)
    assert np.all(np.abs(r32.mean_square - r64.mean_square) <= bound * r64.mean_square)
    assert 0 < np.float32(1e-30) * np.float32(1e-10) < tiny  # this thread keeps gradual underflow


def test_errors_and_virtual_fast_paths_are_exact():
    S = np.random.default_rng(0).standard_normal((7, 26))
    for level in ("analysis", "physical"):
        m = StackedModel.build(SC, level)
        np.testing.assert_array_equal(m.errors(S), S @ m.E.T - m.c)
        np.testing.assert_array_equal(m.virtual(S), m.space.to_virtual(S @ m.E.T - m.c))


def test_bad_arguments():
    with pytest.raises(ConfigError):
        simulate_batched(SC, BENCH, backend="cuda")
    with pytest.raises(ConfigError):
        simulate_batched(SC, BENCH, device="cpu")
    with pytest.raises(ConfigError):
        simulate_batched(SC, BENCH, dtype="float16")
    with pytest.raises(ConfigError):
        simulate_batched(SC, BENCH, paths=0)
