"""Tests of petic_env.fpenv: flushing subnormals inside compiled kernels, leaving the thread as it was,
and the fallback of machines without x86 MXCSR."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from petic_env.engines.rows import HAVE_NUMBA, njit, prange
from petic_env.envs import PeticVectorEnv
from petic_env.fpenv import FTZ_DAZ, HAVE_FTZ, get_csr, read_csr, set_csr, write_csr

pytestmark = pytest.mark.skipif(not (HAVE_NUMBA and HAVE_FTZ), reason="needs numba on x86-64")

TINY32 = np.finfo(np.float32).tiny
TINY64 = np.finfo(np.float64).tiny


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
    x, y = 1e-300, 1e-10   # the product 1e-310 is subnormal in float64
    z, before, inside = _product(x, y, False)
    assert 0 < z < TINY64 and inside == before
    z, before, inside = _product(x, y, True)
    assert z == 0 and inside == before | FTZ_DAZ
    assert _product(x, y, False)[1] == before  # restored
    assert 0 < x * y < TINY64  # numpy on this thread still has gradual underflow


def _episodes(B: int, steps: int, **kw):
    envs = [PeticVectorEnv(num_envs=B, view="agent_trigger", flush_subnormals=f, **kw) for f in (False, True)]
    for v in envs:
        v.reset(seed=0)
    act = np.ones((B, envs[0].core.N), dtype=np.int8)
    for _ in range(steps):
        yield envs, [v.step(act) for v in envs]


@pytest.mark.parametrize("B", [1, 12, 300])  # the scalar, serial and parallel drivers
def test_float64_flush_changes_only_subnormal_values(B):
    """``flush_subnormals=True``: with every agent firing every period the IEEE episode has subnormal state
    entries in steps ~300-310 (the test fails if it does not reach them); the flushed one has none, and
    every float64 output agrees with the IEEE one to an absolute 1e-300 (the float32 observations to
    TINY32). Bound: a flush changes a value by less than TINY64 = 2.2e-308; an entry of normal size plus
    such a change rounds to itself, and what is left is carried by ~10 steps of dynamics with gains O(1)
    (well under 1e-300 / TINY64 = 4.5e7)."""
    n_sub = [0, 0]
    for envs, outs in _episodes(B, 320):
        for k, v in enumerate(envs):
            S = np.abs(v.core.loop.S)
            n_sub[k] += int(((S > 0) & (S < TINY64)).sum())
        (o0, r0, _, t0, i0), (o1, r1, _, t1, i1) = outs
        np.testing.assert_allclose(o1, o0, rtol=0, atol=TINY32)
        assert not np.any((np.abs(o1) > 0) & (np.abs(o1) < TINY32))
        np.testing.assert_allclose(r1, r0, rtol=0, atol=1e-300)
        np.testing.assert_allclose(i1["W"], i0["W"], rtol=0, atol=1e-300)
        np.testing.assert_array_equal(t0, t1)
        np.testing.assert_array_equal(i0["fired"], i1["fired"])
    assert n_sub[0] > 0 and n_sub[1] == 0, n_sub
    assert 0 < 1e-310 * 0.5 < TINY64  # the main thread is unchanged (gradual underflow in numpy)


def test_without_mxcsr_the_flush_is_off_and_results_are_ieee(monkeypatch):
    """The fallback of a machine without MXCSR, forced: ``flush_subnormals=True`` then changes nothing
    (bitwise the IEEE episode, subnormals included)."""
    import petic_env.envs.kernel as kernel

    monkeypatch.setattr(kernel, "HAVE_FTZ", False)
    n_sub = 0
    for envs, outs in _episodes(12, 320):
        assert not envs[1].core.kernel._flush
        (o0, r0, _, _, i0), (o1, r1, _, _, i1) = outs
        np.testing.assert_array_equal(o1, o0)
        np.testing.assert_array_equal(r1, r0)
        np.testing.assert_array_equal(i1["W"], i0["W"])
        S = np.abs(envs[1].core.loop.S)
        n_sub += int(((S > 0) & (S < TINY64)).sum())
    assert n_sub > 0  # the fallback keeps gradual underflow


def test_the_no_op_intrinsics_of_other_machines_compile_and_do_nothing(tmp_path):
    """``PETIC_ENV_NO_FTZ=1`` selects the no-op ``get_csr``/``set_csr`` of other architectures: a compiled
    flush then leaves subnormal products alone (run in a fresh interpreter, no cache)."""
    code = textwrap.dedent("""
        import numpy as np
        from numba import njit
        from petic_env.fpenv import HAVE_FTZ, flush_begin, flush_end, read_csr
        assert not HAVE_FTZ
        @njit(cache=False)
        def f(x, y):
            csr = flush_begin(True)
            z = x * y
            flush_end(True, csr)
            return z
        z = f(1e-300, 1e-10)
        assert 0 < z < np.finfo(float).tiny, z
        assert read_csr() == 0
        print("ok")
    """)
    env = {**os.environ, "PETIC_ENV_NO_FTZ": "1", "NUMBA_CACHE_DIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_worker_threads_are_restored_after_a_parallel_flushed_step():
    """From 256 envs the chunks run on numba's worker threads; each chunk saves and restores the register
    of the thread it runs on, so no worker keeps FTZ/DAZ after the step."""
    before = _worker_csrs(64)
    v = PeticVectorEnv(num_envs=300, view="agent_trigger", flush_subnormals=True)
    v.reset(seed=0)
    for _ in range(3):
        v.step(np.ones((300, v.core.N), dtype=np.int8))
    after = _worker_csrs(64)
    assert np.all(after & FTZ_DAZ == 0)
    np.testing.assert_array_equal(after & FTZ_DAZ, before & FTZ_DAZ)


def test_a_kernel_error_does_not_leave_the_flush_on():
    """If the kernel raises after setting FTZ/DAZ (only an allocation can), the env restores the calling
    thread's register before the error propagates."""
    v = PeticVectorEnv(num_envs=3, view="agent_trigger", flush_subnormals=True)
    v.reset(seed=0)
    before = read_csr()

    def failing_kernel(*args):
        write_csr(before | FTZ_DAZ)
        raise MemoryError("simulated")

    v.core.kernel._run = failing_kernel
    with pytest.raises(MemoryError):
        v.step(np.ones((3, v.core.N), dtype=np.int8))
    assert read_csr() == before
