"""What each piece of low-level machinery pays (``docs/architecture.md``: kept only where a row shows >= 1.2x).

* the fast engine's polynomial sine (:func:`petic_env.laws.primitives.sin_fast`, vectorised) against the same
  kernel with libm's ``math.sin`` in its nonlinearity rows (a variant compiled here, not shipped);
* the named contracts: a numba call with one structref against the same call with thirty positional arrays
  (the issue's bound: the named form may not cost 5 % or more);
* the generated lane loops and the MXCSR flush are contenders of the vector-env comparison (``run.py``).
"""

from __future__ import annotations

import dataclasses
import math
import types
from collections.abc import Callable

import numpy as np

__all__ = ["libm_sine_kernel", "structref_call_contenders"]


def libm_sine_kernel() -> Callable:
    """:func:`petic_env.engines.fast._run_block` compiled with nonlinearity rows that call ``math.sin`` (libm,
    not vectorisable) instead of the branch-free polynomial: the same registry, every kind's ``fast`` dropped."""
    from numba import njit
    from numba.extending import register_jitable

    from petic_env.engines import fast, rows
    from petic_env.laws import nonlinearity as nl

    @register_jitable
    def libm_sin(v):  # noqa: ANN001, ANN202
        return math.sin(v)

    kinds = [dataclasses.replace(k, g=libm_sin if k.name == "sine" else k.g, fast=None, fast_max=math.inf)
             for k in nl.ELEMENTWISE]
    term_row = rows._no_row
    for code in range(len(kinds) - 1, -1, -1):
        term_row = rows._row_link(code, kinds[code], term_row)

    @njit(nogil=True)
    def nonlinear_rows_libm(Sl, F, ins, codes, amp, rate):  # noqa: ANN001, ANN202
        for t in range(ins.shape[0]):
            term_row(codes[t], Sl[ins[t]], F[t], amp[t], rate[t])

    src = fast._run_block.py_func
    glb = dict(src.__globals__)
    glb["nonlinear_rows"] = nonlinear_rows_libm
    fn = types.FunctionType(src.__code__, glb, "_run_block_libm_sine", src.__defaults__, src.__closure__)
    return njit(parallel=True, nogil=True)(fn)


def structref_call_contenders(n_arrays: int = 30, calls: int = 20_000) -> dict[str, Callable[[], float]]:
    """``calls`` numba calls that read two arrays: from one structref of ``n_arrays`` fields, or from
    ``n_arrays`` positional arguments (what the drivers took before the named contracts)."""
    from numba import njit

    from benchmarks._structref_probe import Probe, read_probe

    arrays = [np.ones(5) for _ in range(n_arrays)]
    probe = Probe(*arrays)
    names = ", ".join(f"a{i}" for i in range(n_arrays))
    ns: dict = {}
    exec(f"def positional({names}, x):\n    return a0[0] + a{n_arrays - 1}[0] + x[0]\n", ns)  # noqa: S102
    positional = njit(ns["positional"])
    x = np.ones(3)
    read_probe(probe, x)
    positional(*arrays, x)

    def named() -> float:
        for _ in range(calls):
            read_probe(probe, x)
        return calls

    def pos() -> float:
        for _ in range(calls):
            positional(*arrays, x)
        return calls

    return {"one structref of 30 fields (the drivers' form)": named,
            "30 positional arrays (the previous form)": pos}
