"""What the named contracts cost: a numba call with one structref against the same call with thirty positional
arrays (the issue's bound: the named form may not cost 5 % or more).

The low-level machinery this module once measured against its plain variant (the polynomial sine against libm's,
the generated lane loops, the MXCSR flush, the single-env scalar loops) was removed in issue 22: none made a user
workload 1.5x faster end to end (:mod:`benchmarks.removed`, ``docs/benchmarks.md``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["structref_call_contenders"]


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
