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


@pytest.mark.parametrize("B", [12, 300])  # the serial and the parallel driver
def test_float64_flush_changes_only_subnormal_values(B):
    """``flush_subnormals=True`` in float64: with every agent firing every period the IEEE episode has
    subnormal state entries in steps ~300-310 (the test fails if it does not reach them); the flushed one
    has none, and every float64 output agrees with the IEEE one to an absolute 1e-300 (the float32
    observations to TINY32: their subnormals are flushed in the conversion). Bound: a flush changes a
    value by less than TINY64 = 2.2e-308; an entry of normal size plus such a change rounds to itself, and
    what is left is carried by ~10 steps of dynamics with gains O(1) (well under 1e-300 / TINY64 = 4.5e7)."""
    tiny64 = np.finfo(np.float64).tiny
    envs = [PeticVectorEnv(num_envs=B, view="agent_trigger", flush_subnormals=f) for f in (False, True)]
    for v in envs:
        v.reset(seed=0)
    act = np.ones((B, envs[0].core.N), dtype=np.int8)
    n_sub = [0, 0]
    for _ in range(320):
        outs = [v.step(act) for v in envs]
        for k, v in enumerate(envs):
            S = np.abs(v.core.loop.S)
            n_sub[k] += int(((S > 0) & (S < tiny64)).sum())
        (o0, r0, _, t0, i0), (o1, r1, _, t1, i1) = outs
        # the float32 observations: an entry below TINY32 (a float32 subnormal) becomes 0 in the conversion
        np.testing.assert_allclose(o1, o0, rtol=0, atol=TINY32)
        assert not np.any((np.abs(o1) > 0) & (np.abs(o1) < TINY32))
        np.testing.assert_allclose(r1, r0, rtol=0, atol=1e-300)
        np.testing.assert_allclose(i1["W"], i0["W"], rtol=0, atol=1e-300)
        np.testing.assert_array_equal(t0, t1)
        np.testing.assert_array_equal(i0["fired"], i1["fired"])
    assert n_sub[0] > 0 and n_sub[1] == 0, n_sub
    assert 0 < 1e-310 * 0.5 < tiny64  # the main thread is unchanged (gradual underflow in numpy)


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
