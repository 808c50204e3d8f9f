"""Statistics over training seeds, as the RL community reports them (Agarwal et al., *Deep RL at the edge of the
statistical precipice*, 2021), through the ``rliable`` library: interquartile mean (IQM) and mean with stratified
bootstrap confidence intervals (rliable's ``StratifiedBootstrap``, as :func:`rliable.library.get_interval_estimates`
uses it, seeded: :func:`interval_estimates`), performance profiles (score distributions,
:func:`rliable.library.run_score_deviation`) and the probability of improvement
(:func:`rliable.metrics.probability_of_improvement`).

**Normalised score** (:func:`normalised_scores`), per training seed and held-out episode :math:`e`:

.. math:: s_e = \\frac{R_e - R_e^{\\text{none}}}{R_e^{\\text{PETM}} - R_e^{\\text{none}}}

with :math:`R_e` the policy's return on episode :math:`e` (the comparison's reward, the same for every policy),
:math:`R^{\\text{none}}` the return of no control and :math:`R^{\\text{PETM}}` that of the best analytic PETM (the
PETM policy of the reference preset, sweep or margin line, with the highest mean return) on the same episode: 0 is
no control, 1 the best PETM. Each learned method is a matrix ``(seeds, episodes)``; rliable's stratified
bootstrap resamples seeds within each episode ("task"). Analytic policies are deterministic, one run each; they
keep their per-episode Student-t intervals (:func:`train.evaluation.summarize`).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["PETM_FAMILIES_EXCLUDED", "aggregate", "best_petm", "interval_estimates", "normalised_scores", "performance_profiles",
           "probability_of_improvement"]

#: families never used as the normalisation's PETM (the printed preset diverges)
PETM_FAMILIES_EXCLUDED = ("(printed)",)
#: seed of the bootstrap resampling (a seeded ``RandomState`` per call: no global state)
BOOTSTRAP_SEED = 0


def _is_reference_petm(family: str) -> bool:
    return family.startswith("PETM") and not any(x in family for x in PETM_FAMILIES_EXCLUDED)


def best_petm(table: dict[str, dict[str, Any]], metric: str = "return") -> str | None:
    """The analytic PETM policy (reference preset: sweep or margin line) with the highest mean ``metric``."""
    best, val = None, -math.inf
    for name, t in table.items():
        if t["train_seed"] < 0 and _is_reference_petm(t["family"]):
            v = float(np.mean(t[metric]))
            if math.isfinite(v) and v > val:
                best, val = name, v
    return best


def normalised_scores(table: dict[str, dict[str, Any]], metric: str = "return"
                      ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """``{method: (seeds, episodes)}`` normalised scores of every learned method (module docstring), and what they
    were normalised with (``best_petm``, ``no_control``, ``episodes``; ``"PETM (best)"`` is added as a method of
    identical runs, its scores all 1).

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


def interval_estimates(score_dict: dict[str, Any], func: Any, reps: int = 2000, size: float = 0.95,
                       seed: int = BOOTSTRAP_SEED) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """:func:`rliable.library.get_interval_estimates` (percentile intervals of ``func`` under the stratified bootstrap
    over runs) with resampling from ``np.random.default_rng(seed)`` (:func:`_seeded_classes`): the same intervals
    on every call, no global state."""
    strat, indep = _seeded_classes()
    points, intervals = {}, {}
    for key, scores in score_dict.items():
        # keyed by the method's name: adding or removing another method leaves this one's interval as it is
        gen = np.random.default_rng([seed, zlib.crc32(str(key).encode("utf-8"))])
        if isinstance(scores, np.ndarray):
            bs = strat(scores, seed=gen)
            points[key] = func(scores)
        else:
            bs = indep(*scores, seed=gen)
            points[key] = func(*scores)
        intervals[key] = bs.conf_int(func, reps=reps, size=size, method="percentile")
    return points, intervals


def _finite(scores: np.ndarray) -> np.ndarray:
    """NaN scores (an episode where the best PETM and no control tie: a zero span) count as 0, no better than no
    control; infinite scores are kept as they are (rliable's IQM trims them; the mean reports them)."""
    return np.where(np.isnan(scores), 0.0, scores)


def aggregate(scores: dict[str, np.ndarray], reps: int = 2000) -> dict[str, dict[str, tuple[float, float, float]]]:
    """IQM and mean of each method's scores with 95 % stratified bootstrap intervals (rliable):
    ``{method: {"IQM": (point, low, high), "mean": ...}}``."""
    from rliable import metrics

    def func(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])

    data = {m: _finite(s) for m, s in scores.items()}
    points, intervals = interval_estimates(data, func, reps=reps)
    out = {}
    for m in data:
        p, ci = points[m], intervals[m]
        out[m] = {"IQM": (float(p[0]), float(ci[0, 0]), float(ci[1, 0])),
                  "mean": (float(p[1]), float(ci[0, 1]), float(ci[1, 1]))}
    return out


def performance_profiles(scores: dict[str, np.ndarray], taus: Sequence[float], reps: int = 2000
                         ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Score distributions (fraction of runs x episodes with score above each :math:`\\tau`, rliable's
    :func:`~rliable.library.run_score_deviation`, what :func:`~rliable.library.create_performance_profile`
    computes) with 95 % stratified bootstrap intervals (:func:`interval_estimates`: seeded, where
    ``create_performance_profile`` resamples from the global ``np.random``)."""
    from rliable import library as rly

    tau = np.asarray(taus, dtype=float)
    data = {m: _finite(s) for m, s in scores.items()}

    def profile(x: np.ndarray) -> np.ndarray:
        return np.array([rly.run_score_deviation(x, t) for t in tau])

    return interval_estimates(data, profile, reps=reps)


def probability_of_improvement(scores: dict[str, np.ndarray], pairs: Sequence[tuple[str, str]], reps: int = 2000
                               ) -> dict[str, tuple[float, float, float]]:
    """:math:`P(X > Y)` for each pair ``(X, Y)`` of methods with a 95 % stratified bootstrap interval (rliable);
    keys ``"X,Y"``. A method with one run (an analytic policy: all runs identical) is repeated to the other's
    count; methods with several runs keep their own counts (rliable's independent bootstrap takes unequal
    counts)."""
    from rliable import metrics

    data = {}
    for x, y in pairs:
        sx, sy = _finite(scores[x]), _finite(scores[y])
        n = max(sx.shape[0], sy.shape[0])
        if sx.shape[0] == 1:
            sx = np.repeat(sx, n, axis=0)
        if sy.shape[0] == 1:
            sy = np.repeat(sy, n, axis=0)
        data[f"{x},{y}"] = (sx, sy)
    if not data:
        return {}
    points, cis = interval_estimates(data, metrics.probability_of_improvement, reps=reps)
    return {k: (float(np.ravel(points[k])[0]), float(np.ravel(cis[k])[0]), float(np.ravel(cis[k])[1]))
            for k in data}
