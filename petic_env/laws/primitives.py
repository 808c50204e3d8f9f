"""The few mathematical functions the laws are written with, for every engine.

A law of :mod:`petic_env.laws` is one Python function of arithmetic operators
and the functions below. Called from Python it works elementwise on NumPy
arrays (the reference engine) and on torch tensors (the torch engine): each
function dispatches on the type of its first argument. Referenced from numba
code (the fast engine) it is compiled through the overloads at the end of this
module, inlined, on scalars. So an engine never writes a formula again; it only
chooses loops and memory layout.

=============  ============================  ==================================
function       Python (numpy / torch)        numba (scalars)
=============  ============================  ==================================
``sin``        ``np.sin`` / ``torch.sin``    ``math.sin``
``tanh``       ``np.tanh`` / ``torch.tanh``  ``math.tanh``
``exp``        ``np.exp`` / ``torch.exp``    ``math.exp``
``log``        ``np.log`` / ``torch.log``    ``math.log``
``clip``       ``np.clip`` / ``torch.clamp`` ``min(max(x, lo), hi)``
``where``      ``np.where`` / ``torch.where``  ``a if c else b``
``isnan``      ``np.isnan`` / ``torch.isnan``  ``math.isnan``
``isinf``      ``np.isinf`` / ``torch.isinf``  ``math.isinf``
=============  ============================  ==================================

A branch-free polynomial sine (1.26x on the simulation kernel) was removed in issue 22: it made no
user's workload 1.5x faster (``docs/benchmarks.md``).
"""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np

__all__ = ["clip", "exp", "isinf", "isnan", "log", "namespace", "sin", "tanh", "where"]


def namespace(x: Any) -> Any:
    """``torch`` for a torch tensor, else ``numpy`` (torch is never imported here)."""
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(x, torch.Tensor):
        return torch
    return np


def sin(x: Any) -> Any:
    """:math:`\\sin x`."""
    return namespace(x).sin(x)


def tanh(x: Any) -> Any:
    """:math:`\\tanh x`."""
    return namespace(x).tanh(x)


def exp(x: Any) -> Any:
    """:math:`e^x`."""
    return namespace(x).exp(x)


def log(x: Any) -> Any:
    """:math:`\\ln x`."""
    return namespace(x).log(x)


def clip(x: Any, lo: float, hi: float) -> Any:
    """:math:`\\min(\\max(x, lo), hi)`."""
    xp = namespace(x)
    return xp.clamp(x, lo, hi) if xp is not np else np.clip(x, lo, hi)


def where(cond: Any, a: Any, b: Any) -> Any:
    """``a`` where ``cond`` holds, else ``b``."""
    return namespace(cond).where(cond, a, b)


def isnan(x: Any) -> Any:
    return namespace(x).isnan(x)


def isinf(x: Any) -> Any:
    return namespace(x).isinf(x)


try:  # numba is a core dependency; keep the laws importable without it
    from numba.extending import overload

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without numba
    HAVE_NUMBA = False

if HAVE_NUMBA:
    @overload(sin)
    def _sin_nb(x):  # noqa: ANN001, ANN202
        return lambda x: math.sin(x)

    @overload(tanh)
    def _tanh_nb(x):  # noqa: ANN001, ANN202
        return lambda x: math.tanh(x)

    @overload(exp)
    def _exp_nb(x):  # noqa: ANN001, ANN202
        return lambda x: math.exp(x)

    @overload(log)
    def _log_nb(x):  # noqa: ANN001, ANN202
        return lambda x: math.log(x)

    @overload(clip)
    def _clip_nb(x, lo, hi):  # noqa: ANN001, ANN202
        return lambda x, lo, hi: min(max(x, lo), hi)

    @overload(where)
    def _where_nb(cond, a, b):  # noqa: ANN001, ANN202
        return lambda cond, a, b: a if cond else b

    @overload(isnan)
    def _isnan_nb(x):  # noqa: ANN001, ANN202
        return lambda x: math.isnan(x)

    @overload(isinf)
    def _isinf_nb(x):  # noqa: ANN001, ANN202
        return lambda x: math.isinf(x)
