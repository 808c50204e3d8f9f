"""``petic bench``: the benchmark suite (``python -m benchmarks``), writes ``docs/benchmarks.md``.

Hook into ``petic_env/cli.py`` with ``from petic_env import bench_cli; bench_cli.register(sub)``.
"""

from __future__ import annotations

import argparse

#: The help line of ``petic bench`` (``petic --help``).
HELP = "run the benchmarks and write docs/benchmarks.md"


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``bench`` sub-command to the ``petic`` parser's sub-parsers (imports the benchmarks package:
    :func:`petic_env.cli.build_parser` calls it for ``petic bench`` only)."""
    p = sub.add_parser("bench", help=HELP,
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
    """``benchmarks.__main__.build_parser``. The package lives in the repository, not in the wheel: it is
    found on the path, else next to this package (an editable install or a clone), else in the current
    directory. Another distribution's top-level ``benchmarks`` (torchrl 0.15 installs a namespace package
    of that name) is not ours: the repository's is put first then."""
    import sys
    from pathlib import Path

    try:
        from benchmarks.__main__ import build_parser
    except ImportError:
        here = Path(__file__).resolve().parent.parent
        for root in (here, Path.cwd()):
            if (root / "benchmarks" / "__main__.py").is_file():
                break
        else:
            raise
        for name in [m for m in sys.modules if m == "benchmarks" or m.startswith("benchmarks.")]:
            del sys.modules[name]  # a foreign namespace package imported above
        if str(root) in sys.path:
            sys.path.remove(str(root))
        sys.path.insert(0, str(root))
        from benchmarks.__main__ import build_parser
    return build_parser


def _run(args: argparse.Namespace) -> int:
    from benchmarks.__main__ import run_from_args

    return run_from_args(args)


def _missing(exc: str) -> int:
    from petic_env.errors import ConfigError

    raise ConfigError("bench", f"needs the repository's benchmarks/ package ({exc}); install petic-env from a "
                      "clone (pip install -e .) or run it from the repository root")
