"""train/stats.py: the normalised score on a synthetic table, rliable's aggregates against direct formulas, the
shape contract (one score per training run) and the coverage of the bootstrap interval of the mean."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rliable")

from rliable import metrics as rm  # noqa: E402
from scipy import stats as sps  # noqa: E402

from petic_env.errors import ConfigError  # noqa: E402
from train import stats  # noqa: E402


def _entry(family: str, returns: Any, seed: int = -1, method: str | None = None, mode: str = "") -> dict[str, Any]:
    r = np.asarray(returns, float)
    return {"family": family, "method": method or family, "view": "trigger", "train_seed": seed, "eval_mode": mode,
            "episode_seed": np.arange(100, 100 + r.size), "return": r}


def test_normalised_scores_are_zero_at_no_control_and_one_at_the_best_petm() -> None:
    none = [-10.0, -20.0, -30.0]
    table = {
        "no control": _entry("no control", none),
        "PETM a": _entry("PETM certified", [0.0, 0.0, 0.0]),
        "PETM b": _entry("PETM certified", [10.0, 20.0, -30.0]),   # mean 0: a is the best by mean return
        "PETM printed": _entry("PETM petic (printed)", [1e9, 1e9, 1e9]),  # never the reference
        "l s1 (mode)": _entry("PPO x", [-5.0, 0.0, 30.0], seed=1, method="PPO x (mode)", mode="mode"),
        "l s2 (mode)": _entry("PPO x", [-10.0, -20.0, -30.0], seed=2, method="PPO x (mode)", mode="mode"),
    }
    scores, info = stats.normalised_scores(table)
    assert info["best_petm"] == "PETM a" and info["no_control"] == "no control"
    np.testing.assert_allclose(scores["PPO x (mode)"], [[0.5, 1.0, 2.0], [0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(scores["PETM (best)"], np.ones((2, 3)))
    # episodes are matched by seed, whatever the row order
    table["l s1 (mode)"]["episode_seed"] = table["l s1 (mode)"]["episode_seed"][::-1]
    table["l s1 (mode)"]["return"] = table["l s1 (mode)"]["return"][::-1]
    np.testing.assert_allclose(stats.normalised_scores(table)[0]["PPO x (mode)"][0], [0.5, 1.0, 2.0])
    with pytest.raises(ValueError):
        stats.normalised_scores({"l": table["l s1 (mode)"]})


def test_per_run_scores_average_episodes_within_each_run() -> None:
    ep = np.array([[0.0, 1.0, np.nan], [2.0, 2.0, 2.0]])  # NaN (a zero span) counts as 0
    np.testing.assert_allclose(stats.per_run_scores(ep), [1 / 3, 2.0])
    np.testing.assert_allclose(stats.per_run_scores(np.ones((4, 3, 7))), np.ones((4, 3)))  # (runs, tasks, episodes)
    for bad in (np.ones(5), np.ones((0, 3)), np.ones((3, 0))):
        with pytest.raises(ConfigError, match="^episode_scores: "):
            stats.per_run_scores(bad)


def test_aggregate_matches_rliable_metrics_on_per_run_scores() -> None:
    rng = np.random.default_rng(1)
    ep = rng.normal(0.6, 0.2, size=(5, 40))
    runs = stats.per_run_scores(ep)
    before = np.random.get_state()  # noqa: NPY002 (read only: checks that the bootstrap leaves it alone)
    agg = stats.aggregate({"m": runs}, reps=500)["m"]
    after = np.random.get_state()  # noqa: NPY002
    assert np.array_equal(before[1], after[1]) and before[2:] == after[2:]
    assert agg["IQM"][0] == pytest.approx(sps.trim_mean(runs, 0.25))
    assert agg["mean"][0] == pytest.approx(ep.mean())
    assert agg["optimality gap"][0] == pytest.approx(np.mean(1.0 - np.minimum(runs, 1.0)))
    for k in stats.AGGREGATE_METRICS:
        p, lo, hi = agg[k]
        assert lo <= p <= hi
    assert stats.aggregate({"m": runs}, reps=500) == stats.aggregate({"m": runs}, reps=500)  # seeded bootstrap
    # the small-sample expansion: the plain percentile interval's half-widths times c_5 (1.58 at 95 %)
    c = stats.small_sample_factor(5)
    assert c == pytest.approx(math.sqrt(5 / 4) * sps.t.ppf(0.975, 4) / sps.norm.ppf(0.975))
    plain = stats.aggregate({"m": runs}, reps=500, expand=False)["m"]["mean"]
    p, lo, hi = agg["mean"]
    assert (p - lo, hi - p) == pytest.approx((c * (p - plain[1]), c * (plain[2] - p)))
    # several tasks: a (runs, tasks) matrix, IQM over all runs and tasks, mean of the task means
    mat = rng.normal(0.5, 0.3, size=(5, 3))
    agg_t = stats.aggregate({"m": mat}, reps=200, tasks=True)["m"]
    assert agg_t["IQM"][0] == pytest.approx(sps.trim_mean(mat.ravel(), 0.25))
    assert agg_t["mean"][0] == pytest.approx(mat.mean())
    # identical runs (an analytic policy): a zero-width interval; one run of a learned method: none
    assert stats.aggregate({"PETM": np.ones(5)}, reps=50)["PETM"]["mean"] == (1.0, 1.0, 1.0)
    _, lo, hi = stats.aggregate({"one": [0.3]}, reps=50)["one"]["mean"]
    assert math.isnan(lo) and math.isnan(hi)


def test_a_runs_by_episodes_matrix_is_refused_where_per_run_scores_are_expected() -> None:
    ep = np.random.default_rng(2).normal(size=(5, 100))
    with pytest.raises(ConfigError, match=r"^run_scores\['m'\]: .*shape \(runs,\), got shape \(5, 100\).*"
                                          r"per_run_scores.*tasks=True") as err:
        stats.aggregate({"m": ep}, reps=10)
    assert err.value.field == "run_scores['m']"
    with pytest.raises(ConfigError, match=r"^run_scores\['x'\]: .*got shape \(5, 100\)"):
        stats.probability_of_improvement({"x": ep, "y": np.ones(5)}, [("x", "y")], reps=10)
    with pytest.raises(ConfigError, match=r"^run_scores\['m'\]: with tasks=True"):
        stats.aggregate({"m": np.ones(5)}, reps=10, tasks=True)
    with pytest.raises(ConfigError, match=r"^run_scores\['m'\]: .*NaN"):
        stats.aggregate({"m": [0.1, np.nan]}, reps=10)
    with pytest.raises(ConfigError, match="^metrics: "):
        stats.aggregate({"m": np.ones(5)}, reps=10, metrics=("median",))
    with pytest.raises(ConfigError, match="^pairs: "):
        stats.probability_of_improvement({"x": np.ones(5)}, [("x", "z")], reps=10)
    with pytest.raises(ConfigError, match=r"^episode_scores\['m'\]: "):
        stats.performance_profiles({"m": np.ones(5)}, [0.5], reps=10)
    # the way through: average the episodes within each run first
    agg = stats.aggregate({"m": stats.per_run_scores(ep)}, reps=50)["m"]
    assert agg["mean"][0] == pytest.approx(ep.mean())


def test_probability_of_improvement_and_profiles() -> None:
    x = np.full(5, 2.0)
    y = np.ones(1)
    poi = stats.probability_of_improvement({"x": x, "y": y}, [("x", "y"), ("y", "x"), ("x", "x")], reps=200)
    assert poi["x,y"] == (1.0, 1.0, 1.0) and poi["y,x"] == (0.0, 0.0, 0.0) and poi["x,x"][0] == 0.5
    rng = np.random.default_rng(3)
    a, b = rng.normal(1.0, 0.1, 6), rng.normal(0.0, 0.1, 4)  # unequal run counts
    p, lo, hi = stats.probability_of_improvement({"a": a, "b": b}, [("a", "b")], reps=200)["a,b"]
    assert p == pytest.approx(rm.probability_of_improvement(a[:, None], b[:, None])) == 1.0
    assert 0.0 <= lo <= p <= hi <= 1.0
    taus = [0.0, 1.5, 2.5]
    ep_x = np.full((5, 10), 2.0)
    ep_y = np.concatenate([np.ones((5, 5)), np.full((5, 5), 2.0)], axis=1)
    ep_y[0] = 1.0
    points, cis = stats.performance_profiles({"x": ep_x, "y": ep_y}, taus, reps=100)
    np.testing.assert_allclose(points["x"], [1.0, 1.0, 0.0])
    # the mean over runs of each run's fraction above tau: rliable's run_score_deviation of the whole matrix
    np.testing.assert_allclose(points["y"], [1.0, np.mean(ep_y > 1.5), 0.0])
    assert cis["x"].shape == (2, 3) and np.all((cis["y"] >= 0) & (cis["y"] <= 1))
    assert cis["y"][0, 1] < points["y"][1] < cis["y"][1, 1]


# ---------------------------------------------------------------------- coverage of the interval of the mean
#: the synthetic experiment: RUNS training runs whose true levels are drawn from N(LEVEL, LEVEL_SD^2), EPISODES
#: held-out episodes each with N(0, EPISODE_SD^2) noise around the run's level
RUNS, EPISODES, LEVEL, LEVEL_SD, EPISODE_SD = 5, 100, 0.6, 0.2, 0.3
#: nominal coverage, bound the coverage must reach, and independent repeats (derivation in _coverage_bound)
NOMINAL, REQUIRED = 0.95, 0.90
#: bootstrap resamples per interval in these tests (the report uses ``--bootstrap-reps``, 2000 by default): 500
#: for the corrected interval, 200 for the misuse, whose failure is far beyond Monte-Carlo noise
REPS, REPS_MISUSE = 500, 200


def _coverage_bound(nominal: float = NOMINAL, required: float = REQUIRED, z: float = 3.0) -> tuple[int, float]:
    """The repeats and the pass bound of the coverage checks.

    An interval that covers with probability ``nominal`` hits the truth in ``K ~ Binomial(R, nominal)`` of ``R``
    independent repeats: the observed coverage ``K / R`` has standard error ``se(R) = sqrt(nominal (1 - nominal) /
    R)``. The bound is ``nominal - z se(R)`` with ``z = 3``, so a correct interval fails with probability about
    0.1 % (the normal approximation's one-sided 3-sigma tail), and ``R`` is the smallest multiple of 10 for which
    that bound is at least ``required``: ``R >= z^2 nominal (1 - nominal) / (nominal - required)^2``, i.e.
    ``R >= 9 * 0.0475 / 0.0025 = 171``: ``R = 180`` and the bound ``0.95 - 3 * 0.01624 = 0.9013``.
    """
    r = math.ceil(z * z * nominal * (1 - nominal) / (nominal - required) ** 2 / 10) * 10
    return r, nominal - z * math.sqrt(nominal * (1 - nominal) / r)


def _coverage(interval: Any, seed: int) -> tuple[float, float, int]:
    """Coverage and mean width of ``interval(episode_scores, rep) -> (low, high)`` for the mean over
    :func:`_coverage_bound`'s repeats of the synthetic experiment, drawn from ``np.random.default_rng(seed)``.
    The truth is LEVEL: the expected score of a new training run, what an interval over training seeds is for."""
    repeats, _ = _coverage_bound()
    rng = np.random.default_rng(seed)
    hits, widths = 0, []
    for rep in range(repeats):
        levels = rng.normal(LEVEL, LEVEL_SD, RUNS)
        episodes = levels[:, None] + rng.normal(0.0, EPISODE_SD, (RUNS, EPISODES))
        lo, hi = interval(episodes, rep)
        hits += int(lo <= LEVEL <= hi)
        widths.append(hi - lo)
    return hits / repeats, float(np.mean(widths)), repeats


def _per_run_interval(episodes: np.ndarray, rep: int) -> tuple[float, float]:
    _, lo, hi = stats.aggregate({"m": stats.per_run_scores(episodes)}, reps=REPS, seed=rep,
                                metrics=("mean",))["m"]["mean"]
    return lo, hi


def _episodes_as_tasks_interval(episodes: np.ndarray, rep: int) -> tuple[float, float]:
    """The old misuse: the (runs, episodes) matrix handed to rliable's stratified bootstrap as (runs, tasks)."""
    _, ci = stats.interval_estimates({"m": episodes}, rm.aggregate_mean, reps=REPS_MISUSE, seed=rep)
    lo, hi = np.ravel(ci["m"])
    return float(lo), float(hi)


def test_coverage_of_the_interval_of_the_mean_over_runs() -> None:
    """The 95 % interval of the mean over 5 runs (episodes averaged within each run, rliable's stratified
    bootstrap over runs with the small-sample expansion, :data:`REPS` resamples) covers the population mean in at
    least :func:`_coverage_bound`'s bound of its repeats."""
    repeats, bound = _coverage_bound()
    assert REQUIRED <= bound < NOMINAL and repeats == 180
    cov, width, _ = _coverage(_per_run_interval, seed=20240)
    assert cov >= bound, f"coverage {cov:.3f} < {bound:.4f} over {repeats} repeats (mean width {width:.3f})"


def test_coverage_check_fails_for_episodes_treated_as_tasks() -> None:
    """The same check on the old misuse (episodes as rliable's tasks: seeds resampled per episode) fails: its
    interval ignores the spread of the run levels."""
    _, bound = _coverage_bound()
    cov, width, repeats = _coverage(_episodes_as_tasks_interval, seed=20240)
    se = math.sqrt(cov * (1 - cov) / repeats)
    assert cov + 3 * se < bound, f"coverage {cov:.3f} (mean width {width:.3f}) would pass the check"
