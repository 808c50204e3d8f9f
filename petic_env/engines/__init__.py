"""The engines of the closed loop: loops, batching and memory layout over the laws of :mod:`petic_env.laws`.

=====================  ========================================================
module                 contents
=====================  ========================================================
:mod:`.plan`           :class:`~.plan.KernelPlan`: the matrices every engine runs on
:mod:`.rows`           compiled row loops over ``(D, C)`` lanes (shared by both compiled drivers)
:mod:`.fast`           the compiled simulation driver (``simulate(engine="fast")``)
:mod:`.torch_engine`   the torch engine (``simulate(engine="torch")``)
:mod:`.noise`          the Wiener increments of :func:`~petic_env.simulate.simulate`
:mod:`.structs`        named contracts (numba structrefs) between Python and compiled code
=====================  ========================================================

The reference engine is :class:`petic_env.simulate.ClosedLoop`; the compiled env step is
:mod:`petic_env.envs.kernel`.

Compiled functions are cached on disk (numba ``cache=True``), so a machine compiles them once. numba
keys a cache on its own source file only, but these functions inline the laws from other files: the
locator installed here adds a hash of :mod:`petic_env.laws` and this package to the freshness stamp of
every petic-env function, so editing a law recompiles every engine that uses it
instead of loading stale machine code (``tests/test_engines.py``).

Loading a cached petic-env function skips numba's compiler set-up (:func:`_install_light_loads`): numba
refreshes its whole lowering and typing registries before every cache load (importing some 70 modules of
its own: unicode, typed containers, cffi, ...; about 0.3 s of a short ``petic simulate``, issue 22) although
a cached function is machine code that needs only numba's runtime (NRT). A compilation still refreshes
everything first (numba's compiler does), so a cache miss compiles exactly as before.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

__all__ = ["sources_hash"]

_ROOT = Path(__file__).resolve().parent.parent  # petic_env/
_HASH: str | None = None


def sources_hash() -> str:
    """Hash of the files whose code the compiled engines inline: ``laws/*.py`` and ``engines/*.py``."""
    global _HASH
    if _HASH is None:
        h = hashlib.sha1(usedforsecurity=False)
        files = sorted((_ROOT / "laws").glob("*.py")) + sorted((_ROOT / "engines").glob("*.py"))
        for path in files:
            h.update(path.name.encode())
            h.update(path.read_bytes())
        _HASH = h.hexdigest()[:16]
    return _HASH


def _install_locator() -> None:
    """Put :class:`_LawsAwareLocator` first in numba's cache locators (idempotent)."""
    try:
        from numba.core import caching
    except ImportError:  # pragma: no cover - numba is a core dependency
        return
    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl", None)
    base = getattr(caching, "_CacheLocator", None) or getattr(caching, "CacheLocator", None)
    if impl is None or base is None or not isinstance(getattr(impl, "_locator_classes", None), list):
        import warnings

        warnings.warn("petic_env: this numba's cache internals are unknown, so its on-disk cache cannot follow "
                      "edits of petic_env/laws; after editing a law, delete petic_env's __pycache__ folders",
                      RuntimeWarning, stacklevel=2)
        return
    if any(getattr(c, "_petic", False) for c in impl._locator_classes):
        return

    class _LawsAwareLocator(base):
        """numba's own locator for the function, with :func:`sources_hash` in its freshness stamp."""

        _petic = True

        def __init__(self, inner: object) -> None:
            self._inner = inner

        def ensure_cache_path(self) -> None:
            self._inner.ensure_cache_path()

        def get_cache_path(self) -> str:
            return self._inner.get_cache_path()

        def get_source_stamp(self) -> object:
            return (self._inner.get_source_stamp(), sources_hash())

        def get_disambiguator(self) -> str:
            return self._inner.get_disambiguator()

        @classmethod
        def from_function(cls, py_func: object, py_file: str) -> object:
            try:
                Path(py_file).resolve().relative_to(_ROOT)
            except (ValueError, OSError):
                return None  # not petic-env's: numba's own locators
            for other in impl._locator_classes:
                if other is cls:
                    continue
                inner = other.from_function(py_func, py_file)
                if inner is not None:
                    return cls(inner)
            return None

    impl._locator_classes.insert(0, _LawsAwareLocator)


def _install_light_loads() -> None:
    """Load petic-env's cached functions with numba's runtime only, not its compiler's registries (idempotent).

    numba's ``Cache.load_overload`` calls ``target_context.refresh()`` first: it imports and installs every
    lowering registry (strings, typed containers, cffi, random, datetime, ...) and refreshes the typing
    context, the set-up of a *compilation*. Rebuilding a cached function only unpickles its descriptors and
    links its object code, which needs the NRT symbols (``rtsys.initialize``) and nothing else; a cache miss
    falls through to numba's compiler, which refreshes both contexts itself. Only functions located by
    :func:`_install_locator`'s locator (petic-env's) take this path; any error falls back to numba's own load.
    """
    try:
        from numba.core import caching
        from numba.core.runtime import nrt
    except ImportError:  # pragma: no cover - numba is a core dependency
        return
    cache_cls = getattr(caching, "Cache", None)
    original = getattr(cache_cls, "load_overload", None)
    rtsys = getattr(nrt, "rtsys", None)
    if (original is None or getattr(original, "_petic", False) or rtsys is None
            or not hasattr(cache_cls, "_load_overload")):
        return

    def load_overload(self, sig, target_context):  # noqa: ANN001, ANN202
        if not getattr(getattr(getattr(self, "_impl", None), "locator", None), "_petic", False):
            return original(self, sig, target_context)
        try:
            rtsys.initialize(target_context)
            return self._load_overload(sig, target_context)
        except Exception:  # noqa: BLE001 - numba's own load (full refresh) decides
            return original(self, sig, target_context)

    load_overload._petic = True
    load_overload.__wrapped__ = original
    cache_cls.load_overload = load_overload


_install_locator()
_install_light_loads()
