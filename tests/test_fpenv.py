"""Tests of petic_env.fpenv: flushing subnormals inside compiled kernels, and leaving the thread as it was."""

from __future__ import annotations

import numpy as np
import pytest

from petic_env.envs import PeticVectorEnv
from petic_env.fpenv import FTZ_DAZ, HAVE_FTZ, get_csr, set_csr
from petic_env.kernels import HAVE_NUMBA, njit

pytestmark = pytest.mark.skipif(not (HAVE_NUMBA and HAVE_FTZ), reason="needs numba on x86-64")

TINY32 = np.finfo(np.float32).tiny


@njit(cache=False)
def _product(x, y, flush):
    csr = get_csr()
    if flush:
        set_csr(csr | FTZ_DAZ)
    z = x * y
    after = get_csr()
    set_csr(csr)
    return z, csr, after


def test_flush_to_zero_inside_and_restored_after():
    x, y = np.float32(1e-30), np.float32(1e-10)   # the product 1e-40 is subnormal in float32
    z, before, inside = _product(x, y, False)
    assert 0 < z < TINY32 and inside == before
    z, before, inside = _product(x, y, True)
    assert z == 0 and inside == before | FTZ_DAZ
    assert _product(x, y, False)[1] == before  # restored
    assert 0 < x * y < TINY32  # numpy on this thread still has gradual underflow


def test_float32_env_leaves_no_subnormal_state_and_the_thread_unchanged():
    """Every agent firing every period drives the float32 state below 1.2e-38 within ~50 periods; without
    the flush the decaying components stick in the subnormal range for the rest of the episode (each such
    step then costs 4-5x a normal one). With it they reach 0. float64 keeps IEEE gradual underflow."""
    for B in (1, 12, 300):  # the three drivers
        v = PeticVectorEnv(num_envs=B, view="agent_trigger", precision="float32")
        v.reset(seed=0)
        act = np.ones((B, v.core.N), dtype=np.int8)
        n_sub = 0
        for _ in range(120):
            v.step(act)
            S = np.abs(v.core.loop.S)
            n_sub += int(((S > 0) & (S < TINY32)).sum())
        assert n_sub == 0, B
        assert np.count_nonzero(v.core.loop.S == 0) > 0  # the flushed components did reach 0
        assert 0 < np.float32(1e-30) * np.float32(1e-10) < TINY32  # the main thread is unchanged
