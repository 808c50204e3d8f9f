"""Command-line interface ``petic``.

``petic simulate``  one controller, B sample paths, JSON (and figures).
``petic example``   the main job: the paper's UAV-UGV example under every controller.
``petic scenario``  show or export a scenario file.
``petic tasks``     list the task suite (``--details``: sizes of every task).

Every argument and output path is checked before the work starts; a user
error is one line on stderr and exit code 2 (internal errors keep their
traceback). The default preset is the scenario's ``certified`` one when it has
it (it meets Theorem 1); a run the theorems do not cover prints one warning
line pointing to ``petic check``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from petic_env import bench_cli, theory_cli
from petic_env.errors import ConfigError, SimulationDiverged, check_float, check_int, check_seed
from petic_env.safeio import atomic_write_text, lock_output_dir, prepare_output_dir, prepare_output_file, run_command
from petic_env.scenarios import BUILTIN_SCENARIOS, load_scenario

if TYPE_CHECKING:
    from petic_env.scenario import Scenario
    from petic_env.simulate import SimulationResult

#: Longest run (estimated, :func:`petic_env.simulate.estimate_seconds`) started without ``--yes``: a day.
MAX_SECONDS_WITHOUT_YES = 86_400.0
#: Runs estimated longer than this print their estimate on stderr before they start.
ANNOUNCE_SECONDS = 60.0

__all__ = ["main", "resolve_controller", "warn_once"]

CONTROL_MODES = ("fixed", "none")


def resolve_controller(scenario: Scenario, controller: str | None, preset: str | None) -> tuple[str, str]:
    """Map a CLI controller name to ``(preset, trigger)``.

    ``fixed`` and ``none`` use the gains (and :math:`P, \\gamma` for the recorded
    :math:`W`) of ``preset``; any other name is a preset run under its PETM.
    Without a name (``None``) and for ``preset=None`` the default preset is
    :func:`petic_env.theory.default_preset` (``certified`` when the scenario
    has it, else its first preset).
    """
    from petic_env.theory import default_preset

    if preset is not None and preset not in scenario.controllers:
        raise ConfigError("--preset", f"unknown preset {preset!r}; expected one of {', '.join(scenario.controllers)}")
    default = preset or default_preset(scenario)
    if controller == "fixed":
        if default is None:
            raise ConfigError("--preset", "fixed-period control needs a preset's gains; the scenario has none")
        return default, "periodic"
    if controller == "none":
        return default or "", "none"
    if controller is None:
        if default is None:
            raise ConfigError("--controller", "the scenario has no controller presets")
        return default, "petm"
    if controller not in scenario.controllers:
        raise ConfigError("--controller", f"unknown controller {controller!r}; expected a preset "
                          f"({', '.join(scenario.controllers)}) or one of {', '.join(CONTROL_MODES)}")
    return controller, "petm"


_WARNED: set[str] = set()


def warn_once(message: str) -> None:
    """Print ``warning: MESSAGE`` on stderr, once per process."""
    if message not in _WARNED:
        _WARNED.add(message)
        print(f"warning: {message}", file=sys.stderr, flush=True)


def _warn_theory(args: argparse.Namespace, scenario: Scenario, name: str, trigger: str) -> None:
    """The lines of :func:`petic_env.theory.applicability_warnings` for this run, once each."""
    from petic_env.theory import applicability_warnings

    for line in applicability_warnings(scenario, name or None, trigger=trigger, model=args.model,
                                       horizon=args.horizon, scenario_arg=args.scenario):
        warn_once(line)


def validate_common(args: argparse.Namespace) -> None:
    """The options of :func:`build_parser`'s ``common`` group, checked before any work."""
    check_int(args.paths, "--paths", 1)
    check_seed(args.seed, "--seed")
    if args.horizon is not None:
        check_float(args.horizon, "--horizon", 0.0, min_open=True, what="a horizon T > 0 in seconds")
    for name in ("chunks", "num_cpus"):
        if getattr(args, name, None) is not None:
            check_int(getattr(args, name), "--" + name.replace("_", "-"), 1)
    if getattr(args, "max_retries", None) is not None:
        check_int(args.max_retries, "--max-retries", 0)


def check_run_size(args: argparse.Namespace, scenario: Scenario, runs: Sequence[tuple[str, str]]) -> None:
    """Refuse, before any work and naming the argument typed, a run whose grid or size makes no sense.

    * ``--horizon`` below the scenario's ``dt`` (one step would simulate ``dt``, not ``T``), or below the
      first sampling instant :math:`\\Delta` of a preset run under a trigger (it would never act);
    * a run estimated (:func:`petic_env.simulate.estimate_seconds`) beyond a day, unless ``--yes``;
    * a run needing more than 80 % of the available memory (``--paths``).

    Parameters
    ----------
    args
        The parsed options (``paths``, ``horizon``, ``engine``, ``yes``, ``chunks``, ``ray``).
    scenario
        The scenario.
    runs
        ``(preset, trigger)`` of every simulation of the command (:func:`resolve_controller`).

    Raises
    ------
    ConfigError
        ``--horizon`` or ``--paths``, with the minimum, the estimate or the memory.
    """
    from petic_env.laws import sde as sde_law
    from petic_env.laws import trigger as trigger_law
    from petic_env.simulate import (
        check_memory,
        estimate_seconds,
        format_duration,
        memory_estimate,
        path_steps_per_second,
    )

    T = _requested_horizon(args, scenario)
    dt = float(scenario.dt)
    given = "--horizon" if args.horizon is not None else f"the scenario's horizon ({scenario.name})"
    if T < dt:
        raise ConfigError("--horizon", f"expected a horizon >= dt = {dt:g} s (one step of the scenario "
                          f"{scenario.name!r}), got {T:g}")
    n_steps = sde_law.horizon_steps(T, dt)
    short = [(trigger_law.sampling_steps(scenario.controller(name).sampling_period, dt), name, trigger)
             for name, trigger in runs if trigger != "none" and name]
    short = [s for s in short if n_steps < s[0]]
    if short:  # the largest Delta needed, so that the minimum given is enough for every run
        q, name, trigger = max(short, key=lambda s: s[0])
        raise ConfigError("--horizon", f"expected a horizon >= Delta = {q * dt:g} s, the first sampling "
                          f"instant of preset {name!r} (before it the {trigger} trigger never acts); "
                          f"{given} is {T:g} s")
    chunks = getattr(args, "chunks", None) or 1
    per_chunk = -(-int(args.paths) // int(chunks))
    total = len(runs) * int(args.paths) * n_steps
    seconds = len(runs) * estimate_seconds(per_chunk, n_steps, args.engine) * chunks
    rate = path_steps_per_second(args.engine, per_chunk)
    where = "; a Ray cluster divides it by its machines" if getattr(args, "ray", None) else ""
    estimate = (f"{total:.3g} path-steps ({len(runs)} run{'s' if len(runs) > 1 else ''} x {int(args.paths):,} paths x "
                f"{n_steps} steps of dt), about {format_duration(seconds)} on the {args.engine} engine at a "
                f"conservative {rate:.3g} path-steps/s (docs/benchmarks.md){where}")
    if seconds > MAX_SECONDS_WITHOUT_YES and not getattr(args, "yes", False):
        raise ConfigError("--paths", f"{estimate}: more than a day; use fewer --paths or a shorter --horizon, "
                          "or pass --yes to run it anyway")
    if seconds > ANNOUNCE_SECONDS:
        print(f"estimate: {estimate}", file=sys.stderr, flush=True)
    keep = min(int(args.paths), 4)
    for name, _trigger in runs:
        if not name:
            continue
        need = memory_estimate(scenario, scenario.controller(name), int(args.paths), n_steps, keep_paths=keep,
                               engine=args.engine)
        check_memory(need, what=f"{args.paths:,} paths of {n_steps:,} steps", field="--paths",
                     remedies="use fewer --paths or a shorter --horizon")
        break  # the same size for every preset of the scenario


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
    from petic_env.simulate import simulate

    name, trigger = resolve_controller(scenario, controller, preset)
    ray_address = getattr(args, "ray", None)
    chunks = getattr(args, "chunks", None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SimulationDiverged)  # reported in the output instead
        if ray_address is None and chunks is None:
            return simulate(scenario, name or None, trigger=trigger, paths=args.paths, horizon=args.horizon,
                            seed=args.seed, model=args.model, scheme=args.scheme, engine=args.engine,
                            keep_paths=min(args.paths, 4), progress=not args.no_progress,
                            check_memory_first=False)  # checked by check_run_size, naming --paths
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
                                    num_cpus=getattr(args, "num_cpus", 2), progress=progress,
                                    engine=args.engine)


def _requested_horizon(args: argparse.Namespace, scenario: Scenario) -> float:
    return float(args.horizon) if args.horizon is not None else float(scenario.horizon)


def _write_json(result: SimulationResult, path: Path, label: str, horizon: float | None = None) -> None:
    data = result.to_json_dict()
    data["label"] = label
    if horizon is not None:  # the T asked for; "horizon" is the grid's end, ceil(T / dt) steps of dt
        data["requested_horizon"] = horizon
    atomic_write_text(path, json.dumps(data))


def cmd_simulate(args: argparse.Namespace) -> int:
    validate_common(args)
    scenario = load_scenario(args.scenario)
    name, trigger = resolve_controller(scenario, args.controller, args.preset)
    check_run_size(args, scenario, [(name, trigger)])
    json_path = prepare_output_file(args.json, "--json") if args.json is not None else None
    plot_dir = prepare_output_dir(args.plot, "--plot") if args.plot is not None else None
    if plot_dir is not None:  # a second run writing the same figures is refused
        lock_output_dir(plot_dir, "--plot")
    if args.cache not in (None, "none", ""):
        prepare_output_dir(args.cache, "--cache")
    _warn_theory(args, scenario, name, trigger)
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
    label = args.controller or name
    print("| controller | updates (mean ± 95 %) | E|y(T)|^2 ± 95 % | diverged |")
    print("|---|---|---|---|")
    print(_summary_line(label, result))
    if result.diverged.any():
        print(f"warning: {int(result.diverged.sum())} of {args.paths} paths diverged and were stopped",
              file=sys.stderr)
    T = _requested_horizon(args, scenario)
    if json_path is not None:
        _write_json(result, json_path, label, T)
        print(f"wrote {json_path}")
    if plot_dir is not None:
        from petic_env.plotting import write_figures

        paths = write_figures(result, plot_dir, horizon=T)
        print(f"wrote {len(paths)} figures to {plot_dir}")
    return 0


def cmd_example(args: argparse.Namespace) -> int:
    """Run the paper's example under every controller and write a summary."""
    from petic_env.plotting import write_figures
    from petic_env.theory import default_preset

    validate_common(args)
    scenario = load_scenario(args.scenario)
    presets = list(scenario.controllers)
    runs: list[tuple[str, str | None]] = [("none", default_preset(scenario))] if presets else []
    for name in presets:  # every preset under its PETM and as fixed-period control
        runs += [("fixed", name), (name, None)]
    check_run_size(args, scenario, [resolve_controller(scenario, c, p) for c, p in runs])
    out = prepare_output_dir(args.out, "--out")
    lock_output_dir(out, "--out")  # before anything is written: a second run into OUT is refused
    prepare_output_dir(out / "figures", "--out")
    lock_output_dir(out, "--out", subfolders=("figures",))  # the stale temporaries of figures/ too
    T = _requested_horizon(args, scenario)
    lines = [f"# {scenario.name}: {args.paths} paths, horizon {T:g} s, "
             f"seed {args.seed}, model {args.model}, scheme {args.scheme}", "",
             "| controller | updates (mean ± 95 %) | E|y(T)|^2 ± 95 % | diverged |", "|---|---|---|---|"]
    for k, (controller, preset) in enumerate(runs, 1):
        label = controller if preset is None else f"{controller} ({preset} gains)"
        tag = controller if preset is None else f"{controller}-{preset}"
        name, trigger = resolve_controller(scenario, controller, preset)
        if not args.no_progress:
            print(f"[{k}/{len(runs)}] {label}", file=sys.stderr, flush=True)
        _warn_theory(args, scenario, name, trigger)
        result = _run(args, scenario, controller, preset)
        _write_json(result, out / f"{tag}.json", label, T)
        write_figures(result, out / "figures", prefix=f"{tag}_", horizon=T)
        lines.append(_summary_line(label, result))
        print(lines[-1], flush=True)
    atomic_write_text(out / "summary.md", "\n".join(lines) + "\n")
    print(f"wrote {out / 'summary.md'}, JSON per controller and figures in {out / 'figures'}")
    return 0


def cmd_scenario(args: argparse.Namespace) -> int:
    if args.action == "export":
        if not args.out:
            raise ConfigError("--out", "export needs --out FILE (.yaml or .json)")
        out = prepare_output_file(args.out, "--out", (".yaml", ".yml", ".json"))
    scenario = load_scenario(args.scenario)
    if args.action == "export":
        scenario.save(out)
        print(f"wrote {out}")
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


def _common(sp: argparse.ArgumentParser) -> None:
    """The options shared by ``simulate`` and ``example``."""
    from petic_env.simulate import ENGINES

    sp.add_argument("--scenario", default="uav_ugv",
                    help=f"built-in scenario ({', '.join(BUILTIN_SCENARIOS)}) or a .yaml/.json file")
    sp.add_argument("--paths", type=int, default=1000, help="number of sample paths B")
    sp.add_argument("--horizon", type=float, default=None, help="simulated time T [s] (default: scenario's)")
    sp.add_argument("--seed", type=int, default=0, help="seed of the random generator")
    sp.add_argument("--model", choices=("analysis", "physical"), default="analysis",
                    help="error dynamics (03)/(05) or leader and followers (01)-(02)")
    sp.add_argument("--scheme", choices=("euler", "milstein"), default="euler", help="SDE scheme")
    sp.add_argument("--engine", choices=ENGINES, default="fast",
                    help="fast (compiled, the default), reference (NumPy) or torch (needs torch; CPU here): "
                         "the same laws, equal to round-off (docs/architecture.md)")
    sp.add_argument("--no-progress", action="store_true", help="no progress bar")
    sp.add_argument("--yes", action="store_true",
                    help="run even when the run is estimated to take more than a day (the estimate, from "
                         "docs/benchmarks.md, is printed for runs over a minute)")


def _add_simulate(sub: argparse._SubParsersAction, help_: str) -> None:
    s = sub.add_parser("simulate", help=help_)
    _common(s)
    s.add_argument("--controller", default=None,
                   help="a preset run under its PETM (default: certified when the scenario has it, else its first "
                        "preset; petic and petic-delay are the paper's printed ones), or fixed (impulse every "
                        "Delta), or none")
    s.add_argument("--preset", default=None,
                   help="gains used by fixed/none (default: certified when the scenario has it, else the first)")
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


def _add_example(sub: argparse._SubParsersAction, help_: str) -> None:
    e = sub.add_parser("example", help=help_)
    _common(e)
    e.add_argument("--out", default="results/uav_ugv", help="output folder")
    e.set_defaults(func=cmd_example)


def _add_scenario(sub: argparse._SubParsersAction, help_: str) -> None:
    c = sub.add_parser("scenario", help=help_)
    c.add_argument("action", choices=("show", "export"))
    c.add_argument("--scenario", default="uav_ugv", help="built-in name or file")
    c.add_argument("--out", default=None, help="file to export to (.yaml or .json)")
    c.set_defaults(func=cmd_scenario)


def cmd_tasks(args: argparse.Namespace) -> int:
    """``petic tasks``: one line per task (name, family and split, features, certified, Gymnasium ids); with
    ``--details`` each task's scenario is built and its followers, state dimensions and episode length shown."""
    from petic_env.tasks import FAMILIES, TASKS

    split = {t: f"{f.name}/{s}" for f in FAMILIES.values() for s, names in (("train", f.train), ("test", f.test))
             for t in names}
    for name, task in TASKS.items():
        line = (f"{name:14s} {split.get(name, task.family):18s} {'certified' if task.certified else 'uncertified':12s} "
                f"{','.join(task.features):40s} {task.summary}")
        print(line)
        if args.details:
            from petic_env.tasks import task_scenario

            sc = task_scenario(name)
            dims = sorted(set(sc.follower_dims))
            kinds = sorted({f.kind for f in sc.followers})
            edges = int((sc.adjacency > 0).sum())
            print(f"{'':14s}   N = {sc.num_followers}, n_i in {dims} ({', '.join(kinds)}), m = {sc.virtual_dim}, "
                  f"{edges} directed edges, {int((sc.pinning > 0).sum())} pinned, {task.episode_steps} steps "
                  f"of {sc.dt:g} s sub-steps; views: {', '.join(task.views)}")
    return 0


def _add_tasks(sub: argparse._SubParsersAction, help_: str) -> None:
    t = sub.add_parser("tasks", help=help_)
    t.add_argument("--details", action="store_true", help="build every task's scenario and show its sizes")
    t.set_defaults(func=cmd_tasks)


def _add_delegated(name: str) -> Callable[[argparse._SubParsersAction, str], None]:
    def add(sub: argparse._SubParsersAction, help_: str) -> None:
        sp = sub.add_parser(name, help=help_, add_help=False)
        sp.add_argument("rest", nargs=argparse.REMAINDER)
        sp.set_defaults(func=_delegate(name))

    return add


def _add_theory(name: str) -> Callable[[argparse._SubParsersAction, str], None]:
    def add(sub: argparse._SubParsersAction, help_: str) -> None:
        theory_cli.register(sub, (name,))

    return add


def _add_bench(sub: argparse._SubParsersAction, help_: str) -> None:
    bench_cli.register(sub)


_DELEGATED = {"compare": "train learned triggers and compare them with the analytic ones "
                         "(train/compare.py; --help for its options)",
              "evaluate": "evaluate one reference or trained policy (train/evaluate.py)",
              "references": "tune and evaluate every task's reference policies, the numbers of docs/tasks.md "
                            "(train/references.py)"}
#: name -> (the help line of ``petic --help``, the function adding the sub-command's parser to ``sub``)
_SUBCOMMANDS: dict[str, tuple[str, Callable[[argparse._SubParsersAction, str], None]]] = {
    "simulate": ("simulate one controller", _add_simulate),
    "example": ("the paper's example under every controller (the main job)", _add_example),
    "scenario": ("show or export a scenario", _add_scenario),
    "tasks": ("list the task suite (docs/tasks.md)", _add_tasks),
    **{name: (help_, _add_theory(name)) for name, help_ in theory_cli.COMMANDS.items()},
    "bench": (bench_cli.HELP, _add_bench),
    **{name: (help_, _add_delegated(name)) for name, help_ in _DELEGATED.items()},
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``petic`` parser, with the options of ``command`` only.

    A command imports only what it runs: building a sub-command's options imports what they need (the
    simulator's ``ENGINES`` for ``simulate``, the repository's benchmarks for ``bench``), so only the one
    being run is built; the others are listed by name and help line, all that ``petic --help`` shows.
    The RL environments (:mod:`petic_env.envs`, Gymnasium) are imported by no sub-command
    (``tests/test_cli.py``).

    Parameters
    ----------
    command
        The sub-command about to run (an unknown name or ``""``: none). ``None``: every sub-command complete.

    Returns
    -------
    argparse.ArgumentParser
        The parser; each complete sub-command's ``func`` default is the function that runs it.
    """
    p = argparse.ArgumentParser(prog="petic", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    for name, (help_, add) in _SUBCOMMANDS.items():
        if command is None or name == command:
            add(sub, help_)
        else:  # listed only
            sub.add_parser(name, help=help_, add_help=False)
    return p


def _delegate(name: str):  # noqa: ANN202
    def run(args: argparse.Namespace) -> int:
        import importlib

        return int(importlib.import_module(f"train.{name}").main(args.rest))

    return run


def main(argv: Sequence[str] | None = None) -> int:
    """``petic ...``: the exit code (2 for a usage error, 130 for Ctrl-C)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in _DELEGATED:  # their own dataclass parsers take the rest
        import importlib

        module = importlib.import_module(f"train.{argv[0]}")
        return run_command(lambda: module.main(argv[1:]), f"petic {argv[0]}")
    args = build_parser(argv[0] if argv else "").parse_args(argv)
    return run_command(lambda: args.func(args), "petic")


if __name__ == "__main__":  # pragma: no cover
    import numpy as np

    np.set_printoptions(precision=4)
    sys.exit(main())
