"""The floating-point environment of compiled kernels: flushing subnormal numbers to zero.

With every agent updating every period, the PETIC closed loop decays into the
float64 subnormal range (below :math:`2.2 \\times 10^{-308}`; the squares of its
components earlier, below :math:`1.5 \\times 10^{-154}`). On x86 every operation
with a subnormal operand or result takes a microcode assist (about 20x slower
here), and such a step of a batch costs about 5x a normal one
(``docs/environments.md``); ``EnvConfig(flush_subnormals=True)`` opts in to
flushing them. Setting the MXCSR bits FTZ (flush results to
zero) and DAZ (treat subnormal inputs as zero) for the duration of a kernel
removes that; the kernel saves and restores the register, so nothing else
running on the thread is affected. If a kernel raises (in these kernels only
an allocation can), the caller restores the calling thread's register from
Python (:func:`read_csr` before, :func:`write_csr` after); a numba worker
thread that was running a chunk when the error happened may keep FTZ/DAZ
set until its next flushed chunk restores it.

The flush is kept because it pays: a row of ``docs/benchmarks.md`` measures the
vector env with and without it.

:func:`get_csr` and :func:`set_csr` are numba intrinsics for ``stmxcsr`` and
``ldmxcsr``; on other architectures (and without numba) they do nothing and
:data:`HAVE_FTZ` is ``False``.
"""

from __future__ import annotations

import os
import platform
from typing import Any

import numpy as np

__all__ = ["FTZ_DAZ", "HAVE_FTZ", "flush_begin", "flush_end", "get_csr", "read_csr", "set_csr", "write_csr"]

FTZ_DAZ = np.uint32(0x8040)  # MXCSR bit 15 (flush to zero) | bit 6 (denormals are zero)

try:
    from llvmlite import ir
    from numba import njit, types
    from numba.core import cgutils
    from numba.extending import intrinsic
except ImportError:  # pragma: no cover - numba is a core dependency
    intrinsic = None

# PETIC_ENV_NO_FTZ=1 forces the fallback of machines without x86 MXCSR (no-op intrinsics; tested)
HAVE_FTZ = (intrinsic is not None and platform.machine().lower() in ("x86_64", "amd64")
            and not os.environ.get("PETIC_ENV_NO_FTZ"))

if HAVE_FTZ:
    def _csr_call(builder: Any, name: str, ptr: Any) -> None:
        i8p = ir.IntType(8).as_pointer()
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [i8p]), name)
        builder.call(fn, [builder.bitcast(ptr, i8p)])

    @intrinsic
    def get_csr(typingctx: Any) -> Any:
        """The thread's MXCSR register (``stmxcsr``)."""
        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            ptr = cgutils.alloca_once(builder, ir.IntType(32))
            _csr_call(builder, "llvm.x86.sse.stmxcsr", ptr)
            return builder.load(ptr)
        return types.uint32(), codegen

    @intrinsic
    def set_csr(typingctx: Any, value: Any) -> Any:
        """Load ``value`` into the thread's MXCSR register (``ldmxcsr``)."""
        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            ptr = cgutils.alloca_once(builder, ir.IntType(32))
            builder.store(args[0], ptr)
            _csr_call(builder, "llvm.x86.sse.ldmxcsr", ptr)
            return context.get_dummy_value()
        return types.none(types.uint32), codegen
elif intrinsic is not None:  # numba on another architecture: no-ops
    @njit(cache=True, inline="always")
    def get_csr() -> np.uint32:
        return np.uint32(0)

    @njit(cache=True, inline="always")
    def set_csr(value: np.uint32) -> None:
        return None
else:  # pragma: no cover
    def get_csr() -> np.uint32:
        return np.uint32(0)

    def set_csr(value: np.uint32) -> None:
        return None


if intrinsic is not None:
    @njit(cache=True, inline="always")
    def flush_begin(on: bool) -> np.uint32:
        """The thread's MXCSR, after setting FTZ/DAZ when ``on`` (pair with :func:`flush_end`)."""
        csr = get_csr()
        if on:
            set_csr(csr | FTZ_DAZ)
        return csr

    @njit(cache=True, inline="always")
    def flush_end(on: bool, csr: np.uint32) -> None:
        """Restore the MXCSR that :func:`flush_begin` returned (when it changed it)."""
        if on:
            set_csr(csr)

    @njit(cache=True)
    def read_csr() -> np.uint32:
        """The calling thread's MXCSR (0 where there is none), callable from Python."""
        return get_csr()

    @njit(cache=True)
    def write_csr(value: np.uint32) -> None:
        """Load ``value`` into the calling thread's MXCSR (no-op where there is none), callable from Python."""
        set_csr(np.uint32(value))
else:  # pragma: no cover
    read_csr, write_csr = get_csr, set_csr

    def flush_begin(on: bool) -> np.uint32:
        return np.uint32(0)

    def flush_end(on: bool, csr: np.uint32) -> None:
        return None
