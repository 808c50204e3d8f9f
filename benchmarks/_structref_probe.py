"""A structref of 30 array fields for the call-overhead row of ``benchmarks/pays.py`` (a module of its own:
numba's structref types must be importable)."""

from __future__ import annotations

from numba import njit

from petic_env.engines import structs

FIELDS = tuple(f"a{i}" for i in range(30))


class ProbeType(structs._Unliteral):
    pass


class Probe(structs.structref.StructRefProxy):
    pass


structs.define(ProbeType, Probe, FIELDS)


@njit
def read_probe(p, x):  # noqa: ANN001, ANN201
    return p.a0[0] + p.a29[0] + x[0]
