"""train/stats.py: the normalised score on a synthetic table, and rliable's aggregates against direct formulas."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rliable")

from scipy import stats as sps  # noqa: E402

from train import stats  # noqa: E402


def _entry(family, returns, seed=-1, method=None, mode=""):
    r = np.asarray(returns, float)
    return {"family": family, "method": method or family, "view": "trigger", "train_seed": seed, "eval_mode": mode,
            "episode_seed": np.arange(100, 100 + r.size), "return": r}


def test_normalised_scores_are_zero_at_no_control_and_one_at_the_best_petm():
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


def test_aggregate_matches_the_iqm_and_mean_and_its_interval_covers_them():
    rng = np.random.default_rng(1)
    s = rng.normal(0.6, 0.2, size=(5, 40))
    agg = stats.aggregate({"m": s}, reps=500)["m"]
    assert agg["IQM"][0] == pytest.approx(sps.trim_mean(s.ravel(), 0.25))
    assert agg["mean"][0] == pytest.approx(s.mean())
    for k in ("IQM", "mean"):
        p, lo, hi = agg[k]
        assert lo <= p <= hi and hi - lo < 0.2
    assert stats.aggregate({"m": s}, reps=500) == stats.aggregate({"m": s}, reps=500)  # seeded bootstrap


def test_probability_of_improvement_and_profiles():
    x = np.full((5, 10), 2.0)
    y = np.ones((1, 10))
    poi = stats.probability_of_improvement({"x": x, "y": y}, [("x", "y"), ("y", "x"), ("x", "x")], reps=200)
    assert poi["x,y"][0] == 1.0 and poi["y,x"][0] == 0.0 and poi["x,x"][0] == 0.5
    taus = [0.0, 1.5, 2.5]
    points, cis = stats.performance_profiles({"x": x, "y": np.ones((5, 10))}, taus, reps=100)
    np.testing.assert_allclose(points["x"], [1.0, 1.0, 0.0])
    np.testing.assert_allclose(points["y"], [1.0, 0.0, 0.0])
    assert cis["x"].shape == (2, 3)
