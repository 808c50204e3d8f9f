"""The paper's figures for a simulation result (section IV, Figs. 3-8).

Every function takes a :class:`~petic_env.simulate.SimulationResult` and
returns a matplotlib ``Figure``; :func:`write_figures` saves the set a
``petic simulate --plot DIR`` run produces. The non-interactive ``Agg``
backend is used unless another one is already active.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import matplotlib

if matplotlib.get_backend().lower() not in ("agg", "module://matplotlib_inline.backend_inline"):
    matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from petic_env.simulate import SimulationResult  # noqa: E402

__all__ = [
    "plot_errors",
    "plot_mean_square",
    "plot_position_velocity_errors",
    "plot_trajectories_3d",
    "plot_trigger_intervals",
    "plot_virtual_state",
    "write_figures",
]


def plot_virtual_state(result: SimulationResult, path: int = 0) -> Figure:
    """Every component of :math:`y(t)` of one path (Figs. 5a, 7a)."""
    fig, ax = plt.subplots(figsize=(6, 3.6), layout="constrained")
    y = result.y[path]  # (T, N, m)
    for i, name in enumerate(result.agent_names):
        for c in range(y.shape[2]):
            ax.plot(result.times, y[:, i, c], lw=0.8, label=f"$y_{{{i + 1},{c + 1}}}$ ({name})" if c == 0 else None)
    ax.set(xlabel="t [s]", ylabel="$y(t)$", title=f"Virtual state, {result.meta.get('trigger', '')} "
           f"({result.meta.get('controller', '')})")
    ax.legend(fontsize=7, ncol=2)
    return fig


def plot_trigger_intervals(result: SimulationResult, path: int = 0) -> Figure:
    """Inter-event times :math:`t_{s+1} - t_s` against :math:`t_s` (Figs. 5b, 7b)."""
    fig, ax = plt.subplots(figsize=(6, 3.2), layout="constrained")
    ev = result.event_times(path)
    if ev.size:
        intervals = np.diff(np.concatenate([[0.0], ev]))
        ax.stem(ev, intervals, basefmt=" ", markerfmt=".")
        ax.axhline(result.meta.get("sampling_period", np.nan), color="k", ls=":", lw=0.8,
                   label=r"$\Delta$")
        ax.legend(fontsize=8)
    ax.set(xlabel="$t_s$ [s]", ylabel="$t_{s} - t_{s-1}$ [s]",
           title=f"Triggering intervals: {ev.size} updates")
    return fig


def plot_errors(result: SimulationResult, i: int, path: int = 0) -> Figure:
    """State error :math:`z_i(t)` of follower ``i`` (Figs. 5c-f, 7c-f)."""
    fig, ax = plt.subplots(figsize=(6, 3.2), layout="constrained")
    z = result.z_of(i)[path]  # (T, n_i)
    n = z.shape[1]
    for c in range(n):
        label = (f"position {c + 1}" if c < n // 2 else f"velocity {c - n // 2 + 1}") if n % 2 == 0 else f"{c + 1}"
        ax.plot(result.times, z[:, c], lw=0.9, label=label)
    ax.set(xlabel="t [s]", ylabel=f"$z_{{{i + 1}}}(t)$", title=f"State error of {result.agent_names[i]}")
    ax.legend(fontsize=7, ncol=2)
    return fig


def plot_position_velocity_errors(result: SimulationResult, path: int = 0) -> tuple[Figure, Figure]:
    """Position and velocity errors of all followers (Figs. 3-4, shown there without control)."""
    figs = []
    for part, label in ((0, "Position"), (1, "Velocity")):
        fig, ax = plt.subplots(figsize=(6, 3.4), layout="constrained")
        for i, name in enumerate(result.agent_names):
            z = result.z_of(i)[path]
            h = z.shape[1] // 2
            cols = range(h) if part == 0 else range(h, 2 * h)
            for c in cols:
                ax.plot(result.times, z[:, c], lw=0.8, label=f"{name}[{c - part * h}]")
        ax.set(xlabel="t [s]", ylabel=f"{label.lower()} error", title=f"{label} errors")
        ax.legend(fontsize=6, ncol=3)
        figs.append(fig)
    return figs[0], figs[1]


def plot_trajectories_3d(result: SimulationResult, until: float | None = None, path: int = 0) -> Figure:
    """Positions of leader, UAVs and UGVs (UGVs on the ground plane), Figs. 6 and 8."""
    fig = plt.figure(figsize=(5.5, 4.5), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    sel = result.times <= (until if until is not None else np.inf) + 1e-12
    lead = result.leader[path][sel]
    h0 = lead.shape[1] // 2
    ax.plot(*_pos3(lead, h0), "k--", lw=1.0, label="leader")
    for i, name in enumerate(result.agent_names):
        x = result.x_of(i)[path][sel]
        ax.plot(*_pos3(x, x.shape[1] // 2), lw=1.0, label=name)
        ax.scatter(*[p[-1:] for p in _pos3(x, x.shape[1] // 2)], s=10)
    t_end = result.times[sel][-1]
    ax.set(xlabel="x", ylabel="y", zlabel="z", title=f"Trajectories during {t_end:.3g} s")
    ax.legend(fontsize=7)
    return fig


def _pos3(x: np.ndarray, h: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    zeros = np.zeros(x.shape[0])
    p = [x[:, k] if k < h else zeros for k in range(3)]
    return p[0], p[1], p[2]


def plot_mean_square(result: SimulationResult) -> Figure:
    """Monte Carlo :math:`\\mathbb{E}|y(t)|^2` with a 95 % band (:math:`\\pm 1.96` SE)."""
    fig, ax = plt.subplots(figsize=(6, 3.4), layout="constrained")
    ms, se = result.mean_square, np.nan_to_num(result.mean_square_se)
    ax.semilogy(result.times, ms, lw=1.0, label=r"$\mathbb{E}|y(t)|^2$")
    ax.fill_between(result.times, np.maximum(ms - 1.96 * se, ms * 1e-3), ms + 1.96 * se, alpha=0.3,
                    label="95 % band")
    ax.set(xlabel="t [s]", ylabel=r"$\mathbb{E}|y|^2$",
           title=f"Mean square over {result.meta.get('paths', '?')} paths ({int(result.diverged.sum())} diverged)")
    ax.legend(fontsize=8)
    return fig


def _output_path(out: Path, name: str, field: str = "outdir") -> Path:
    """``out / name`` if ``name`` is a plain file name that stays in ``out``, else a :class:`ConfigError`.

    Defence in depth: the names come from validated scenarios (:data:`~petic_env.errors.NAME_PATTERN`),
    but a :class:`SimulationResult` can be built by hand or read back from a file.
    """
    from petic_env.errors import ConfigError, safe_text

    bad = (not name or name in (".", "..") or "/" in name or "\\" in name or os.sep in name
           or (os.altsep is not None and os.altsep in name) or safe_text(name, None) != name
           or len(name.encode("utf-8", "surrogatepass")) > 255)
    if not bad:
        path = out / name
        bad = path.resolve().parent != out.resolve()
    if bad:
        raise ConfigError(field, f"refusing to write the figure {name!r}: not a plain file name inside {out} "
                          "(names: docs/scenario-format.md); nothing was written")
    return path


def write_figures(result: SimulationResult, outdir: str | Path, prefix: str = "",
                  horizon: float | None = None) -> list[Path]:
    """Save the figure set of one run as PNG files into ``outdir``; returns their paths.

    The 3-D trajectories are drawn until 5, 10 and 20 s (those shorter than the
    run) and until the end. The end is named after the requested ``horizon``
    (default: the run's ``requested_horizon`` if it has one, else its last
    time): the grid has :math:`\\lceil T/dt \\rceil` steps, so it ends at the first
    multiple of ``dt`` at or after :math:`T` (5.001 s for :math:`T = 5` s, ``dt = 0.003``),
    and that run writes ``trajectories_5s.png`` only, drawn to the grid's end.
    Each file is written atomically (a killed run leaves no partial PNG).

    Every file name (``PREFIX``, agent names) is checked before anything is
    drawn or written: a name with a path separator, ``..``, a control or
    bidirectional character, or one that would resolve outside ``outdir``, is a
    :class:`~petic_env.errors.ConfigError` and ``outdir`` is left as it was.
    """
    from petic_env.safeio import atomic_savefig

    out = Path(outdir)
    T_grid = float(result.times[-1])
    dt = float(result.meta.get("dt", 0.0) or 0.0)
    T = float(horizon if horizon is not None else result.meta.get("requested_horizon", T_grid))
    if not T_grid - dt - 1e-9 <= T <= T_grid + 1e-9:  # not this run's horizon: name the grid's end
        T = T_grid
    pos_vel: list[Figure] = []

    def pv(k: int) -> Figure:  # both figures come from one call
        if not pos_vel:
            pos_vel.extend(plot_position_velocity_errors(result))
        return pos_vel[k]

    draw: dict[str, Callable[[], Figure]] = {
        "virtual_state": lambda: plot_virtual_state(result),
        "trigger_intervals": lambda: plot_trigger_intervals(result),
        "mean_square": lambda: plot_mean_square(result),
        "position_errors": lambda: pv(0),
        "velocity_errors": lambda: pv(1),
    }
    for i, name in enumerate(result.agent_names):
        draw[f"error_{name}"] = lambda i=i: plot_errors(result, i)
    for until in [u for u in (5.0, 10.0, 20.0) if u < T - 1e-9]:
        draw[f"trajectories_{until:g}s"] = lambda until=until: plot_trajectories_3d(result, until)
    draw[f"trajectories_{T:g}s"] = lambda: plot_trajectories_3d(result, None)
    paths = [_output_path(out, f"{prefix}{stem}.png") for stem in draw]  # all checked before any is drawn
    out.mkdir(parents=True, exist_ok=True)
    for p, make in zip(paths, draw.values(), strict=True):
        fig = make()
        try:
            atomic_savefig(fig, p, dpi=110)
        finally:
            plt.close(fig)
    return paths
