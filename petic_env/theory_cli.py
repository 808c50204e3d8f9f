"""Sub-commands of ``petic`` for the theory (check, synthesize, reproduce); registered by :mod:`petic_env.cli`.

``petic check``       every quantity of Theorem 1/2 for a preset: printed, computed, condition met.
``petic synthesize``  certified gains and :math:`P` (Theorem 1/2), written into a scenario file.
``petic reproduce``   every number and figure of the paper's section IV (``DIR/reproduction.md``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable
from typing import Any

from petic_env.errors import ConfigError, Interrupted, check_float, check_int, check_seed
from petic_env.safeio import atomic_write_text, lock_output_dir, prepare_output_dir, prepare_output_file
from petic_env.scenarios import load_scenario

__all__ = ["COMMANDS", "PRINTED", "check_table", "register"]

#: The sub-commands of this module and their help lines (``petic --help``).
COMMANDS: dict[str, str] = {
    "check": "quantities and conditions of Theorem 1/2 for a preset",
    "synthesize": "certified gains and P for Theorem 1/2",
    "reproduce": "every number and figure of section IV into DIR/reproduction.md",
}

# Numbers printed in section IV for each preset (keys as in petic_env.theory.analyse).
PRINTED: dict[str, dict[str, float]] = {
    "petic": {"lambda": 10.99, "lambda_1": 0.98, "gamma": 0.0019, "lambda_max(P)": 0.95, "lambda_min(P)": 0.95},
    "petic-delay": {"lambda": 8.19, "lambda_1_tilde": 1.16, "gamma_bar_prime": 0.031, "gamma": 0.03,
                    "beta": 0.0047, "lambda_max(P)": 0.5, "lambda_min(P)": 0.5},
}
# The paper claims every condition of the theorem holds for its presets.
PRINTED_CLAIMS: dict[str, list[str]] = {
    "petic": ["Assumption 6", "gamma in (0, gamma_bar] (Remark 9)"],
    "petic-delay": ["Assumption 9", "gamma in (0, gamma_bar'] (Remark 13)"],
}


def check_table(scenario_name: str, preset: str, case: str | None = None, *, subspace: str = "range",
                H: str = "L+B", beta: str = "min", horizon: float | None = None) -> dict[str, Any]:
    """The data of ``petic check``: rows (quantity, printed, computed) and conditions (met or not)."""
    from petic_env.theory import analyse

    scenario = load_scenario(scenario_name)
    c = scenario.controller(preset)
    rep = analyse(scenario, c, case=case, subspace=subspace, H=H, beta=beta, horizon=horizon)
    printed = PRINTED.get(preset, {}) if scenario.name == "uav_ugv" else {}
    rows = []
    for k, v in rep.quantities.items():
        p = printed.get(k)
        rows.append({"quantity": k, "printed": p, "computed": v if math.isfinite(v) else None,
                     "relative_difference": (None if p is None or not math.isfinite(v) or p == 0
                                             else (v - p) / abs(p))})
    claimed = PRINTED_CLAIMS.get(preset, []) if scenario.name == "uav_ugv" else []
    conditions = [{"condition": k, "met": bool(v), "paper_claims_met": (k in claimed) or None}
                  for k, v in rep.assumptions.items()]
    return {"scenario": scenario.name, "preset": preset, "case": rep.case, "subspace": subspace, "H": H,
            "beta": beta, "rows": rows, "conditions": conditions, "notes": rep.notes,
            "certified": rep.certified, "physical_certified": rep.physical_certified}


def _fmt(v: Any) -> str:
    if v is None:
        return "--"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def format_check(data: dict[str, Any]) -> str:
    """Markdown table of :func:`check_table`."""
    lines = [f"## {data['scenario']} / {data['preset']} (Theorem {'1' if data['case'] == 'petic' else '2'}; "
             f"eigenvalues on {data['subspace']}, H = {data['H']}, beta = {data['beta']} of beta_i)", "",
             "| quantity | printed in the paper | computed |", "|---|---|---|"]
    for r in data["rows"]:
        lines.append(f"| {r['quantity']} | {_fmt(r['printed'])} | {_fmt(r['computed'])} |")
    lines += ["", "| condition | the paper says | met |", "|---|---|---|"]
    for c in data["conditions"]:
        said = "met" if c["paper_claims_met"] else "--"
        lines.append(f"| {c['condition']} | {said} | {'yes' if c['met'] else '**no**'} |")
    lines.append("")
    lines.append(f"Theorem applies to the analysis model (03)/(05): **{'yes' if data['certified'] else 'no'}**; "
                 f"including Assumption 2 (physical model): {'yes' if data['physical_certified'] else 'no'}.")
    for n in data["notes"]:
        lines.append(f"- {n}")
    return "\n".join(lines)


#: Most sampling instants ``petic check --horizon T`` evaluates (about 0.1 ms each).
MAX_CHECK_INSTANTS = 50_000


def default_check_preset(scenario_name: str, case: str) -> str:
    """The preset ``petic check --case CASE`` shows without ``--preset``: the certified one of the case
    (``certified`` / ``certified-delay``) when the scenario has it, else the preset named like the case."""
    scenario = load_scenario(scenario_name)
    certified = "certified" if case == "petic" else "certified-delay"
    return certified if certified in scenario.controllers else case


def cmd_check(args: argparse.Namespace) -> int:
    if args.horizon is not None:
        check_float(args.horizon, "--horizon", 0.0, min_open=True, what="a horizon T > 0 in seconds")
    json_path = prepare_output_file(args.json, "--json") if args.json is not None else None
    preset = args.preset or default_check_preset(args.scenario, args.case)
    presets = load_scenario(args.scenario).controllers
    if preset not in presets:
        raise ConfigError("--preset", f"unknown preset {preset!r}; expected one of {', '.join(presets)}")
    if args.horizon is not None and args.horizon / presets[preset].sampling_period > MAX_CHECK_INSTANTS:
        raise ConfigError("--horizon", f"the time-uniform conditions are checked at every sampling instant: "
                          f"T / Delta = {args.horizon / presets[preset].sampling_period:.3g} instants; expected at "
                          f"most {MAX_CHECK_INSTANTS} (T <= {MAX_CHECK_INSTANTS * presets[preset].sampling_period:g} s)")
    try:
        data = check_table(args.scenario, preset, args.case, subspace=args.subspace, H=args.H, beta=args.beta,
                           horizon=args.horizon)
    except OverflowError:  # Theorem 2's e^{2 alpha beta t} beyond a float
        raise ConfigError("--horizon", f"the time-uniform bound of the theorem, e^(2 alpha beta t), overflows a "
                          f"float on [0, {args.horizon if args.horizon is not None else 'T'}] s; expected a shorter "
                          "horizon") from None
    print(format_check(data))
    if json_path is not None:
        atomic_write_text(json_path, json.dumps(data, indent=1))
        print(f"\nwrote {json_path}")
    return 0


def cmd_synthesize(args: argparse.Namespace) -> int:
    from petic_env.synthesis import synthesize, write_preset
    from petic_env.theory import unreachable_followers

    check_seed(args.seed, "--seed")
    check_int(args.maxiter, "--maxiter", 1)
    check_float(args.gain_max, "--gain-max", 0.0, min_open=True, what="a gain bound > 0")
    if args.gain_floor is not None:
        check_float(args.gain_floor, "--gain-floor", 0.0, args.gain_max, max_open=True,
                    what="a gain floor in [0, --gain-max)")
    if args.horizon is not None:
        check_float(args.horizon, "--horizon", 0.0, min_open=True, what="a horizon T > 0 in seconds")
    out = prepare_output_file(args.out, "--out", (".yaml", ".yml", ".json")) if args.out is not None else None
    json_path = prepare_output_file(args.json, "--json") if args.json is not None else None
    scenario = load_scenario(args.scenario)
    base = args.base or args.case
    if base not in scenario.controllers:  # named before the search starts
        raise ConfigError("--base", f"unknown preset {base!r}; expected one of {', '.join(scenario.controllers)}")
    lost = unreachable_followers(scenario)
    if lost:
        print(f"warning: followers {', '.join(lost)} cannot be reached from the leader, so no gains can meet "
              "Theorem 1 or 2 (`petic check` lists the conditions)", file=sys.stderr, flush=True)

    def log(line: str) -> None:
        if not args.no_progress:
            print(f"synthesize: {line}", file=sys.stderr, flush=True)

    try:
        res = synthesize(scenario, args.case, base=base, gain_max=args.gain_max, gain_floor=args.gain_floor,
                         seed=args.seed, maxiter=args.maxiter, use_sdp=not args.no_sdp, horizon=args.horizon,
                         name=args.name, log=log)
    except KeyboardInterrupt:
        raise Interrupted("nothing was written; rerun the same command (the search is seeded, so it finds "
                          "the same gains)") from None
    for k, v in res.stages.items():
        print(f"{k}: certified rate {v:.5g}")
    if not res.success:
        print(res.explanation)
        if json_path is not None:
            atomic_write_text(json_path, json.dumps(res.to_dict(), indent=1))
        return 1
    c = res.controller
    print(f"certified preset {c.name!r}: gains {c.gains.tolist()}, gamma = {c.decay_rate}")
    if out is not None:
        write_preset(scenario, c, out)
        print(f"wrote {out} (preset {c.name!r})")
    if json_path is not None:
        atomic_write_text(json_path, json.dumps(res.to_dict(), indent=1))
        print(f"wrote {json_path}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from petic_env.reproduce import reproduce

    check_int(args.paths, "--paths", 100)
    check_int(args.mc_paths, "--mc-paths", 1)
    check_seed(args.seed, "--seed")
    check_int(args.chunks, "--chunks", 1)
    out = prepare_output_dir(args.out, "--out")
    lock_output_dir(out, "--out")  # a second run into OUT is refused, naming --out
    docs = prepare_output_dir(args.docs, "--docs") if args.docs is not None else None
    try:
        path = reproduce(out, paths=args.paths, mc_paths=args.mc_paths, seed=args.seed,
                         progress=not args.no_progress, docs=docs, chunks=args.chunks, ray=args.ray,
                         engine=args.engine)
    except KeyboardInterrupt:
        raise Interrupted(f"finished pieces are kept in {out}; rerun the same command to go on from "
                          "them") from None
    print(f"wrote {path}" + (f" and {docs}/reproduction.md" if docs is not None else ""))
    return 0


def register(sub: argparse._SubParsersAction, names: Iterable[str] | None = None) -> None:
    """Add ``check``, ``synthesize`` and ``reproduce`` to the ``petic`` parser.

    Parameters
    ----------
    sub
        The sub-parsers of the ``petic`` parser.
    names
        Which of :data:`COMMANDS` to add (default: all).
    """
    names = set(COMMANDS if names is None else names)
    if "check" in names:
        _add_check(sub)
    if "synthesize" in names:
        _add_synthesize(sub)
    if "reproduce" in names:
        _add_reproduce(sub)


def _add_check(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("check", help=COMMANDS["check"])
    c.add_argument("--scenario", default="uav_ugv", help="built-in name or .yaml/.json file")
    c.add_argument("--case", choices=("petic", "petic-delay"), default="petic",
                   help="Theorem 1 (petic) or Theorem 2 (petic-delay)")
    c.add_argument("--preset", default=None,
                   help="controller preset (default: the certified preset of the case, certified or "
                        "certified-delay, when the scenario has it, else the preset named like --case; "
                        "--preset petic / petic-delay checks the paper's printed parameters)")
    c.add_argument("--subspace", choices=("range", "full"), default="range",
                   help="eigenvalues on range(Phi) (what the proof uses) or on all of R^{mN} (literal)")
    c.add_argument("--H", choices=("L+B", "-L+B"), default="L+B", help="coupling matrix reading (write --H=-L+B for the printed sign)")
    c.add_argument("--beta", choices=("min", "max"), default="min", help="beta of Assumption 9")
    c.add_argument("--horizon", type=float, default=None, help="T of the time-uniform bounds")
    c.add_argument("--json", default=None, help="write the table as JSON")
    c.set_defaults(func=cmd_check)


def _add_synthesize(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("synthesize", help=COMMANDS["synthesize"])
    s.add_argument("--scenario", default="uav_ugv")
    s.add_argument("--case", choices=("petic", "petic-delay"), default="petic")
    s.add_argument("--base", default=None, help="preset giving alpha, tau, Delta, psi (default: --case)")
    s.add_argument("--gain-max", type=float, default=5.0)
    s.add_argument("--gain-floor", type=float, default=None)
    s.add_argument("--horizon", type=float, default=None, help="certify on [0, T] (default: scenario's)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--maxiter", type=int, default=40, help="differential evolution generations")
    s.add_argument("--no-sdp", action="store_true", help="skip the cvxpy stage (full P)")
    s.add_argument("--name", default=None, help="preset name (default certified / certified-delay)")
    s.add_argument("--out", default=None, help="scenario file to write (.yaml/.json) with the new preset")
    s.add_argument("--json", default=None, help="write the result as JSON")
    s.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    s.set_defaults(func=cmd_synthesize)


def _add_reproduce(sub: argparse._SubParsersAction) -> None:
    from petic_env.simulate import ENGINES

    r = sub.add_parser("reproduce", help=COMMANDS["reproduce"])
    r.add_argument("--out", default="results/reproduce")
    r.add_argument("--paths", type=int, default=200, help="paths for update counts (>= 100)")
    r.add_argument("--mc-paths", type=int, default=10000, help="paths of the Monte Carlo bound check")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--no-progress", action="store_true")
    r.add_argument("--docs", default=None,
                   help="also write DOCS/reproduction.md with the figures copied to DOCS/figures/reproduction/")
    r.add_argument("--chunks", type=int, default=1,
                   help="split each Monte Carlo run into K seeded chunks (default 1; 16 with --ray)")
    r.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run the chunks as Ray tasks: a local Ray, or the cluster at ADDRESS")
    r.add_argument("--engine", choices=ENGINES, default="fast",
                   help="engine of every simulation: fast (default), reference (NumPy) or torch")
    r.set_defaults(func=cmd_reproduce)
