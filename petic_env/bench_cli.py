"""``petic bench``: the benchmark suite (``python -m benchmarks``), writes ``docs/benchmarks.md``.

Hook into ``petic_env/cli.py`` with ``from petic_env import bench_cli; bench_cli.register(sub)``.
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``bench`` sub-command to the ``petic`` parser's sub-parsers."""
    p = sub.add_parser("bench", help="run the benchmarks and write docs/benchmarks.md",
                       description="Run every benchmark comparison in one process (alternating contenders, "
                                   "medians of >= 5 rounds) and write the markdown report.")
    try:
        build_parser = _import_parser()
    except ImportError as exc:  # the benchmarks package lives in the repository, not the wheel
        err = str(exc)
        p.set_defaults(func=lambda args: _missing(err))
        return p
    build_parser(p)
    p.set_defaults(func=_run)
    return p


def _import_parser():  # noqa: ANN202
    """``benchmarks.__main__.build_parser``; the package lives in the repository root (the current directory)."""
    import os
    import sys

    try:
        from benchmarks.__main__ import build_parser
    except ImportError:
        if os.getcwd() in sys.path:
            raise
        sys.path.insert(0, os.getcwd())
        from benchmarks.__main__ import build_parser
    return build_parser


def _run(args: argparse.Namespace) -> int:
    from benchmarks.__main__ import run_from_args

    return run_from_args(args)


def _missing(exc: str) -> int:
    print(f"petic bench needs the repository's benchmarks/ package on the path ({exc}); "
          "run it from the repository root")
    return 2
