"""Command-line interface ``petic``.

``petic simulate``  one controller, B sample paths, JSON (and figures).
``petic example``   the main job: the paper's UAV-UGV example under every controller.
``petic scenario``  show or export a scenario file.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from petic_env.errors import ConfigError, SimulationDiverged
from petic_env.scenario import Scenario
from petic_env.scenarios import BUILTIN_SCENARIOS, load_scenario
from petic_env.simulate import SimulationResult, simulate

__all__ = ["main", "resolve_controller"]


def resolve_controller(scenario: Scenario, controller: str, preset: str | None) -> tuple[str, str]:
    """Map a CLI controller name to ``(preset, trigger)``.

    ``fixed`` and ``none`` use the gains (and :math:`P, \\gamma` for the recorded
    :math:`W`) of ``preset`` (default: the scenario's first preset); any other
    name is a preset run under its PETM.
    """
    default = preset or (next(iter(scenario.controllers)) if scenario.controllers else None)
    if controller == "fixed":
        return scenario.controller(default).name if default else "", "periodic"
    if controller == "none":
        return default or "", "none"
    scenario.controller(controller)  # raises with the list of presets
    return controller, "petm"


def _summary_line(label: str, r: SimulationResult) -> str:
    upd = r.updates.astype(float)
    half = 1.96 * upd.std(ddof=1) / math.sqrt(upd.size) if upd.size > 1 else float("nan")
    ms, se = r.mean_square[-1], r.mean_square_se[-1]
    if not math.isfinite(ms):
        err = "n/a (no path left)"
    elif not math.isfinite(se):
        err = f"{ms:.4g} (one path left)"
    else:
        err = f"{ms:.4g} ± {1.96 * se:.2g}"
    return f"| {label} | {upd.mean():.1f} ± {half:.1f} | {err} | {int(r.diverged.sum())} / {r.updates.size} |"


DEFAULT_RAY_CHUNKS = 16  # --ray without --chunks: fixed, so the numbers don't depend on the cluster


def _run(args: argparse.Namespace, scenario: Scenario, controller: str, preset: str | None) -> SimulationResult:
    name, trigger = resolve_controller(scenario, controller, preset)
    ray_address = getattr(args, "ray", None)
    chunks = getattr(args, "chunks", None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SimulationDiverged)  # reported in the output instead
        if ray_address is None and chunks is None:
            return simulate(scenario, name or None, trigger=trigger, paths=args.paths, horizon=args.horizon,
                            seed=args.seed, model=args.model, scheme=args.scheme,
                            keep_paths=min(args.paths, 4), progress=not args.no_progress)
        from petic_env.distributed import default_cache_dir, simulate_distributed

        if chunks is None:
            chunks = min(DEFAULT_RAY_CHUNKS, args.paths)
        cache = getattr(args, "cache", None)
        if cache is None and ray_address is not None:
            cache = str(default_cache_dir())
        if cache in ("none", ""):
            cache = None

        def progress(done: int, total: int, from_cache: bool) -> None:
            if not args.no_progress:
                print(f"chunk {done}/{total}{' (from cache)' if from_cache else ''}", file=sys.stderr, flush=True)

        return simulate_distributed(scenario, name or None, trigger=trigger, paths=args.paths,
                                    horizon=args.horizon, seed=args.seed, chunks=chunks,
                                    ray_address=ray_address, backend="local" if ray_address is None else "ray",
                                    cache_dir=cache, model=args.model, scheme=args.scheme,
                                    keep_paths=min(args.paths, 4), max_retries=getattr(args, "max_retries", 3),
                                    num_cpus=getattr(args, "num_cpus", 2), progress=progress)


def _write_json(result: SimulationResult, path: Path, label: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    data = result.to_json_dict()
    data["label"] = label
    path.write_text(json.dumps(data))


def cmd_simulate(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario)
    try:
        result = _run(args, scenario, args.controller, args.preset)
    except RuntimeError as exc:
        from petic_env.distributed import DistributedTaskError

        if not isinstance(exc, DistributedTaskError):
            raise
        print(f"petic: error: {exc}", file=sys.stderr)
        for f in exc.failures:
            print(f"  chunk {f.index}: {f.error}", file=sys.stderr)
        return 1
    label = args.controller
    print("| controller | updates (mean ± 95 %) | E|y(T)|^2 ± 95 % | diverged |")
    print("|---|---|---|---|")
    print(_summary_line(label, result))
    if result.diverged.any():
        print(f"warning: {int(result.diverged.sum())} of {args.paths} paths diverged and were stopped",
              file=sys.stderr)
    if args.json:
        _write_json(result, Path(args.json), label)
        print(f"wrote {args.json}")
    if args.plot:
        from petic_env.plotting import write_figures

        paths = write_figures(result, args.plot)
        print(f"wrote {len(paths)} figures to {args.plot}")
    return 0


def cmd_example(args: argparse.Namespace) -> int:
    """Run the paper's example under every controller and write a summary."""
    from petic_env.plotting import write_figures

    scenario = load_scenario(args.scenario)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    presets = list(scenario.controllers)
    runs: list[tuple[str, str | None]] = [("none", presets[0])] if presets else []
    for name in presets:  # every preset under its PETM and as fixed-period control
        runs += [("fixed", name), (name, None)]
    lines = [f"# {scenario.name}: {args.paths} paths, horizon {args.horizon or scenario.horizon} s, "
             f"seed {args.seed}, model {args.model}, scheme {args.scheme}", "",
             "| controller | updates (mean ± 95 %) | E|y(T)|^2 ± 95 % | diverged |", "|---|---|---|---|"]
    for controller, preset in runs:
        label = controller if preset is None else f"{controller} ({preset} gains)"
        tag = controller if preset is None else f"{controller}-{preset}"
        result = _run(args, scenario, controller, preset)
        _write_json(result, out / f"{tag}.json", label)
        write_figures(result, out / "figures", prefix=f"{tag}_")
        lines.append(_summary_line(label, result))
        print(lines[-1], flush=True)
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'summary.md'}, JSON per controller and figures in {out / 'figures'}")
    return 0


def cmd_scenario(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario)
    if args.action == "export":
        if not args.out:
            raise ConfigError("out", "export needs --out FILE (.yaml or .json)")
        scenario.save(args.out)
        print(f"wrote {args.out}")
        return 0
    rep = scenario.assumption2()
    print(f"scenario {scenario.name}: N = {scenario.num_followers} followers, m = {scenario.virtual_dim}, "
          f"n0 = {scenario.leader.dim}, dt = {scenario.dt}, horizon = {scenario.horizon}, noise = {scenario.noise}")
    for f, ok, r1, r2 in zip(scenario.followers, rep.per_agent(), rep.drift_residual, rep.diffusion_residual,
                             strict=True):
        print(f"  {f.name:8s} kind={f.kind:4s} n_i={f.dim} L_f={f.nonlinearity.lipschitz:.3g} beta={f.power:g} "
              f"Assumption 2: {'holds' if ok else 'violated'} (|Xi C0 - C Xi| = {r1:.3g}, "
              f"|Xi D0 - D Xi| = {r2:.3g})")
    print("presets: " + ", ".join(scenario.controllers))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="petic", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--scenario", default="uav_ugv",
                        help=f"built-in scenario ({', '.join(BUILTIN_SCENARIOS)}) or a .yaml/.json file")
        sp.add_argument("--paths", type=int, default=1000, help="number of sample paths B")
        sp.add_argument("--horizon", type=float, default=None, help="simulated time T [s] (default: scenario's)")
        sp.add_argument("--seed", type=int, default=0, help="seed of the random generator")
        sp.add_argument("--model", choices=("analysis", "physical"), default="analysis",
                        help="error dynamics (03)/(05) or leader and followers (01)-(02)")
        sp.add_argument("--scheme", choices=("euler", "milstein"), default="euler", help="SDE scheme")
        sp.add_argument("--no-progress", action="store_true", help="no progress bar")

    s = sub.add_parser("simulate", help="simulate one controller")
    common(s)
    s.add_argument("--controller", default="petic",
                   help="a preset run under its PETM (petic, petic-delay), or fixed (impulse every Delta), or none")
    s.add_argument("--preset", default=None, help="gains used by fixed/none (default: first preset)")
    s.add_argument("--json", default=None, help="write times, mean_square, updates, ... to this JSON file")
    s.add_argument("--plot", default=None, help="write the paper's figures for the run into this folder")
    s.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="fan the path chunks out as Ray tasks: a local Ray with --num-cpus CPUs, or the "
                        "cluster at ADDRESS (HOST:6379, auto, ray://HOST:10001); needs petic-env[ray]. "
                        "Results equal --chunks K without --ray bit for bit (docs/scale-out.md)")
    s.add_argument("--chunks", type=int, default=None, metavar="K",
                   help="split the paths into K chunks seeded by SeedSequence(seed).spawn(K) (in this "
                        f"process without --ray); default with --ray: {DEFAULT_RAY_CHUNKS}; K = 1 is the plain run")
    s.add_argument("--cache", default=None, metavar="DIR",
                   help="folder of finished chunks, reused by a rerun (default with --ray: "
                        "~/.cache/petic-env; 'none' disables)")
    s.add_argument("--max-retries", type=int, default=3, help="Ray retries of a chunk whose worker died")
    s.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray started by --ray")
    s.set_defaults(func=cmd_simulate)

    e = sub.add_parser("example", help="the paper's example under every controller (the main job)")
    common(e)
    e.add_argument("--out", default="results/uav_ugv", help="output folder")
    e.set_defaults(func=cmd_example)

    c = sub.add_parser("scenario", help="show or export a scenario")
    c.add_argument("action", choices=("show", "export"))
    c.add_argument("--scenario", default="uav_ugv", help="built-in name or file")
    c.add_argument("--out", default=None, help="file to export to (.yaml or .json)")
    c.set_defaults(func=cmd_scenario)

    from petic_env import theory_cli

    theory_cli.register(sub)
    from petic_env import bench_cli

    bench_cli.register(sub)
    for name, help_ in (("compare", "train learned triggers and compare them with the analytic ones "
                                    "(train/compare.py; --help for its options)"),
                        ("evaluate", "evaluate one reference or trained policy (train/evaluate.py)")):
        sp = sub.add_parser(name, help=help_, add_help=False)
        sp.add_argument("rest", nargs=argparse.REMAINDER)
        sp.set_defaults(func=_delegate(name))
    return p


def _delegate(name: str):  # noqa: ANN202
    def run(args: argparse.Namespace) -> int:
        import importlib

        return int(importlib.import_module(f"train.{name}").main(args.rest))

    return run


_DELEGATED = ("compare", "evaluate")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in _DELEGATED:  # their own dataclass parsers take the rest
        import importlib

        try:
            return int(importlib.import_module(f"train.{argv[0]}").main(argv[1:]))
        except ConfigError as exc:
            print(f"petic: error: {exc}", file=sys.stderr)
            return 2
    args = build_parser().parse_args(argv)
    try:
        if getattr(args, "paths", 1) < 1:
            raise ConfigError("paths", f"expected a positive number of paths, got {args.paths}")
        return int(args.func(args))
    except ConfigError as exc:
        print(f"petic: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    np.set_printoptions(precision=4)
    sys.exit(main())
