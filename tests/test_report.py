"""train/report.py: the aims' verdicts on synthetic tables (known comparators and reductions)."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from train.report import aims  # noqa: E402


def _row(family, messages, integral, converged=1.0, seed=-1, mode="", certified=True, n=4):
    return {"family": family, "method": family, "view": "trigger", "train_seed": seed, "eval_mode": mode,
            "episode_seed": np.arange(n), "messages": np.full(n, float(messages)),
            "sq_integral": np.full(n, float(integral)), "converged": np.full(n, float(converged)),
            "certified_rate": np.full(n, 5.0 if certified else np.nan)}


def test_aim_a_uses_the_cheapest_certified_petm_at_least_as_large_an_integral():
    table = {
        "cert cheap": _row("PETM margin line", 500, 100.0),
        "cert dear": _row("PETM margin line", 2000, 20.0),
        "empirical": _row("PETM certified sweep", 100, 300.0, certified=False),  # not a certified comparator
        "safe good (mode)": _row("PPO x safe", 300, 19.0, seed=1, mode="mode"),    # vs "cert cheap": 40 % fewer
        "safe bad (mode)": _row("PPO x safe", 400, 90.0, seed=2, mode="mode"),     # vs "cert cheap": 20 % fewer
        "safe unconverged": _row("PPO x safe", 10, 10.0, converged=0.75, seed=3, mode="mode"),
        "free (mode)": _row("PPO x", 10, 10.0, seed=1, mode="mode"),               # not a candidate of (a)
    }
    a = aims(table)["a"]
    c = a["candidates"]
    assert set(c) == {"safe good (mode)", "safe bad (mode)", "safe unconverged"} and a["pool"] == 2
    # both certified PETMs have an integral at least as large: the cheaper one is the comparator
    assert c["safe good (mode)"]["comparator"] == "cert cheap"
    assert c["safe good (mode)"]["reduction"] == pytest.approx(0.4) and c["safe good (mode)"]["met"]
    assert c["safe good (mode)"]["front"] is None  # no certified PETM as accurate
    assert c["safe bad (mode)"]["comparator"] == "cert cheap" and not c["safe bad (mode)"]["met"]
    assert c["safe bad (mode)"]["reduction"] == pytest.approx(0.2)
    assert not c["safe unconverged"]["met"]  # 75 % converged: (a) asks for all
    assert a["met"]


def test_aim_b_needs_the_mode_99_percent_and_half_the_messages():
    table = {
        "petm 10": _row("PETM certified sweep", 300, 240.0, certified=False, n=100),
        "petm 1": _row("PETM certified sweep", 4400, 20.0, n=100),
        "printed": _row("PETM petic (printed)", 1, 1e20, certified=False, n=100),  # never a comparator
        "free (mode)": _row("PPO x", 149, 200.0, converged=0.99, seed=1, mode="mode", n=100),
        "free (sampled)": _row("PPO x", 1, 1.0, seed=1, mode="sampled", n=100),   # sampled: not a candidate
        "above all (mode)": _row("PPO y", 1, 500.0, seed=1, mode="mode", n=100),  # no comparator as inaccurate
    }
    b = aims(table)["b"]
    c = b["candidates"]
    assert set(c) == {"free (mode)", "above all (mode)"}
    assert c["free (mode)"]["comparator"] == "petm 10" and c["free (mode)"]["met"]
    assert c["free (mode)"]["front"] == "petm 1"  # the cheapest at least as accurate, for information
    assert c["above all (mode)"]["comparator"] is None and not c["above all (mode)"]["met"]
    assert math.isnan(c["above all (mode)"]["reduction"])
    table["free (mode)"]["messages"][:] = 151.0  # 49.7 % fewer: not enough
    assert not aims(table)["b"]["met"]


def test_front_messages_interpolates_the_pareto_front_in_log_log():
    from train.report import front_messages

    pts = [(10.0, 1000.0), (100.0, 100.0), (50.0, 5000.0)]  # (50, 5000) is dominated by (10, 1000)
    assert front_messages(pts, 10.0) == pytest.approx(1000.0)
    assert front_messages(pts, 100.0) == pytest.approx(100.0)
    # log-log linear between the two front points: m = 1000 * (i / 10) ** -1
    assert front_messages(pts, 31.622776601683793) == pytest.approx(1000.0 / 10 ** 0.5)
    assert front_messages(pts, 50.0) == pytest.approx(200.0)  # the dominated point is ignored
    assert math.isnan(front_messages(pts, 5.0)) and math.isnan(front_messages(pts, 200.0))  # no extrapolation
    assert math.isnan(front_messages([], 1.0))


def test_second_reading_reports_but_does_not_decide_the_aim():
    table = {
        "cert cheap": _row("PETM margin line", 500, 100.0),
        "cert dear": _row("PETM margin line", 2000, 10.0),
        # 600 messages at 50: the strict comparator ("cert cheap") sends fewer, the front at 50 sends
        # 2000 * 5 ** (ln(1/4) / ln 10) = 2000 * 5 ** -0.60206 = 757.9 -> 20.8 % fewer: not met either way
        "safe mid (mode)": _row("PPO x safe", 600, 50.0, seed=1, mode="mode"),
        # 300 messages at 20: strict 40 % fewer than "cert cheap" (met); the front at 20 sends 1319.5 (77 %)
        "safe low (mode)": _row("PPO x safe", 300, 20.0, seed=2, mode="mode"),
    }
    a = aims(table)["a"]
    mid, low = a["candidates"]["safe mid (mode)"], a["candidates"]["safe low (mode)"]
    assert mid["interp_messages"] == pytest.approx(2000 * 5 ** (math.log(0.25) / math.log(10)))
    assert not mid["met"] and not mid["interp_met"]
    assert low["met"] and low["interp_met"] and low["interp_reduction"] == pytest.approx(
        1 - 300 / (2000 * 2 ** (math.log(0.25) / math.log(10))))
    table["safe low (mode)"]["messages"][:] = 450.0  # 10 % fewer than "cert cheap", 66 % below the front
    a = aims(table)["a"]
    assert not a["met"] and a["interp_met"]
