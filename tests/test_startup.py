"""Start-up of ``petic simulate`` (issue 22): a command imports only what it runs and loads only the compiled
kernels it calls. Structural checks on ``sys.modules`` of a fresh interpreter, no timings (those are
``benchmarks/process.py``'s, ``docs/benchmarks.md``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: What ``petic simulate`` never needs: the RL environments and the heavy libraries of other commands (training,
#: figures, synthesis, scale-out), ``tqdm.auto``'s asyncio (the console progress bar is ``tqdm.std``'s), and SciPy's
#: sub-packages (~0.25 s; the theory warnings and the stacked matrices use numpy, :mod:`petic_env.blocks`; numba
#: itself imports only the top-level ``scipy``).
NOT_FOR_SIMULATE = ("petic_env.envs", "petic_env.plotting", "petic_env.synthesis", "petic_env.distributed",
                    "gymnasium", "pettingzoo", "torch", "matplotlib", "cvxpy", "scipy.optimize", "scipy.linalg",
                    "scipy.sparse", "scipy.spatial", "scipy.special", "scipy.stats", "ray",
                    "benchmarks", "train", "tqdm.auto", "tqdm.asyncio", "asyncio")

#: numba's lowering and typing registries, imported by its compiler's set-up (``BaseContext.refresh``): loading
#: petic-env's cached kernels needs none of them (:func:`petic_env.engines._install_light_loads`).
COMPILER_ONLY = ("numba.typed.typedlist", "numba.typed.typeddict", "numba.np.arraymath", "numba.np.linalg",
                 "numba.np.polynomial", "numba.misc.cffiimpl", "numba.cpython.setobj", "cffi", "pycparser")

_RUN = "from petic_env.cli import main; rc = main({argv!r}); assert rc == 0, rc; "
_LISTED = ("print(json.dumps(sorted(m for m in sys.modules if any(m == p or m.startswith(p + '.') "
           "for p in {prefixes!r}))))")


def _fresh(code: str) -> str:
    """The last stdout line of ``code`` run by a fresh interpreter (the repository first on its path)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-c", "import json, sys; " + code], capture_output=True, text=True,
                         env=env, cwd=ROOT, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip().splitlines()[-1]


def _simulate(argv: list[str], prefixes: tuple[str, ...], before: str = "") -> list[str]:
    """The modules under ``prefixes`` imported by ``petic ARGV`` in a fresh interpreter (``before`` run first)."""
    return json.loads(_fresh(before + _RUN.format(argv=argv) + _LISTED.format(prefixes=prefixes)))


def test_simulate_as_a_user_runs_it_imports_only_what_it_runs():
    """``petic simulate --paths 10`` (the fast engine, the progress bar, the theory warnings): no RL
    environment, no Gymnasium, PettingZoo, torch, matplotlib, cvxpy, SciPy's sub-packages, Ray, benchmarks, and
    the console progress bar without asyncio."""
    assert _simulate(["simulate", "--paths", "10"], NOT_FOR_SIMULATE) == []


def test_cached_kernels_load_without_the_compiler_set_up():
    """Once the kernels are cached (the first run compiles them), a run loads them with numba's runtime only:
    none of the registries numba's compiler imports. Nothing else changes: a compilation later in the same
    process still works (numba's compiler sets itself up), and the JSON equals that of a run loading the cache
    the way numba does (its ``load_overload``, full set-up first)."""
    argv = ["simulate", "--paths", "10", "--no-progress"]
    _simulate(argv, ())  # warm-up: compiles and caches the kernels if this checkout has not yet
    assert _simulate(argv, COMPILER_ONLY) == []
    numba_own = ("import petic_env.engines; from numba.core import caching; "
                 "caching.Cache.load_overload = caching.Cache.load_overload.__wrapped__; ")
    results = []
    for before in ("", numba_own):
        code = ("import pathlib, tempfile; path = pathlib.Path(tempfile.mkdtemp()) / 'run.json'; "
                "from petic_env.cli import main; "
                f"rc = main({argv!r} + ['--json', str(path)]); assert rc == 0, rc; "
                "import numba; assert numba.njit(lambda x: x + 1)(1) == 2; "
                "print(path.read_text())")
        results.append(json.loads(_fresh(before + code)))
    assert results[0] == results[1]
