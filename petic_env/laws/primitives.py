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
``sin``        ``np.sin`` / ``torch.sin``    :func:`sin_fast` within
                                             ``|x| <= SIN_FAST_MAX``, else ``math.sin``
``tanh``       ``np.tanh`` / ``torch.tanh``  ``math.tanh``
``exp``        ``np.exp`` / ``torch.exp``    ``math.exp``
``log``        ``np.log`` / ``torch.log``    ``math.log``
``clip``       ``np.clip`` / ``torch.clamp`` ``min(max(x, lo), hi)``
``where``      ``np.where`` / ``torch.where``  ``a if c else b``
``isnan``      ``np.isnan`` / ``torch.isnan``  ``math.isnan``
``isinf``      ``np.isinf`` / ``torch.isinf``  ``math.isinf``
=============  ============================  ==================================

:func:`sin_fast` is the fast engine's sine: Cody-Waite reduction by
:math:`\\pi/2` and fdlibm's polynomial kernels, branch-free, so a loop of it
vectorises (``math.sin`` is a libm call that does not); < 2 ulp for
``|x| <= SIN_FAST_MAX``. Its speed-up is a row of ``docs/benchmarks.md``.
"""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np

__all__ = ["SIN_FAST_MAX", "clip", "exp", "isinf", "isnan", "log", "namespace", "sin", "sin_fast", "tanh", "where"]

SIN_FAST_MAX = 1e5  # beyond this |x|, math.sin (full range reduction)
_SIN_TINY = 1e-8    # below this |x|, the polynomial's value is x + 0.0 (first exception 2.1e-8)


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


# ---------------------------------------------------------------------- the fast engine's sine
_S1, _S2, _S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
_S4, _S5, _S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
_C1, _C2, _C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
_C4, _C5, _C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11
_PIO2_1, _PIO2_2, _PIO2_3 = 1.57079632673412561417e+00, 6.07710050630396597660e-11, 2.02226624871116645580e-21
_INVPIO2 = 6.36619772367581382433e-01


def sin_fast(x: float) -> float:
    """:math:`\\sin x` for ``|x| <= SIN_FAST_MAX``: Cody-Waite reduction by pi/2 and fdlibm's kernels, branch-free.

    Below ``_SIN_TINY`` the polynomial rounds to ``x`` itself (``x + 0.0``: -0 gives +0 as the polynomial
    does; tested up to 2.1e-8), so it runs on 0 there instead: for tiny ``x`` its powers would be
    subnormal numbers, each of which costs a microcode assist (the result is the same either way).
    Plain Python on floats; compiled and inlined where numba code calls it.
    """
    tiny = abs(x) < _SIN_TINY
    xr = x
    x = 0.0 if tiny else x
    n = math.floor(x * _INVPIO2 + 0.5)
    r = ((x - n * _PIO2_1) - n * _PIO2_2) - n * _PIO2_3
    z = r * r
    s = r + (z * r) * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
    co = 1.0 - 0.5 * z + z * z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6)))))
    k = int(n) & 3
    v = co if (k & 1) else s
    v = -v if (k & 2) else v
    return xr + 0.0 if tiny else v


try:  # numba is a core dependency; keep the laws importable without it
    from numba.extending import overload, register_jitable

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without numba
    HAVE_NUMBA = False

if HAVE_NUMBA:
    sin_fast = register_jitable(sin_fast)  # still the plain function when called from Python

    @overload(sin)
    def _sin_nb(x):  # noqa: ANN001, ANN202
        def impl(x):  # noqa: ANN001, ANN202
            return sin_fast(x) if abs(x) <= SIN_FAST_MAX else math.sin(x)
        return impl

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
