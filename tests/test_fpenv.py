"""Tests of petic_env.fpenv: flushing subnormals inside compiled kernels, and leaving the thread as it was."""

from __future__ import annotations

import numpy as np
import pytest

from petic_env.envs import PeticVectorEnv
from petic_env.fpenv import FTZ_DAZ, HAVE_FTZ, get_csr, read_csr, set_csr, write_csr
from petic_env.kernels import HAVE_NUMBA, njit, prange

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


@njit(parallel=True, cache=False)
def _worker_csrs(n):
    out = np.empty(n, np.uint32)
    for i in prange(n):
        out[i] = get_csr()
    return out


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
    the flush the decaying components stick in the subnormal range for the rest of the episode (measured:
    each such step then costs 4-5x a normal one, docs/environments.md). With it they reach 0."""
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


def test_worker_threads_are_restored_after_a_parallel_float32_step():
    """From 256 envs the chunks run on numba's worker threads; each chunk saves and restores the register
    of the thread it runs on, so no worker keeps FTZ/DAZ after the step."""
    before = _worker_csrs(64)
    v = PeticVectorEnv(num_envs=300, view="agent_trigger", precision="float32")
    v.reset(seed=0)
    for _ in range(3):
        v.step(np.ones((300, v.core.N), dtype=np.int8))
    after = _worker_csrs(64)
    assert np.all(after & FTZ_DAZ == 0)
    np.testing.assert_array_equal(after & FTZ_DAZ, before & FTZ_DAZ)


def test_a_kernel_error_does_not_leave_the_flush_on():
    """If the kernel raises after setting FTZ/DAZ (only an allocation can), the env restores the calling
    thread's register before the error propagates."""
    v = PeticVectorEnv(num_envs=3, view="agent_trigger", precision="float32")
    v.reset(seed=0)
    before = read_csr()

    def failing_kernel(*args):
        write_csr(before | FTZ_DAZ)
        raise MemoryError("simulated")

    v.core.kernel._run = failing_kernel
    with pytest.raises(MemoryError):
        v.step(np.ones((3, v.core.N), dtype=np.int8))
    assert read_csr() == before
