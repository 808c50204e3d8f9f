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


@njit
def _new_probe(*args):  # noqa: ANN002, ANN202
    return Probe(*args)


structs.define(ProbeType, Probe, FIELDS, _new_probe)


@njit
def read_probe(p, x):  # noqa: ANN001, ANN201
    return p.a0[0] + p.a29[0] + x[0]
