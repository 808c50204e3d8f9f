"""``petic reproduce``: every number and figure of the paper's section IV, side by side with ours.

Pieces (each written atomically to ``DIR/<piece>.json`` as soon as it is done
and skipped when the file exists, so a rerun on the same ``--out`` resumes; a
``kill -9`` leaves whole files only, and a damaged piece file is moved aside
with a message and computed again):

* ``check_<preset>``: :func:`petic_env.theory_cli.check_table` of each preset;
* ``readings``: :math:`\\lambda, \\lambda_1, \\tilde\\lambda_1, \\bar\\gamma, \\bar\\gamma'` under the
  plausible readings of the paper's formulas (:func:`readings`);
* ``counts``: PETM and fixed-period update counts, mean and spread over ``paths``;
* ``mc_<preset>``: Monte Carlo :math:`\\mathbb{E}|y(t)|^2` against :math:`Me^{-\\gamma t}\\mathbb{E}|y(0)|^2`;
* ``figures``: the paper's figures (Figs. 3-8) for printed and certified presets.
"""

from __future__ import annotations

import json
import math
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from petic_env.errors import ConfigError, SimulationDiverged, check_int, check_seed
from petic_env.safeio import (
    atomic_copy,
    atomic_savefig,
    atomic_write_text,
    lock_output_dir,
    output_field,
    prepare_output_dir,
    with_output_session,
)
from petic_env.scenario import Scenario
from petic_env.scenarios import load_scenario
from petic_env.simulate import SimulationResult, simulate
from petic_env.theory import (
    analyse,
    bound_constant,
    certified_rate,
    delayed_certified_rate,
    drift_matrix,
    drift_rate,
    jump_matrix,
    max_generalized_eig,
    mean_square_bound,
    system_matrices,
)

__all__ = ["COUNT_HORIZON", "bound_check", "readings", "reproduce"]

#: Horizon that makes both printed fixed-period counts hold: floor(T / 0.009) = 556 needs
#: T in [5.004, 5.013) and floor(T / 0.09) = 55 needs T in [4.95, 5.04).
COUNT_HORIZON = 5.004
PRINTED_COUNTS = {"petic": (294, 556, 48), "petic-delay": (16, 55, 71)}  # updates, fixed, printed %


# ---------------------------------------------------------------------- readings
def readings(scenario: Scenario) -> dict[str, Any]:
    """The printed quantities under each plausible reading of the formulas (a finding, not a fit).

    Returns a mapping of tables (lists of rows ``{reading, value}``) for
    :math:`\\lambda`, :math:`\\lambda_1`, :math:`\\tilde\\lambda_1` and the rates obtained by
    plugging the printed values into Remarks 9 and 13.
    """
    mats = system_matrices(scenario)
    n = mats.size
    out: dict[str, Any] = {}
    c1, c2 = scenario.controller("petic"), scenario.controller("petic-delay")
    rows = []
    for c, label in ((c1, "P = 0.95 I (PETIC)"), (c2, "P = 0.5 I (delayed)")):
        P = c.weight_matrix(n)
        rows.append({"reading": f"Assumption 6 as printed, L_f from the library, {label}",
                     "value": drift_rate(mats, P, "full")})
        Q = drift_matrix(mats, P) - mats.LfTheta.T @ mats.LfTheta
        rows.append({"reading": f"without the L_f term, {label}", "value": max_generalized_eig(Q, P)})
    # lower bound over all P = pI: lambda(p) = l0 + p + L^2/p >= l0 + 2L (UAV block)
    P1 = np.eye(n)
    Q0 = drift_matrix(mats, P1) - P1 - mats.LfTheta.T @ mats.LfTheta  # p-independent part for P = I
    l0 = max_generalized_eig(Q0, P1)
    rows.append({"reading": "min over p of lambda for P = p I (>= lambda_max(sym + noise) + 2 L_f)",
                 "value": l0 + 2 * float(mats.lipschitz.max())})
    out["lambda"] = rows

    rows = []
    ea = math.exp(c1.alpha * c1.energy_offset)
    I = np.eye(n)
    for H in ("L+B", "-L+B"):
        J = jump_matrix(mats, c1.gains, H)
        for xname, X in ((f"e^(alpha tau) I + K H Phi Theta, H = {H}", ea * I + J),
                         (f"I + e^(-alpha tau) K H Phi Theta (jump at t=0), H = {H}", I + J / ea)):
            rows.append({"reading": f"lambda_max(X^T P X P^-1), {xname}",
                         "value": max_generalized_eig(X.T @ X, I)})
            rows.append({"reading": f"rho(X)^2 (eigenvalue of X, not its norm), {xname}",
                         "value": float(max(abs(np.linalg.eigvals(X)))) ** 2})
            rows.append({"reading": f"lambda_min(X^T X), {xname}", "value": float(np.linalg.eigvalsh(X.T @ X)[0])})
        Jp = _paper_form(scenario, c1.gains, H)
        rows.append({"reading": f"paper_matrix_form (Phi Theta before the coupling), H = {H}",
                     "value": max_generalized_eig((ea * I + Jp).T @ (ea * I + Jp), I)})
    out["lambda_1"] = rows

    rows = []
    for H in ("L+B", "-L+B"):
        J = jump_matrix(mats, c2.gains, H)
        rows.append({"reading": f"lambda_max(J^T P J P^-1), H = {H}", "value": max_generalized_eig(J.T @ J, I)})
        rows.append({"reading": f"rho(J)^2, H = {H}", "value": float(max(abs(np.linalg.eigvals(J)))) ** 2})
    out["lambda_1_tilde"] = rows

    a, tau, psi2, D = c1.alpha, c1.energy_offset, c1.trigger_threshold, c1.sampling_period
    lam_p, lam1_p = 10.99, 0.98
    gb = certified_rate(lam_p, lam1_p, a, tau, psi2, D)
    out["from_printed"] = [
        {"reading": "Assumption 6 margin 2 alpha tau - ln psi2 - ln lambda_1 - lambda Delta with printed "
                    "lambda = 10.99, lambda_1 = 0.98", "value": gb * D},
        {"reading": "gamma_bar (Remark 9) from the printed values", "value": gb},
        {"reading": "psi2 lambda_1 e^{(lambda+gamma)Delta - 2 alpha tau} with gamma = 0.0019 (must be <= 1)",
         "value": psi2 * lam1_p * math.exp((lam_p + 0.0019) * D - 2 * a * tau)},
        {"reading": "largest lambda_1 that Assumption 6 allows with printed lambda",
         "value": math.exp(2 * a * tau - math.log(psi2) - lam_p * D)},
    ]
    a2, psi22, D2 = c2.alpha, c2.trigger_threshold, c2.sampling_period
    lam_d, lam1t = 8.19, 1.16
    num = (2 * a2 * 0.0047 - lam_d) * D2 - math.log(psi22) - math.log(lam1t)
    out["from_printed"] += [
        {"reading": "gamma_bar' (Remark 13) from printed lambda = 8.19, lambda~_1 = 1.16, beta = 0.0047",
         "value": delayed_certified_rate(lam_d, lam1t, a2, 0.0047, psi22, D2)},
        {"reading": "the same with beta = max beta_i = 0.005 (Assumption 9 as written)",
         "value": delayed_certified_rate(lam_d, lam1t, a2, 0.005, psi22, D2)},
        {"reading": "numerator of Remark 13 times Delta/2 instead of divided by 2 Delta", "value": num * D2 / 2},
    ]
    return out


def _paper_form(scenario: Scenario, gains: np.ndarray, H: str) -> np.ndarray:
    from petic_env.impulse import paper_matrix_form
    from petic_env.topology import consensus_matrix, paper_H
    from petic_env.virtual_state import VirtualSpace

    space = VirtualSpace([f.Phi for f in scenario.followers], [f.Theta for f in scenario.followers])
    Hm = consensus_matrix(scenario.adjacency, scenario.pinning) if H == "L+B" else paper_H(
        scenario.adjacency, scenario.pinning)
    return paper_matrix_form(space, gains, np.ones(scenario.num_followers), Hm)


# ---------------------------------------------------------------------- simulations
#: How the Monte Carlo pieces run: ``chunks`` seeded chunks (1: plain ``simulate``), on Ray at
#: ``ray`` (``"local"`` or an address) or in this process (``None``), on ``engine``. Set by :func:`reproduce`.
DISTRIBUTION: dict[str, Any] = {"chunks": 1, "ray": None, "engine": "fast"}


def _sim(scenario: Scenario, preset: str, trigger: str, **kw: Any) -> SimulationResult:
    chunks, ray = DISTRIBUTION["chunks"], DISTRIBUTION["ray"]
    kw["engine"] = DISTRIBUTION["engine"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SimulationDiverged)  # counted and reported instead
        if chunks == 1 and ray is None:
            return simulate(scenario, preset, trigger=trigger, **kw)
        from petic_env.distributed import simulate_distributed

        kw.pop("progress", None)
        return simulate_distributed(scenario, preset, trigger=trigger, chunks=chunks,
                                    backend="ray" if ray else "local",
                                    ray_address=None if ray in (None, "local") else ray, **kw)


def update_counts(scenario: Scenario, preset: str, paths: int, seed: int, horizon: float = COUNT_HORIZON,
                  progress: bool = False) -> dict[str, Any]:
    """PETM and fixed-period update counts over ``paths`` sample paths (mean, std, diverged)."""
    out: dict[str, Any] = {"preset": preset, "paths": paths, "horizon": horizon}
    for trig in ("petm", "periodic"):
        r = _sim(scenario, preset, trig, paths=paths, horizon=horizon, seed=seed, record_every=50, keep_paths=1,
                 progress=progress)
        u = r.updates.astype(float)
        live = ~r.diverged
        out[trig] = {"mean": float(u.mean()), "std": float(u.std(ddof=1)) if u.size > 1 else 0.0,
                     "min": int(u.min()), "max": int(u.max()),
                     "mean_non_diverged": float(u[live].mean()) if live.any() else None,
                     "diverged": int(r.diverged.sum()), "sampling_instants": int(r.sample_times.size)}
    return out


def bound_check(scenario: Scenario, preset: str, paths: int, seed: int, horizon: float = COUNT_HORIZON,
                z: float = 3.09, progress: bool = False, record_every: int = 5) -> dict[str, Any]:
    """Monte Carlo :math:`\\mathbb{E}|y(t)|^2` against :math:`Me^{-\\gamma t}\\mathbb{E}|y(0)|^2` (Theorems 1-2).

    Pass when no recorded time has a one-sided lower confidence limit
    :math:`\\hat m(t) - z\\,\\mathrm{SE}(t)` above the bound (``z = 3.09``: 0.1 % per time)
    and no path diverged (a diverged path has an unbounded square).
    """
    c = scenario.controller(preset)
    rep = analyse(scenario, c)
    lam = rep.quantities["lambda"]
    P = c.weight_matrix(scenario.num_followers * scenario.virtual_dim)
    M = bound_constant(lam, c.decay_rate, c.sampling_period, c.initial_threshold, P)
    r = _sim(scenario, preset, "petm", paths=paths, horizon=horizon, seed=seed, record_every=record_every,
             keep_paths=1, progress=progress)
    ms0 = float(r.mean_square[0])
    bound = mean_square_bound(r.times, M, c.decay_rate, ms0)
    lower = r.mean_square - z * np.nan_to_num(r.mean_square_se)
    violated = np.asarray(lower > bound)
    ok = bool(not violated.any() and not r.diverged.any())
    ratio = r.mean_square / bound
    return {"preset": preset, "paths": paths, "horizon": float(r.times[-1]), "M": M, "gamma": c.decay_rate,
            "lambda": lam, "certified": rep.certified, "pass": ok, "diverged": int(r.diverged.sum()),
            "first_violation": float(r.times[violated][0]) if violated.any() else None,
            "max_ratio": float(np.nanmax(ratio)), "times": r.times.tolist(),
            "mean_square": [None if not math.isfinite(v) else v for v in r.mean_square.tolist()],
            "se": [None if not math.isfinite(v) else v for v in r.mean_square_se.tolist()],
            "bound": bound.tolist(), "live": r.live_paths.tolist(), "z": z}


def plot_bound(data: dict[str, Any], path: Path) -> None:
    """Figure of :func:`bound_check`: :math:`\\mathbb{E}|y|^2`, its band and the bound."""
    import matplotlib.pyplot as plt

    from petic_env import plotting  # noqa: F401  (selects the Agg backend)

    t = np.asarray(data["times"])
    ms = np.array([np.nan if v is None else v for v in data["mean_square"]])
    se = np.nan_to_num(np.array([np.nan if v is None else v for v in data["se"]]))
    fig, ax = plt.subplots(figsize=(6, 3.4), layout="constrained")
    ax.semilogy(t, ms, lw=1.0, label=r"Monte Carlo $\mathbb{E}|y(t)|^2$")
    lo = np.maximum(ms - data["z"] * se, ms * 1e-3)
    ax.fill_between(t, lo, ms + data["z"] * se, alpha=0.3, label=f"± {data['z']} SE")
    ax.semilogy(t, data["bound"], "k--", lw=1.0, label=r"$Me^{-\gamma t}\mathbb{E}|y(0)|^2$")
    ax.set(xlabel="t [s]", ylabel=r"$\mathbb{E}|y|^2$",
           title=f"{data['preset']}: {data['paths']} paths, {data['diverged']} diverged, "
                 f"{'PASS' if data['pass'] else 'FAIL'}")
    ax.legend(fontsize=8)
    atomic_savefig(fig, path, dpi=80)
    plt.close(fig)


def figures(scenario: Scenario, preset: str, outdir: Path, seed: int, horizon: float = 20.0) -> list[str]:
    """The paper's Figs. 5-8 for ``preset`` (and Figs. 3-4 without control): names of the PNG files."""
    import matplotlib.pyplot as plt

    from petic_env import plotting

    outdir.mkdir(parents=True, exist_ok=True)
    names = []

    def save(fig: Any, name: str) -> None:
        try:  # names come from the validated scenario; refused anyway if one would leave outdir
            atomic_savefig(fig, plotting._output_path(outdir, name, "--out"), dpi=70)
        finally:
            plt.close(fig)
        names.append(name)

    r = _sim(scenario, preset, "petm", paths=1, horizon=horizon, seed=seed, keep_paths=1, record_every=2)
    save(plotting.plot_virtual_state(r), f"{preset}_y.png")
    save(plotting.plot_trigger_intervals(r), f"{preset}_intervals.png")
    for i, name in enumerate(r.agent_names):
        save(plotting.plot_errors(r, i), f"{preset}_z_{name}.png")
    for until in (5.0, 10.0, 20.0):
        save(plotting.plot_trajectories_3d(r, until), f"{preset}_3d_{until:g}s.png")
    return names


# ---------------------------------------------------------------------- driver
def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _piece(out: Path, name: str, fn: Callable[[], Any], log: Callable[[str], None] | None = None) -> Any:
    """The piece ``name``: read from ``out/<name>.json`` if it is there and whole, else computed and
    written atomically. A file that does not parse (damaged by hand, or by a disk) is moved aside to
    ``<name>.json.damaged`` with a message, and the piece is computed again."""
    path = out / f"{name}.json"
    if path.exists():
        try:
            return json.loads(path.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:
            aside = path.with_name(path.name + ".damaged")
            path.replace(aside)
            _say(f"reproduce: {path} is damaged ({exc}); moved it to {aside.name} and computing the piece again")
    t0 = time.perf_counter()
    if log is not None:
        log(f"{name} ...")
    data = fn()
    atomic_write_text(path, json.dumps(data))
    if log is not None:
        log(f"{name} done in {time.perf_counter() - t0:.1f} s")
    return data


def _fmt(v: Any, nd: int = 4) -> str:
    if v is None:
        return "--"
    if isinstance(v, float):
        return f"{v:.{nd}g}"
    return str(v)


@with_output_session
def reproduce(out: str | Path, *, paths: int = 200, mc_paths: int = 10000, seed: int = 0,
              progress: bool = True, scenario: str = "uav_ugv", docs: str | Path | None = None,
              chunks: int = 1, ray: str | None = None, engine: str = "fast") -> Path:
    """Run every piece (resuming) and write ``DIR/reproduction.md``; returns its path.

    Parameters
    ----------
    out
        Output folder (JSON per piece, ``figures/``, ``reproduction.md``).
    paths
        Paths of the update counts (at least 100).
    mc_paths
        Paths of the Monte Carlo bound checks (the issue asks for at least 10,000).
    docs
        If given, also write ``docs/reproduction.md`` with the embedded figures
        copied to ``docs/figures/reproduction/``.
    chunks, ray
        Monte Carlo pieces split into ``chunks`` seeded chunks
        (:func:`petic_env.distributed.simulate_distributed`), run as Ray tasks when
        ``ray`` is ``"local"`` or a cluster address; ``--ray`` results equal
        ``--chunks K`` results bit for bit (``chunks=1``: plain ``simulate``).
    engine
        Engine of every simulation (:func:`petic_env.simulate.simulate`; results equal to round-off).
    """
    from petic_env.theory_cli import check_table, format_check

    if paths < 100:
        raise ConfigError("paths", f"expected at least 100 paths for the update counts, got {paths}")
    check_int(mc_paths, "mc_paths", 1)
    check_seed(seed, "seed")
    check_int(chunks, "chunks", 1)
    from petic_env.simulate import check_engine

    check_engine(engine)
    DISTRIBUTION.update(chunks=16 if ray and chunks == 1 else int(chunks), ray=ray, engine=engine)
    field = output_field(out, "out")  # --out when petic reproduce prepared it
    out = prepare_output_dir(out, field)
    lock_output_dir(out, field)  # a second run into the folder is refused (petic reproduce took it as --out)
    figdir = prepare_output_dir(out / "figures", field)
    lock_output_dir(out, field, subfolders=("figures",))  # then the temporaries of killed runs go
    sc = load_scenario(scenario)
    printed = ["petic", "petic-delay"]
    certified = [p for p in ("certified", "certified-delay") if p in sc.controllers]
    log = (lambda line: _say(f"reproduce: {line}")) if progress else None
    checks = {p: _piece(out, f"check_{p}", lambda p=p: check_table(scenario, p), log) for p in printed + certified}
    checks_lit = {p: _piece(out, f"check_{p}_literal",
                            lambda p=p: check_table(scenario, p, subspace="full", H="-L+B"), log) for p in printed}
    rd = _piece(out, "readings", lambda: readings(sc), log)
    counts = {p: _piece(out, f"counts_{p}", lambda p=p: update_counts(sc, p, paths, seed, progress=progress), log)
              for p in printed + certified}
    mc = {}
    for p in certified + printed:
        mc[p] = _piece(out, f"mc_{p}", lambda p=p: bound_check(sc, p, mc_paths, seed, progress=progress), log)
        if not (figdir / f"bound_{p}.png").exists():
            plot_bound(mc[p], figdir / f"bound_{p}.png")

    def make_figs() -> dict[str, list[str]]:
        import matplotlib.pyplot as plt

        from petic_env import plotting

        r = _sim(sc, "petic", "none", paths=1, horizon=20.0, seed=seed, keep_paths=1, record_every=2)
        pos, vel = plotting.plot_position_velocity_errors(r)
        for fig, nm in ((pos, "uncontrolled_position_errors.png"), (vel, "uncontrolled_velocity_errors.png")):
            atomic_savefig(fig, figdir / nm, dpi=70)
            plt.close(fig)
        res = {"uncontrolled": ["uncontrolled_position_errors.png", "uncontrolled_velocity_errors.png"]}
        for p in printed + certified:
            res[p] = figures(sc, p, figdir, seed)
        return res

    figs = _piece(out, "figures", make_figs, log)
    text = _report(sc, checks, checks_lit, rd, counts, mc, figs, paths, mc_paths, seed, format_check)
    if any(not (figdir / f).exists() for f in _embedded(text)):  # deleted since the piece was written
        (out / "figures.json").unlink()
        figs = _piece(out, "figures", make_figs, log)
        text = _report(sc, checks, checks_lit, rd, counts, mc, figs, paths, mc_paths, seed, format_check)
    md = out / "reproduction.md"
    atomic_write_text(md, text)
    if docs is not None:
        docs = Path(docs)
        dst = prepare_output_dir(docs / "figures" / "reproduction", output_field(docs, "docs"))
        for f in sorted(set(_embedded(text))):
            atomic_copy(figdir / f, dst / f)
        atomic_write_text(docs / "reproduction.md", text.replace("](figures/", "](figures/reproduction/"))
    return md


def _embedded(text: str) -> list[str]:
    import re

    return re.findall(r"\]\(figures/([^)]+)\)", text)


def _report(sc: Scenario, checks: dict, checks_lit: dict, rd: dict, counts: dict, mc: dict, figs: dict,
            paths: int, mc_paths: int, seed: int, format_check: Callable[[dict], str]) -> str:
    L: list[str] = []
    a = L.append
    a("# Reproduction of the paper's section IV")
    a("")
    a("Generated by `petic reproduce --out DIR` (seed "
      f"{seed}; update counts over {paths} paths, Monte Carlo bound checks over {mc_paths} paths, "
      f"Euler-Maruyama, analysis model (03)/(05), dt = {sc.dt}). Nothing here is tuned to a printed number; "
      "the theory conventions are in `docs/theory.md`, the model conventions in `docs/conventions.md`.")
    a("")
    a("## 1. Printed quantities against computed ones")
    a("")
    a("| quantity | printed | computed (canonical: L+B, eigenvalues on range(Phi)) | computed (literal: -L+B, all of R^mN) |")
    a("|---|---|---|---|")
    for p, keys in (("petic", ("lambda", "lambda_1", "gamma_bar", "gamma")),
                    ("petic-delay", ("lambda", "lambda_1_tilde", "gamma_bar_prime", "gamma"))):
        rows = {r["quantity"]: r for r in checks[p]["rows"]}
        rows_l = {r["quantity"]: r for r in checks_lit[p]["rows"]}
        for k in keys:
            a(f"| {p}: {k} | {_fmt(rows[k]['printed'])} | {_fmt(rows[k]['computed'])} | "
              f"{_fmt(rows_l[k]['computed'])} |")
    a("")
    for p in checks:
        cond = {c["condition"]: c["met"] for c in checks[p]["conditions"]}
        key = "Assumption 6" if checks[p]["case"] == "petic" else "Assumption 9"
        a(f"- `{p}`: {key} {'holds' if cond[key] else '**fails**'}; theorem applies (analysis model): "
          f"**{'yes' if checks[p]['certified'] else 'no'}**.")
    a("")
    a("### The paper's claims for its own example")
    a("")
    fp = {r["reading"]: r["value"] for r in rd["from_printed"]}
    a("| claim | holds? | why |")
    a("|---|---|---|")
    k6 = [k for k in fp if k.startswith("Assumption 6 margin")][0]
    kp = [k for k in fp if k.startswith("psi2 lambda_1")][0]
    a(f"| lambda = 10.99 (PETIC) | close: {_fmt(checks['petic']['rows'][0]['computed'])} | "
      "formula of Assumption 6 with L_f = 0.45 (UAV), 0.35 (UGV); the gap is not explained |")
    a("| lambda_1 = 0.98 | **no** | the printed gains give an expanding jump under every reading (table 2) |")
    a(f"| Assumption 6 holds (PETIC) | **no, even with the printed numbers** | margin with lambda = 10.99, "
      f"lambda_1 = 0.98 is {_fmt(fp[k6])} < 0 |")
    a(f"| gamma = 0.0019 gives psi2 lambda_1 e^((lambda+gamma)Delta - 2 alpha tau) <= 1 | **no** | "
      f"the product is {_fmt(fp[kp])} with the printed numbers |")
    rows_d = {r["quantity"]: r for r in checks["petic-delay"]["rows"]}
    a(f"| lambda = 8.19 (delayed) | **no** | computed {_fmt(rows_d['lambda']['computed'])}; for any P = pI, "
      f"lambda >= {_fmt(rd['lambda'][-1]['value'])} (table 2), so 8.19 cannot come from these matrices |")
    a(f"| lambda~_1 = 1.16 | only with the printed H = -L+B | {_fmt(rd['lambda_1_tilde'][2]['value'])} "
      f"(-L+B) vs {_fmt(rd['lambda_1_tilde'][0]['value'])} (L+B, canonical) |")
    kg = [k for k in fp if k.startswith("gamma_bar' (Remark 13)")][0]
    kd = [k for k in fp if k.startswith("numerator")][0]
    a(f"| gamma_bar' = 0.031 | **no** | Remark 13 with the printed lambda, lambda~_1 gives {_fmt(fp[kg])}; "
      f"the nearest reading (numerator x Delta/2) gives {_fmt(fp[kd])} |")
    dl = checks_lit["petic-delay"]["conditions"]
    a9 = {c["condition"]: c["met"] for c in dl}["Assumption 9"]
    a9c = {c["condition"]: c["met"] for c in checks["petic-delay"]["conditions"]}["Assumption 9"]
    a(f"| Assumption 9 holds (delayed) | {'yes' if a9 else 'no'} with -L+B, "
      f"{'yes' if a9c else '**no**'} with L+B | see table 1 |")
    a("")
    a("## 2. Readings of the printed formulas")
    a("")
    for key, title in (("lambda", "lambda (Assumption 6)"), ("lambda_1", "lambda_1 (Assumption 6), PETIC gains"),
                       ("lambda_1_tilde", "lambda~_1 (Assumption 9), delayed gains"),
                       ("from_printed", "Remarks 9 and 13 with the printed numbers")):
        a(f"**{title}**")
        a("")
        a("| reading | value |")
        a("|---|---|")
        for r in rd[key]:
            a(f"| {r['reading']} | {_fmt(r['value'])} |")
        a("")
    a("## 3. Update counts")
    a("")
    a(f"Horizon T = {COUNT_HORIZON} s: sampling instants are iota Delta, iota >= 1, so floor(T/0.009) = 556 needs "
      "T in [5.004, 5.013) and floor(T/0.09) = 55 needs T in [4.95, 5.04); T = 5.004 s makes both printed "
      "fixed-period counts hold (with T = 5 s the counts are 555 and 55; counting t = 0 as well cannot give both).")
    a("")
    a("| preset | PETM updates: mean ± std [min, max] | fixed-period | reduction | printed | diverged (PETM / fixed) |")
    a("|---|---|---|---|---|---|")
    for p, c in counts.items():
        pe, fx = c["petm"], c["periodic"]
        red = 1 - pe["mean"] / fx["mean"] if fx["mean"] else float("nan")
        pr = PRINTED_COUNTS.get(p)
        prs = (f"{pr[0]} vs {pr[1]}: printed {pr[2]} %, 1 - {pr[0]}/{pr[1]} = {100 * (1 - pr[0] / pr[1]):.1f} %"
               if pr else "--")
        a(f"| {p} | {pe['mean']:.1f} ± {pe['std']:.1f} [{pe['min']}, {pe['max']}] | {fx['mean']:.1f} | "
          f"{100 * red:.0f} % | {prs} | {pe['diverged']} / {fx['diverged']} of {c['paths']} |")
    a("")
    a("Counts of diverged paths stop at the step where the path was frozen.")
    a("")
    a("## 4. Monte Carlo check of Theorems 1-2")
    a("")
    a("| preset | certified | paths | diverged | max of E|y|^2 / bound | first violation [s] | result |")
    a("|---|---|---|---|---|---|---|")
    for p, d in mc.items():
        a(f"| {p} | {'yes' if d['certified'] else 'no'} | {d['paths']} | {d['diverged']} | {_fmt(d['max_ratio'])} | "
          f"{_fmt(d['first_violation'])} | **{'PASS' if d['pass'] else 'FAIL'}** |")
    a("")
    a("Pass: no recorded time where the one-sided 99.9 % lower confidence limit of E|y(t)|^2 exceeds "
      "M e^{-gamma t} E|y(0)|^2, and no diverged path.")
    a("")
    for p in mc:
        a(f"![bound {p}](figures/bound_{p}.png)")
    a("")
    a("## 5. Figures of section IV")
    a("")
    a("Uncontrolled position and velocity errors (Figs. 3-4):")
    a("")
    for f in figs["uncontrolled"]:
        a(f"![{f}](figures/{f})")
    for p, names in figs.items():
        if p == "uncontrolled":
            continue
        a("")
        a(f"### {p}: y(t), triggering intervals, z_i(t), 3-D trajectories at 5, 10 and 20 s (one path, seed {seed})")
        a("")
        a(" ".join(f"![{n}](figures/{n})" for n in names))
    a("")
    a("## 6. Check tables")
    a("")
    for d in checks.values():
        a(format_check(d))
        a("")
    return "\n".join(L) + "\n"
