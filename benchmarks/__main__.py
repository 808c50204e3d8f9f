"""``python -m benchmarks [--quick] [--repeats 5] [--out docs/benchmarks.md]``: every comparison in one process."""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

from benchmarks.run import run_all


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test; numbers are not meaningful)")
    p.add_argument("--repeats", type=int, default=5, help="rounds per comparison (medians; default 5)")
    p.add_argument("--out", default="docs/benchmarks.md", help="markdown report (default docs/benchmarks.md)")
    p.add_argument("--figures", default="docs/figures/benchmarks", help="folder of the scaling figure")
    p.add_argument("--only", default="", help="comma-separated subset of: sim,parallel,vector,noise,ppo,roofline,scaling")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_from_args(args)


def run_from_args(args: argparse.Namespace) -> int:
    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    only = {s.strip() for s in args.only.split(",") if s.strip()}
    text = run_all(quick=args.quick, repeats=max(1, args.repeats), only=only or None, figures=Path(args.figures))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"wrote {out} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
