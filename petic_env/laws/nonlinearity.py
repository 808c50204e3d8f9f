"""The nonlinearities :math:`f_{xi}` of eqs. (01)-(02): a registry, name -> formula and Lipschitz constant.

Assumption 3 of the paper asks :math:`f(0) = 0` and :math:`|f(x) - f(x')| \\le L_f|x - x'|`.
Two families:

* **elementwise** kinds: term ``k`` adds :math:`a_k\\, g(w_k x_{\\mathrm{in}_k})` to component
  ``out_k``; the kind is the scalar function :math:`g` (with :math:`g(0) = 0`) and the Lipschitz
  constant :math:`L_g` of :math:`g`, so term ``k`` has slope at most :math:`|a_k w_k| L_g`;
* **matrix** kinds (``linear``: :math:`f(x) = Mx`, :math:`L_f = \\|M\\|_2`), which the engines fold
  into the drift matrix, and ``none``.

The paper's example (section IV) is ``sine`` from positions to velocities,
:math:`\\bar f_i = [0, 0, 0, 0.5\\sin(0.3\\eta_x), 0.7\\sin(0.5\\eta_y), 0.5\\sin(0.9\\eta_z)]^T`.

Adding a kind is one :class:`ElementwiseKind` entry in :data:`ELEMENTWISE` (``docs/architecture.md``
shows the ``saturation`` entry as the worked example): every engine gets its formula from here, and
the all-engines test (``tests/test_engines.py``) picks it up.

For compiled code :func:`elementwise` (``code``, ``v``) evaluates :math:`g_{\\mathrm{code}}(v)`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from petic_env.laws.primitives import HAVE_NUMBA, clip, sin, tanh

__all__ = ["ELEMENTWISE", "KINDS", "MATRIX_KINDS", "ElementwiseKind", "elementwise", "kind_code", "term"]


def _saturate(v):  # noqa: ANN001, ANN202
    """:math:`\\mathrm{clip}(v, -1, 1)`: with :math:`w = 1/s`, the term is :math:`a\\,\\mathrm{clip}(x/s, -1, 1)`."""
    return clip(v, -1.0, 1.0)


def _sin(v):  # noqa: ANN001, ANN202
    return sin(v)


def _tanh(v):  # noqa: ANN001, ANN202
    return tanh(v)


@dataclass(frozen=True)
class ElementwiseKind:
    """One elementwise kind: :math:`f_{\\mathrm{out}_k} \\mathrel{+}= a_k\\, g(w_k x_{\\mathrm{in}_k})`.

    Attributes
    ----------
    name
        The ``kind`` of a scenario file.
    g
        :math:`g`, a law of :mod:`petic_env.laws.primitives` functions (elementwise on arrays and
        tensors, compiled on scalars).
    lipschitz_g
        :math:`L_g = \\sup |g'|`.
    rate_field
        The file field of :math:`w_k`: ``frequency`` (:math:`w`) or ``scale`` (:math:`s = 1/w`).
    """

    name: str
    g: Callable
    lipschitz_g: float
    rate_field: str = "frequency"

    def rate(self, value: float) -> float:
        """:math:`w` from the file value of :attr:`rate_field`."""
        return float(value) if self.rate_field == "frequency" else 1.0 / float(value)

    def file_value(self, w: float) -> float:
        """The file value of :attr:`rate_field` for :math:`w`."""
        return float(w) if self.rate_field == "frequency" else 1.0 / float(w)


#: The elementwise kinds, in the order of their compiled codes.
ELEMENTWISE: tuple[ElementwiseKind, ...] = (
    ElementwiseKind("sine", _sin, 1.0),
    ElementwiseKind("tanh", _tanh, 1.0),
    ElementwiseKind("saturation", _saturate, 1.0, rate_field="scale"),
)
MATRIX_KINDS = ("none", "linear")
KINDS = MATRIX_KINDS + tuple(k.name for k in ELEMENTWISE)
_BY_NAME = {k.name: k for k in ELEMENTWISE}


def kind_code(name: str) -> int:
    """The compiled code of an elementwise kind (its index in :data:`ELEMENTWISE`).

    Raises
    ------
    ConfigError
        For a name that is not an elementwise kind (a compiled engine cannot run it).
    """
    for c, k in enumerate(ELEMENTWISE):
        if k.name == name:
            return c
    from petic_env.errors import ConfigError

    raise ConfigError("nonlinearity.kind", f"no compiled elementwise kind {name!r}; registered: "
                                           f"{[k.name for k in ELEMENTWISE]}")


def elementwise_kind(name: str) -> ElementwiseKind:
    return _BY_NAME[name]


def term(name: str, x, a, w):  # noqa: ANN001, ANN201
    """:math:`a\\, g(w x)` of kind ``name`` (elementwise on arrays and tensors)."""
    return a * _BY_NAME[name].g(w * x)


# ---------------------------------------------------------------------- compiled dispatch
if HAVE_NUMBA:
    from numba.extending import register_jitable

    def _link(code: int, g: Callable, rest: Callable) -> Callable:
        gj = register_jitable(g)

        def dispatch(c, v):  # noqa: ANN001, ANN202
            if c == code:
                return gj(v)
            return rest(c, v)
        return register_jitable(dispatch)

    @register_jitable
    def _no_kind(c, v):  # noqa: ANN001, ANN202
        """No default: a code that is no elementwise kind gives NaN, which the divergence rule stops and
        reports (unreachable: :func:`kind_code` and the engines' plan check only let registered kinds in)."""
        return math.nan * v

    _dispatch = _no_kind
    for _code in range(len(ELEMENTWISE) - 1, -1, -1):
        _dispatch = _link(_code, ELEMENTWISE[_code].g, _dispatch)
    elementwise = _dispatch
    elementwise.__doc__ = ":math:`g_{\\mathrm{code}}(v)` (compiled dispatch over :data:`ELEMENTWISE`)."
else:  # pragma: no cover
    def elementwise(c, v):  # noqa: ANN001, ANN201
        return ELEMENTWISE[c].g(v)
