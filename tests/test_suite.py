"""The benchmark protocol over the task suite (train/suite.py, ``petic compare --suite``)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from petic_env.errors import ConfigError
from train import suite


@pytest.mark.parametrize("kwargs, field", [
    ({"tasks": "paper,nosuch"}, "tasks"), ({"tasks": "paper,paper"}, "tasks"), ({"tasks": ""}, "tasks"),
    ({"seeds": (1, 1)}, "seeds"), ({"seeds": ()}, "seeds"), ({"lambdas": (0.0,)}, "lambdas"),
    ({"lambdas": (1.0, 1.0)}, "lambdas"), ({"methods": ("ppo-gain",)}, "methods"), ({"methods": ()}, "methods"),
    ({"gamma": 1.5}, "gamma"), ({"transfer": "noisy"}, "transfer"), ({"transfer": "noisy:fleet-32"}, "transfer"),
    ({"transfer": "noisy-2x:noisy"}, "transfer"), ({"tasks": "paper", "transfer": "noisy:noisy-2x"}, "transfer"),
    ({"jobs": 0}, "jobs"),
    ({"total_timesteps": 0}, "total_timesteps"), ({"n_steps": 1}, "n_steps"), ({"eval_episodes": 0}, "eval_episodes"),
])
def test_bad_arguments_name_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError) as err:
        suite.Args(**kwargs)
    assert err.value.field == field


def test_skrl_methods_without_skrl_are_refused_before_any_work(monkeypatch: pytest.MonkeyPatch) -> None:
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "skrl" else real(name, *a))
    with pytest.raises(ConfigError, match=r"mappo-threshold need skrl.*\[skrl\] extra") as err:
        suite.Args(tasks="paper", methods=("ppo-threshold", "mappo-threshold"), transfer="")
    assert err.value.field == "methods"
    assert suite.Args(tasks="paper", methods=("ppo-threshold",), transfer="").methods == ("ppo-threshold",)


def test_command_line_names_the_option() -> None:
    from train.args import parse

    with pytest.raises(ConfigError, match="--tasks"):
        parse(suite.Args, ["--tasks", "papr"])


def test_quick_fills_only_the_fields_left_at_their_defaults() -> None:
    a = suite.Args(quick=True, seeds=(7,))
    assert a.seeds == (7,) and a.lambdas == suite.QUICK["lambdas"] and a.total_timesteps == suite.QUICK["total_timesteps"]
    assert a.methods == suite.QUICK["methods"] and a.transfer_pairs == (("noisy", "noisy-2x"),)
    assert a.out == "results/suite-quick"


def test_error_metric_is_the_steady_state_cost_only_with_persistent_excitation() -> None:
    assert suite.error_metric("paper") == "sq_integral"
    assert suite.error_metric("fleet-32") == "sq_integral"
    assert suite.error_metric("noisy") == "sq_integral_late"
    assert suite.error_metric("lossy-0.1") == "sq_integral_late"


def test_learned_reward_charges_lambda_per_follower() -> None:
    """The reward's message weight is lambda / N, so the summed return is -(int y'Py + lambda messages / N)."""
    kw = suite.learned_env_kwargs("fleet-8", 0.4)
    assert kw == {"task": "fleet-8", "tracking_weight": 1.0, "communication_weight": pytest.approx(0.05)}


def _stat(v: float) -> dict:
    return {"mean": v, "ci95": 0.0, "n": 4}


def _ref_row(task: str, policy: str, setting: str, m: float, e: float) -> dict:
    return {"kind": "eval", "task": task, "policy": policy, "setting": setting,
            "messages_per_follower_per_s": _stat(m), "sq_integral": _stat(e), "sq_integral_late": _stat(e),
            "converged": 4, "diverged": 0, "episodes": 4}


def _learned(task: str, lam: float, seed: int, m: float, e: float) -> dict:
    return {"task": task, "method": "ppo-threshold", "lambda": lam, "seed": seed, "run": f"{task}_{lam}_{seed}",
            "messages_per_follower_per_s": _stat(m), "sq_integral": _stat(e), "sq_integral_late": _stat(e),
            "converged": 4, "diverged": 0, "episodes": 4}


def test_summary_rows_against_a_power_law_front() -> None:
    """Reference points on m = 100 e^-1 (log-log linear, so the interpolated front is exact between them): runs at
    half the front's messages save exactly 50 %, a run beyond the front's error range is counted outside, and the
    learned front (per-lambda means, also on m = 50 e^-1) lies log10(2) below the reference front."""
    errors = [1.0, 2.0, 4.0, 8.0, 16.0]
    refs = {}
    for k, e in enumerate(errors):
        pol = ("petm-tuned", "fixed")[k % 2]
        refs[("eval", "paper", pol, str(k))] = _ref_row("paper", pol, str(k), 100.0 / e, e)
    refs[("eval", "paper", "never", "")] = _ref_row("paper", "never", "", 0.0, 1e5)       # not on a log front
    refs[("eval", "paper", "petm-tuned", "dominated")] = _ref_row("paper", "petm-tuned", "d", 100.0, 10.0)
    refs[("eval", "other", "fixed", "x")] = _ref_row("other", "fixed", "x", 1.0, 1.0)     # another task
    pts = suite.reference_points("paper", refs)
    assert set(pts) == {"petm-tuned", "fixed"} and sum(len(v[0]) for v in pts.values()) == 6
    learned = {}
    for s, e in zip((1, 2, 3), (1.5, 3.0, 6.0), strict=True):    # different errors, each at half the front
        learned[f"a{s}"] = _learned("paper", 0.01, s, 50.0 / e, e)
    for s in (1, 2, 3):                                           # one error per lambda: its mean is on 50 / e
        learned[f"b{s}"] = _learned("paper", 0.1, s, 50.0 / 2.0, 2.0)
        learned[f"c{s}"] = _learned("paper", 1.0, s, 50.0 / 8.0, 8.0)
    learned["d1"] = _learned("paper", 10.0, 1, 50.0 / 100.0, 100.0)  # beyond the front's error range
    args = suite.Args(tasks="paper", seeds=(1, 2, 3), lambdas=(0.01, 0.1, 1.0, 10.0), transfer="")
    rows = suite.summary_rows(args, refs, learned)
    by = {(r["kind"], r.get("lambda")): r for r in rows}
    a = by[("saving", 0.01)]
    assert a["saved"] == pytest.approx(0.5, abs=1e-12) and a["outside"] == 0 and a["runs"] == 3
    assert a["saved_low"] == pytest.approx(0.5, abs=1e-12) and a["saved_high"] == pytest.approx(0.5, abs=1e-12)
    assert by[("saving", 1.0)]["saved"] == pytest.approx(0.5, abs=1e-12)
    d = by[("saving", 10.0)]
    assert d["outside"] == 1 and np.isnan(d["saved"])
    # the learned front of lambda = 0.1, 1 and 10 (means on m = 50/e; 10's beyond the reference's range; 0.01's mean
    # is off the curve, a mean of points on a convex curve, so it is left out here): log10(2) below the reference
    args = suite.Args(tasks="paper", seeds=(1, 2, 3), lambdas=(0.1, 1.0, 10.0), transfer="")
    area = {r["kind"]: r for r in suite.summary_rows(args, refs, learned)}["area"]
    assert area["area"] == pytest.approx(-np.log10(2.0), abs=1e-9)
    assert area["area_range"] == [pytest.approx(2.0), pytest.approx(16.0)]


def test_quick_protocol_runs_and_resumes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A tiny protocol (the paper's task, one seed, one lambda) writes every output; the same command again trains
    and evaluates nothing and writes the same table; other numbers into the same folder are refused by name."""
    out = tmp_path / "suite"
    argv = ["--quick", "--tasks", "paper", "--seeds", "1", "--lambdas", "1", "--total-timesteps", "64",
            "--n-steps", "16", "--tune-episodes", "2", "--eval-episodes", "2", "--transfer", "", "--out", str(out),
            "--methods", "ppo-shared-threshold", "ppo-threshold", "--no-progress"]  # not the default: kept by --quick
    from train import compare

    assert compare.main(["--suite", *argv]) == 0
    summary = (out / "summary.md").read_text()
    assert "| paper | ppo-threshold | 1 | 1 |" in summary and "| paper | ppo-shared-threshold | 1 | 1 |" in summary
    assert (out / "figures" / "front_paper.png").stat().st_size > 0
    assert (out / "figures" / "learning_paper.png").stat().st_size > 0  # 64 steps: no finished episode, said so
    assert "0 of 2 runs finished at least one training episode" in summary
    runs = [json.loads(line)["run"] for line in (out / "learned.jsonl").read_text().splitlines()]
    assert runs == ["ppo-shared-threshold_paper_lam1_s1", "ppo-threshold_paper_lam1_s1"]
    assert all((out / "runs" / r / "model.zip").exists() for r in runs)
    assert "ppo-shared-threshold" in (out / "suite.csv").read_text()

    def refuse(*a: object, **k: object) -> None:
        raise AssertionError("a finished run was trained or evaluated again")

    monkeypatch.setattr(suite, "_train_job", refuse)
    monkeypatch.setattr(suite, "evaluate_run", refuse)
    docs = tmp_path / "docs"
    assert suite.main([*argv, "--docs", str(docs)]) == 0  # --docs changes no number: the rerun is allowed
    assert (out / "summary.md").read_text() == summary
    timing = json.loads((out / "timing.json").read_text())
    assert len(timing["invocations"]) == 2 and timing["total_seconds"] > 0
    page = (docs / "results.md").read_text()
    assert "| paper | ppo-threshold | 1 |" in page and "| paper | ppo-shared-threshold | 1 |" in page
    assert "## Verdicts" in page and "**paper, ppo-threshold**" in page and "Wall time: " in page
    assert (docs / "figures" / "suite" / "suite-front_paper.png").stat().st_size > 0
    assert (docs / "figures" / "suite" / "suite-learning_paper.png").stat().st_size > 0
    assert "ppo-shared-threshold" in (docs / "results" / "suite-summary.csv").read_text()
    assert "| paper | ppo-threshold | 1 | 1 |" in (docs / "results-appendix.md").read_text()
    from train import results_page

    hand = "Written by hand: kept."
    (docs / "results.md").write_text(page.replace("(No reading written yet.)", hand))
    results_page.write_results_page([out], docs)
    assert hand in (docs / "results.md").read_text()
    bad = [a if a != "64" else "65" for a in argv]
    assert suite.main(bad) == 2  # a usage error: the message names total_timesteps


def test_results_page_verdict_reads_the_interval() -> None:
    from train.results_page import verdict

    row = {"saved": 0.3, "saved_low": 0.1, "saved_high": 0.5}
    assert verdict(row) == "fewer messages"
    assert verdict({**row, "saved_low": -0.1}) == "not resolved"
    assert verdict({"saved": -0.3, "saved_low": -0.5, "saved_high": -0.1}) == "more messages"
    assert verdict({"saved": 0.3, "saved_low": math.nan, "saved_high": math.nan}).startswith("no interval")
    assert verdict({"saved": math.nan, "saved_low": math.nan, "saved_high": math.nan}) == "outside the front's range"


def test_results_page_aggregates_runs_within_tasks_and_leaves_out_tasks_with_runs_outside() -> None:
    """rliable's mean over tasks of the per-run savings equals the plain mean of the (runs, tasks) matrix, and a
    task with a run outside the front's range is named, not averaged."""
    from train.results_page import SuiteRun, aggregate_over_tasks

    rng = np.random.default_rng(3)
    a = rng.normal(0.2, 0.05, 5)
    b = rng.normal(-0.1, 0.05, 5)
    rows = [{"kind": "saving", "task": t, "method": "ppo-threshold", "lambda": 0.1, "runs": 5, "per_run": list(v)}
            for t, v in (("paper", a), ("noisy", b), ("fleet-32", [0.1, math.nan, 0.2, 0.3, 0.1]))]
    run = SuiteRun(Path("x"), suite.Args(tasks="paper,noisy,fleet-32", lambdas=(0.1,), transfer=""), {}, {}, rows)
    (line,) = aggregate_over_tasks(run)
    mean = float(np.mean(np.concatenate([a, b])))
    assert f"mean {100 * mean:+.0f} %" in line and "over paper, noisy" in line and "left out" in line
    assert "fleet-32" in line.split("left out")[1]
