"""``python -m benchmarks [--quick] [--repeats 5] [--out docs/benchmarks.md]``: every comparison in one process.

Default output paths are in the repository (``<repo>/docs/benchmarks.md``), whatever the working
directory; ``petic bench`` runs the same from any directory.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

from benchmarks.run import run_all

#: The repository root (the folder holding ``benchmarks/``): default outputs go to its ``docs/``.
REPO = Path(__file__).resolve().parent.parent
SECTIONS = ("sim", "parallel", "vector", "noise", "ppo", "roofline", "pays", "removed", "process", "integrations",
            "scaling", "scale")


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test; numbers are not meaningful)")
    p.add_argument("--repeats", type=int, default=5, help="rounds per comparison (medians; default 5)")
    p.add_argument("--out", default=str(REPO / "docs" / "benchmarks.md"),
                   help="markdown report (default: the repository's docs/benchmarks.md)")
    p.add_argument("--figures", default=str(REPO / "docs" / "figures" / "benchmarks"),
                   help="folder of the scaling figure (default: the repository's docs/figures/benchmarks)")
    p.add_argument("--only", default="", help=f"comma-separated subset of: {','.join(SECTIONS)}")
    p.add_argument("--baseline", default=None, metavar="DIR",
                   help="another checkout of petic-env (e.g. `git worktree add DIR f59b5e5`) whose `petic example` "
                        "the process section, and whose user workloads the removed section (issue 22), time "
                        "beside this checkout's, in the same run")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_from_args(args)


def run_from_args(args: argparse.Namespace) -> int:
    from petic_env.errors import ConfigError
    from petic_env.safeio import atomic_write_text, prepare_output_dir, prepare_output_file

    only = {s.strip() for s in args.only.split(",") if s.strip()}
    unknown = sorted(only - set(SECTIONS))
    if unknown:
        raise ConfigError("--only", f"unknown section {unknown[0]!r}; expected some of {', '.join(SECTIONS)}")
    if args.repeats < 1:
        raise ConfigError("--repeats", f"expected an integer >= 1, got {args.repeats}")
    out = prepare_output_file(args.out, "--out")
    figures = prepare_output_dir(args.figures, "--figures")
    baseline = None
    if getattr(args, "baseline", None) is not None:
        baseline = Path(args.baseline).resolve()
        if not (baseline / "petic_env" / "__init__.py").is_file():
            raise ConfigError("--baseline", f"expected a checkout of petic-env (a folder with petic_env/), "
                                            f"got {args.baseline!r}")
    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    text = run_all(quick=args.quick, repeats=args.repeats, only=only or None, figures=figures,
                   baseline=baseline)
    atomic_write_text(out, text)
    print(f"wrote {out} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    from petic_env.safeio import run_command

    sys.exit(run_command(main, "python -m benchmarks"))
