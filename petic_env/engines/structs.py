"""Named contracts between Python and compiled code: numba structrefs with their fields listed once.

A compiled driver receives its constants and state as one structref each (fields read by name,
``plan.dt``, ``st.S``), not as positional tuples or arrays at magic offsets. Calling a numba function
with one structref costs about 0.7 us against 2-3 us for thirty positional arrays (measured in one
process; ``docs/benchmarks.md``). :func:`build` checks that the fields given are exactly those
declared, so a misspelt or missing field is an error, not a silent default.

Each structref gets a constructor compiled with ``cache=True`` (``constructor`` of :func:`define`): the
proxy class's own constructor is compiled anew in every process (about a second for the simulator's
two structrefs), which a short ``petic simulate`` would spend on every run.
"""

from __future__ import annotations

from typing import Any

__all__ = ["HAVE_STRUCTREF", "build", "define"]

try:
    from numba.core import types
    from numba.experimental import structref

    HAVE_STRUCTREF = True
except ImportError:  # pragma: no cover - numba is a core dependency
    HAVE_STRUCTREF = False


def define(type_cls: Any, proxy_cls: Any, fields: tuple[str, ...], constructor: Any) -> None:
    """Register ``type_cls`` (a ``types.StructRef`` subclass) and bind ``proxy_cls`` to ``fields``.

    ``constructor`` is a module-level ``@njit(cache=True) def new(*args): return proxy_cls(*args)``
    (cached across processes, unlike the proxy's own); :func:`build` calls it.
    """
    structref.register(type_cls)
    structref.define_proxy(proxy_cls, type_cls, list(fields))
    proxy_cls.FIELDS = fields
    proxy_cls.CONSTRUCTOR = constructor


def build(proxy_cls: Any, values: dict[str, Any]) -> Any:
    """``proxy_cls(**values)`` with the declared fields exactly (``TypeError`` naming any other or missing).

    Arrays are shared, not copied: what compiled code writes into a field's array is in the caller's array
    (Python code reads the arrays it passed in; the proxy has no Python attributes).
    """
    fields = proxy_cls.FIELDS
    unknown = sorted(set(values) - set(fields))
    missing = [f for f in fields if f not in values]
    if unknown or missing:
        raise TypeError(f"{proxy_cls.__name__}: unexpected fields {unknown}, missing {missing}")
    return proxy_cls.CONSTRUCTOR(*(values[f] for f in fields))


if HAVE_STRUCTREF:
    class _Unliteral(types.StructRef):
        """Fields typed by value (a literal int or bool field would give one compiled version per value)."""

        def preprocess_fields(self, fields: Any) -> Any:
            return tuple((name, types.unliteral(t)) for name, t in fields)
