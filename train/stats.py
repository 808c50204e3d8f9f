"""Statistics over training seeds, as the RL community reports them (Agarwal et al., *Deep RL at the edge of the
statistical precipice*, 2021), through the ``rliable`` library: interquartile mean (IQM), mean and optimality gap
with stratified bootstrap confidence intervals over **runs** (:func:`aggregate`; rliable's ``StratifiedBootstrap``
as :func:`rliable.library.get_interval_estimates` uses it, seeded: :func:`interval_estimates`), performance
profiles (score distributions, :func:`rliable.library.run_score_deviation`) and the probability of improvement
(:func:`rliable.metrics.probability_of_improvement`).

**Normalised score** (:func:`normalised_scores`), per training seed and held-out episode :math:`e`:

.. math:: s_e = \\frac{R_e - R_e^{\\text{none}}}{R_e^{\\text{PETM}} - R_e^{\\text{none}}}

with :math:`R_e` the policy's return on episode :math:`e` (the comparison's reward, the same for every policy),
:math:`R^{\\text{none}}` the return of no control and :math:`R^{\\text{PETM}}` that of the best analytic PETM (the
PETM policy of the reference preset, sweep or margin line, with the highest mean return) on the same episode: 0 is
no control, 1 the best PETM.

**One training seed is one run.** The held-out episodes of a run are repeated measurements of that run, not
independent tasks: :func:`per_run_scores` averages them within the run first, giving one score per run (a
``(runs,)`` vector for the one task of a comparison, or a ``(runs, tasks)`` matrix when several tasks are
aggregated). rliable's bootstrap then resamples runs (within each task: its strata). Treating the episodes of a
``(seeds, episodes)`` matrix as rliable's tasks (what this module did before) resamples seeds independently per
episode, which averages the seed-to-seed spread away: its nominal 95 % interval of the mean covers the
population mean far less often (``tests/test_stats.py`` measures it on 5 synthetic runs of 100 episodes). :func:`aggregate` and
:func:`probability_of_improvement` therefore take per-run scores only and refuse a matrix unless ``tasks=True``.

**Small-sample correction.** A percentile bootstrap over :math:`n` runs is too narrow for small :math:`n`: for the
mean it is, to first order, :math:`\\hat\\mu \\pm z\\,\\hat\\sigma_{\\text{boot}}` with :math:`\\hat\\sigma_{\\text{boot}}
= s\\sqrt{(n-1)/n}/\\sqrt{n}`, where the Student-t interval is :math:`\\hat\\mu \\pm t_{n-1}\\,s/\\sqrt{n}`: for normal
runs it covers :math:`P(|T_{n-1}| < z\\sqrt{(n-1)/n})`, 85 % for a nominal 95 % with 5 runs. With ``expand=True`` (the default) both half-widths of the percentile
interval are scaled by :func:`small_sample_factor` :math:`c_n = \\sqrt{n/(n-1)}\\;t_{n-1,(1+\\text{size})/2} /
z_{(1+\\text{size})/2}` (1.58 for 5 runs at 95 %), which gives the Student-t interval for the mean of normal runs
and keeps the bootstrap's asymmetry. Applying the same factor to the other statistics follows the expanded
percentile interval of Hesterberg (*What teachers should know about the bootstrap*, The American Statistician,
2015), who widens the percentile level by it instead (which needs quantiles far in the tails of a few thousand
resamples). Intervals of
bounded statistics are clipped to their range. One run gives no interval (``nan`` bounds); several runs that all agree
(an analytic policy repeated) a zero-width one.

Analytic policies are deterministic, one run each; they keep their per-episode Student-t intervals
(:func:`train.evaluation.summarize`).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from petic_env.errors import ConfigError

__all__ = ["AGGREGATE_METRICS", "PETM_FAMILIES_EXCLUDED", "aggregate", "best_petm", "interval_estimates",
           "normalised_scores", "per_run_scores", "performance_profiles", "probability_of_improvement",
           "small_sample_factor"]

#: families never used as the normalisation's PETM (the printed preset diverges)
PETM_FAMILIES_EXCLUDED = ("(printed)",)
#: seed of the bootstrap resampling (a seeded generator per call: no global state)
BOOTSTRAP_SEED = 0
#: the statistics :func:`aggregate` reports, in this order, and the range each is clipped to
AGGREGATE_METRICS: dict[str, tuple[float, float]] = {"IQM": (-math.inf, math.inf), "mean": (-math.inf, math.inf),
                                                     "optimality gap": (0.0, math.inf)}


def _is_reference_petm(family: str) -> bool:
    return family.startswith("PETM") and not any(x in family for x in PETM_FAMILIES_EXCLUDED)


def best_petm(table: dict[str, dict[str, Any]], metric: str = "return") -> str | None:
    """The analytic PETM policy with the highest mean ``metric``.

    Parameters
    ----------
    table : dict of str to dict
        The comparison's table (``train.compare``): per policy, its ``family``, ``train_seed`` and metrics.
    metric : str, optional
        The column compared (default ``"return"``).

    Returns
    -------
    str or None
        The row name of the best PETM of the reference preset (sweep or margin line), ``None`` without one.
    """
    best, val = None, -math.inf
    for name, t in table.items():
        if t["train_seed"] < 0 and _is_reference_petm(t["family"]):
            v = float(np.mean(t[metric]))
            if math.isfinite(v) and v > val:
                best, val = name, v
    return best


def normalised_scores(table: dict[str, dict[str, Any]], metric: str = "return"
                      ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Normalised scores (module docstring) of every learned method, per run and held-out episode.

    Parameters
    ----------
    table : dict of str to dict
        The comparison's table (``train.compare``).
    metric : str, optional
        The column normalised (default ``"return"``).

    Returns
    -------
    scores : dict of str to ndarray
        ``{method: (runs, episodes)}``, runs ordered by training seed and episodes by episode seed;
        ``"PETM (best)"`` is added as a method of identical runs, its scores all 1. These are **episode-level**
        scores: average them within each run (:func:`per_run_scores`) before :func:`aggregate` or
        :func:`probability_of_improvement`.
    info : dict
        What they were normalised with: ``best_petm``, ``no_control``, ``episodes``.

    Raises
    ------
    ValueError
        Without a ``no control`` policy or an analytic PETM in ``table``.
    """
    none = next((n for n, t in table.items() if t["family"] == "no control"), None)
    best = best_petm(table, metric)
    if none is None or best is None:
        raise ValueError("normalised scores need the 'no control' policy and an analytic PETM in the table")

    def by_episode(name: str) -> np.ndarray:
        t = table[name]
        order = np.argsort(t["episode_seed"], kind="stable")
        return np.asarray(t[metric], dtype=float)[order]

    r0, r1 = by_episode(none), by_episode(best)
    span = r1 - r0
    span = np.where(np.abs(span) > 0, span, np.nan)
    groups: dict[str, list[tuple[int, np.ndarray]]] = {}
    for name, t in table.items():
        if t["train_seed"] >= 0:
            groups.setdefault(t["method"], []).append((t["train_seed"], (by_episode(name) - r0) / span))
    scores = {m: np.stack([s for _, s in sorted(rows, key=lambda r: r[0])]) for m, rows in groups.items()}
    n_runs = max((s.shape[0] for s in scores.values()), default=1)
    scores["PETM (best)"] = np.ones((n_runs, r0.size))
    return scores, {"best_petm": best, "no_control": none, "episodes": int(r0.size)}


def _finite(scores: np.ndarray) -> np.ndarray:
    """NaN episode scores (an episode where the best PETM and no control tie: a zero span) count as 0, no better
    than no control; infinite scores are kept as they are."""
    return np.where(np.isnan(scores), 0.0, scores)


def per_run_scores(episode_scores: np.ndarray | Sequence[Any], name: str = "episode_scores") -> np.ndarray:
    """One score per run: the mean of each run's episode scores.

    Parameters
    ----------
    episode_scores : array_like
        ``(runs, episodes)`` (one task) or ``(runs, tasks, episodes)``; NaN episode scores count as 0
        (:func:`_finite`).
    name : str, optional
        The argument's name in error messages.

    Returns
    -------
    ndarray
        ``(runs,)`` or ``(runs, tasks)``: the input of :func:`aggregate` and :func:`probability_of_improvement`.

    Raises
    ------
    ConfigError
        If ``episode_scores`` is not 2- or 3-dimensional or has no run or no episode.
    """
    s = np.asarray(episode_scores, dtype=float)
    if s.ndim not in (2, 3):
        raise ConfigError(name, f"expected episode scores of shape (runs, episodes) or (runs, tasks, episodes), got "
                                f"shape {s.shape}")
    if s.shape[0] == 0 or s.shape[-1] == 0:
        raise ConfigError(name, f"needs at least one run and one episode, got shape {s.shape}")
    return np.mean(_finite(s), axis=-1)


def small_sample_factor(n: int, size: float = 0.95) -> float:
    """The factor that widens a percentile bootstrap interval over ``n`` runs (module docstring).

    Parameters
    ----------
    n : int
        Runs (per task).
    size : float, optional
        The interval's nominal coverage.

    Returns
    -------
    float
        :math:`\\sqrt{n/(n-1)}\\,t_{n-1,(1+\\text{size})/2}/z_{(1+\\text{size})/2}`; ``nan`` for ``n < 2``.
    """
    from scipy import stats as sps

    if n < 2:
        return math.nan
    q = 0.5 * (1.0 + size)
    return float(math.sqrt(n / (n - 1)) * sps.t.ppf(q, n - 1) / sps.norm.ppf(q))


def _seeded_classes() -> tuple[type, type]:
    """rliable's ``StratifiedBootstrap`` and ``StratifiedIndependentBootstrap`` drawing their resampling indices from
    the bootstrap's own generator: rliable 1.2 draws them from NumPy's global ``np.random`` and ignores its
    ``random_state`` argument (so its intervals change from call to call and it advances the global state)."""
    from rliable import library as rly

    class SeededStratifiedBootstrap(rly.StratifiedBootstrap):
        def update_indices(self) -> tuple[np.ndarray, ...]:
            indices = self._generator.choice(self._num_items, self._args_shape, replace=True)
            if self._task_bootstrap:
                task = self._generator.choice(self._num_tasks, self._strata_indices[0].shape, replace=True)
                return (indices, task, *self._strata_indices[1:])
            return (indices, *self._strata_indices)

    class SeededStratifiedIndependentBootstrap(rly.StratifiedIndependentBootstrap):
        def _get_indices(self, num_runs: int, array_shape: tuple[int, ...], strata_indices: Any) -> tuple:
            indices = self._generator.choice(num_runs, array_shape, replace=True)
            return (indices, *strata_indices)

    return SeededStratifiedBootstrap, SeededStratifiedIndependentBootstrap


def interval_estimates(score_dict: Mapping[str, Any], func: Callable[..., Any], reps: int = 2000, size: float = 0.95,
                       seed: int = BOOTSTRAP_SEED) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """:func:`rliable.library.get_interval_estimates`, seeded: percentile intervals of ``func`` under the stratified
    bootstrap over runs (axis 0; the other axes are strata), without a small-sample correction.

    Parameters
    ----------
    score_dict : mapping of str to ndarray or tuple of ndarray
        ``(runs, ...)`` arrays (rliable's ``StratifiedBootstrap``), or tuples of them, resampled independently
        (``StratifiedIndependentBootstrap``: a ``func`` of several arrays).
    func : callable
        The statistic: an array (or a tuple of arrays) to a scalar or an array.
    reps : int, optional
        Bootstrap resamples.
    size : float, optional
        The intervals' nominal coverage.
    seed : int, optional
        Resampling comes from ``np.random.default_rng([seed, crc32(key)])`` (:func:`_seeded_classes`): the same
        intervals on every call, no global state, and a key's interval does not depend on the other keys.

    Returns
    -------
    points : dict of str to ndarray
        ``func`` of each key's data.
    intervals : dict of str to ndarray
        ``(2, ...)``: lower and upper bounds.
    """
    strat, indep = _seeded_classes()
    points, intervals = {}, {}
    for key, scores in score_dict.items():
        gen = np.random.default_rng([seed, zlib.crc32(str(key).encode("utf-8"))])
        if isinstance(scores, np.ndarray):
            bs = strat(scores, seed=gen)
            points[key] = func(scores)
        else:
            bs = indep(*scores, seed=gen)
            points[key] = func(*scores)
        intervals[key] = bs.conf_int(func, reps=reps, size=size, method="percentile")
    return points, intervals


def _run_matrices(run_scores: Mapping[str, Any], name: str, tasks: bool) -> dict[str, np.ndarray]:
    """Per-run scores as rliable's ``(runs, tasks)`` matrices, checked: one score per run (``tasks=False``: a
    ``(runs,)`` vector) or per run and task (``tasks=True``: a ``(runs, tasks)`` matrix), at least one run, no NaN.
    """
    if not isinstance(run_scores, Mapping):
        raise ConfigError(name, f"expected a mapping {{method: per-run scores}}, got {type(run_scores).__name__}")
    out = {}
    for key, v in run_scores.items():
        field = f"{name}[{key!r}]"
        s = np.asarray(v, dtype=float)
        if not tasks and s.ndim != 1:
            hint = (" (a (runs, episodes) matrix? average each run's episodes first: train.stats.per_run_scores; "
                    "a (runs, tasks) matrix of per-run task scores needs tasks=True)" if s.ndim == 2 else "")
            raise ConfigError(field, f"expected one score per training run, shape (runs,), got shape {s.shape}{hint}")
        if tasks and s.ndim != 2:
            raise ConfigError(field, f"with tasks=True, expected per-run task scores of shape (runs, tasks), got "
                                     f"shape {s.shape}")
        if s.size == 0:
            raise ConfigError(field, f"needs at least one run (and task), got shape {s.shape}")
        if np.isnan(s).any():
            raise ConfigError(field, "per-run scores must not be NaN")
        out[key] = s.reshape(s.shape[0], -1)
    return out


def _widen(point: np.ndarray, ci: np.ndarray, n: int, size: float, constant: bool, expand: bool,
           bounds: tuple[float, float] | np.ndarray = (-math.inf, math.inf)) -> np.ndarray:
    """The percentile interval ``ci`` (``(2, ...)``) around ``point``, widened by :func:`small_sample_factor` when
    ``expand`` (it then always contains the point), clipped to ``bounds``; ``nan`` from one run, zero width when
    several runs all agree (``constant``)."""
    p = np.asarray(point, dtype=float)
    ci = np.asarray(ci, dtype=float)
    if n < 2:
        return np.full_like(ci, np.nan)
    if constant:
        return np.stack([p, p])
    if expand:
        c = small_sample_factor(n, size)
        ci = np.stack([p - c * np.maximum(p - ci[0], 0.0), p + c * np.maximum(ci[1] - p, 0.0)])
    lo, hi = (np.asarray(b, dtype=float) for b in bounds)
    return np.clip(ci, lo, hi)


def _constant(*arrays: np.ndarray) -> bool:
    """Whether every run of every array has the same scores (per task): nothing for a bootstrap to resample."""
    return all(bool(np.all(a == a[:1])) for a in arrays)


def aggregate(run_scores: Mapping[str, Any], reps: int = 2000, *, size: float = 0.95, seed: int = BOOTSTRAP_SEED,
              tasks: bool = False, expand: bool = True, metrics: Sequence[str] = tuple(AGGREGATE_METRICS)
              ) -> dict[str, dict[str, tuple[float, float, float]]]:
    """IQM, mean and optimality gap of each method's per-run scores with stratified bootstrap intervals over runs.

    Parameters
    ----------
    run_scores : mapping of str to array_like
        ``{method: (runs,)}``: one score per training run (episodes already averaged within the run:
        :func:`per_run_scores`); with ``tasks=True``, ``{method: (runs, tasks)}``. A ``(runs, episodes)`` matrix
        is refused unless ``tasks=True`` claims its columns are tasks.
    reps : int, optional
        Bootstrap resamples (rliable's stratified bootstrap over runs, within each task).
    size : float, optional
        The intervals' nominal coverage.
    seed : int, optional
        The resampling's seed (:func:`interval_estimates`).
    tasks : bool, optional
        Whether the scores are ``(runs, tasks)`` matrices.
    expand : bool, optional
        Widen the percentile intervals by :func:`small_sample_factor` (module docstring); ``False`` gives
        rliable's plain percentile intervals.
    metrics : sequence of str, optional
        Which of :data:`AGGREGATE_METRICS` to compute (rliable's ``aggregate_iqm``, ``aggregate_mean``,
        ``aggregate_optimality_gap`` with threshold 1, the best PETM).

    Returns
    -------
    dict
        ``{method: {metric: (point, low, high)}}``.

    Raises
    ------
    ConfigError
        On scores of the wrong shape (naming the method), NaN scores, or an unknown metric.
    """
    from rliable import metrics as rm

    fns = {"IQM": rm.aggregate_iqm, "mean": rm.aggregate_mean, "optimality gap": rm.aggregate_optimality_gap}
    names = list(metrics)
    bad = [m for m in names if m not in fns]
    if bad or not names:
        raise ConfigError("metrics", f"expected some of {list(fns)}, got {names}")
    data = _run_matrices(run_scores, "run_scores", tasks)

    def func(x: np.ndarray) -> np.ndarray:
        return np.array([fns[m](x) for m in names], dtype=float)

    points, intervals = interval_estimates(data, func, reps=reps, size=size, seed=seed)
    bounds = np.array([AGGREGATE_METRICS[m] for m in names]).T
    out = {}
    for key, s in data.items():
        p = points[key]
        ci = _widen(p, intervals[key], s.shape[0], size, _constant(s), expand, bounds)
        out[key] = {m: (float(p[i]), float(ci[0, i]), float(ci[1, i])) for i, m in enumerate(names)}
    return out


def performance_profiles(episode_scores: Mapping[str, Any], taus: Sequence[float], reps: int = 2000, *,
                         size: float = 0.95, seed: int = BOOTSTRAP_SEED, expand: bool = True
                         ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Score distributions: the fraction of episode scores above each :math:`\\tau`, with bootstrap bands over runs.

    Each run's profile (the fraction of its episodes above :math:`\\tau`, rliable's
    :func:`~rliable.library.run_score_deviation` of the run) is one observation; the profile is their mean over
    runs (with as many episodes per run, rliable's ``run_score_deviation`` of the whole matrix) and its band the
    stratified bootstrap over runs, one stratum per :math:`\\tau` (pointwise intervals, as
    :func:`~rliable.library.create_performance_profile`), widened as in :func:`aggregate` and clipped to [0, 1].

    Parameters
    ----------
    episode_scores : mapping of str to array_like
        ``{method: (runs, episodes)}`` normalised scores (:func:`normalised_scores`); NaN counts as 0.
    taus : sequence of float
        The thresholds.
    reps, size, seed, expand
        As in :func:`aggregate`.

    Returns
    -------
    points : dict of str to ndarray
        ``(len(taus),)`` per method.
    intervals : dict of str to ndarray
        ``(2, len(taus))`` per method.

    Raises
    ------
    ConfigError
        If a method's scores are not a ``(runs, episodes)`` matrix.
    """
    from rliable import library as rly

    tau = np.asarray(taus, dtype=float).ravel()
    prof = {}
    for key, v in episode_scores.items():
        field = f"episode_scores[{key!r}]"
        s = np.asarray(v, dtype=float)
        if s.ndim != 2 or s.size == 0:
            raise ConfigError(field, f"expected episode scores of shape (runs, episodes), got shape {s.shape}")
        s = _finite(s)
        prof[key] = np.array([[rly.run_score_deviation(run, t) for t in tau] for run in s]).reshape(s.shape[0], -1)
    points, intervals = interval_estimates(prof, lambda x: np.mean(x, axis=0), reps=reps, size=size, seed=seed)
    cis = {k: _widen(points[k], intervals[k], p.shape[0], size, _constant(p), expand, (0.0, 1.0))
           for k, p in prof.items()}
    return points, cis


def probability_of_improvement(run_scores: Mapping[str, Any], pairs: Sequence[tuple[str, str]], reps: int = 2000, *,
                               size: float = 0.95, seed: int = BOOTSTRAP_SEED, tasks: bool = False,
                               expand: bool = True) -> dict[str, tuple[float, float, float]]:
    """:math:`P(X > Y)` for each pair ``(X, Y)`` of methods, with a stratified bootstrap interval over runs.

    rliable's :func:`~rliable.metrics.probability_of_improvement` (the Mann-Whitney statistic of the runs of X
    against those of Y, per task, averaged over tasks) with rliable's independent stratified bootstrap (each
    method's runs resampled on their own: counts may differ), widened as in :func:`aggregate` (with the smaller
    run count) and clipped to [0, 1].

    Parameters
    ----------
    run_scores : mapping of str to array_like
        Per-run scores, as in :func:`aggregate`. A method with one run (an analytic policy: all runs identical)
        is repeated to the other's count.
    pairs : sequence of (str, str)
        The pairs ``(X, Y)``.
    reps, size, seed, tasks, expand
        As in :func:`aggregate`.

    Returns
    -------
    dict
        ``{"X,Y": (point, low, high)}``.

    Raises
    ------
    ConfigError
        On scores of the wrong shape, NaN scores, a pair naming an unknown method, or methods with different
        numbers of tasks.
    """
    from rliable import metrics as rm

    used = {m for pair in pairs for m in pair}
    missing = sorted(used - set(run_scores))
    if missing:
        raise ConfigError("pairs", f"names methods not in run_scores: {missing}")
    all_data = _run_matrices({m: run_scores[m] for m in run_scores if m in used}, "run_scores", tasks)
    data, runs = {}, {}
    for x, y in pairs:
        sx, sy = all_data[x], all_data[y]
        if sx.shape[1] != sy.shape[1]:
            raise ConfigError("pairs", f"{x!r} has {sx.shape[1]} tasks and {y!r} {sy.shape[1]}")
        n = max(sx.shape[0], sy.shape[0])
        if sx.shape[0] == 1:
            sx = np.repeat(sx, n, axis=0)
        if sy.shape[0] == 1:
            sy = np.repeat(sy, n, axis=0)
        data[f"{x},{y}"] = (sx, sy)
        runs[f"{x},{y}"] = min(all_data[x].shape[0] if all_data[x].shape[0] > 1 else n,
                               all_data[y].shape[0] if all_data[y].shape[0] > 1 else n)
    if not data:
        return {}
    points, cis = interval_estimates(data, rm.probability_of_improvement, reps=reps, size=size, seed=seed)
    out = {}
    for k, (sx, sy) in data.items():
        p = np.ravel(points[k])[:1]
        ci = _widen(p, np.asarray(cis[k], dtype=float).reshape(2, 1), runs[k], size, _constant(sx, sy), expand,
                    (0.0, 1.0))
        out[k] = (float(p[0]), float(ci[0, 0]), float(ci[1, 0]))
    return out
