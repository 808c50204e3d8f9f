"""The torch backend of the batched simulator, on CPU, against the numpy/numba paths."""

from __future__ import annotations

import numpy as np
import pytest

import petic_env as pe
from petic_env.kernels import simulate_batched

torch = pytest.importorskip("torch")

SC = pe.load_scenario("uav_ugv")
BENCH = SC.controller("petic").replace(gains=[-0.2] * 4, name="bench")


@pytest.mark.parametrize("controller,trigger", [(BENCH, "periodic"), ("petic", "petm"), ("petic-delay", "petm")])
def test_torch_cpu_equals_numpy(controller, trigger):
    kw = dict(trigger=trigger, paths=11, seed=4, horizon=0.3)
    ref = simulate_batched(SC, controller, backend="numpy", warn=False, **kw)
    t = simulate_batched(SC, controller, backend="torch", device="cpu", warn=False, **kw)
    np.testing.assert_allclose(t.mean_square, ref.mean_square, rtol=1e-10)
    np.testing.assert_array_equal(t.fired, ref.fired)
    np.testing.assert_array_equal(t.diverged, ref.diverged)
    np.testing.assert_allclose(t.final_state, ref.final_state, rtol=1e-10, atol=1e-12)


def test_torch_equals_reference_simulate_and_fast_noise_runs():
    kw = dict(trigger="periodic", paths=6, seed=9, horizon=0.2)
    ref = pe.simulate(SC, BENCH, **kw)
    t = simulate_batched(SC, BENCH, backend="torch", device="cpu", **kw)
    np.testing.assert_allclose(t.mean_square, ref.mean_square, rtol=1e-10)
    f = simulate_batched(SC, BENCH, backend="torch", device="cpu", noise="fast", dtype="float32", **kw)
    assert f.final_state.shape == (6, 26) and np.isfinite(f.mean_square).all()
