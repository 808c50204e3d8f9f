"""Smoke tests of the benchmark suite at tiny sizes (the real run is `python -m benchmarks`)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from benchmarks import sim
from benchmarks.harness import alternate
from petic_env import bench_cli


def test_alternate_records_every_round():
    comp = alternate("toy", "units/s", {"a": lambda: 10.0, "b": lambda: 5.0}, repeats=5, log=None)
    assert all(len(v) == 5 for v in comp.rates.values())
    assert comp.median("a") > 0 and comp.round_ratios("a", "b")[0] > 0


def test_alternate_interleaves_slices_and_records_total_work_over_total_time(monkeypatch):
    from benchmarks import harness

    clock = {"t": 0.0}
    monkeypatch.setattr(harness.time, "perf_counter", lambda: clock["t"])
    calls = []
    costs = {"a": iter([1.0, 3.0] * 20), "b": iter([2.0] * 40), "c": iter([0.5] * 40)}

    def contender(name):  # noqa: ANN001, ANN202
        def run():  # noqa: ANN202
            calls.append(name)
            clock["t"] += next(costs[name])
            return 4.0
        return run

    comp = alternate("toy", "units/s", {n: contender(n) for n in "abc"}, repeats=2, warmup=1, log=None, slices=4)
    assert len(calls) == 3 * 3 * 4  # (warm-up + 2 rounds) x 4 slices x 3 contenders
    # every slice runs each contender once, the starting one rotating slice by slice
    slices = [calls[i:i + 3] for i in range(0, len(calls), 3)]
    assert all(sorted(sl) == ["a", "b", "c"] for sl in slices)
    assert [sl[0] for sl in slices[:4]] == ["a", "b", "c", "a"]
    # a round's rate is its total work over its total time (a: 16 units in 1 + 3 + 1 + 3 = 8 s)
    assert comp.rates["a"] == [2.0, 2.0] and comp.rates["b"] == [2.0, 2.0] and comp.rates["c"] == [8.0, 8.0]
    with pytest.raises(ValueError, match="slices"):
        alternate("toy", "units/s", {"a": contender("a")}, repeats=1, log=None, slices=0)


def test_contenders_solve_the_same_problem():
    pb = sim.problem(horizon=0.06)
    ms = {name: fn(pb, 3, 0, **kw) for name, (fn, kw, _cap) in sim.contenders().items()
          if "sdeint" not in name or name.startswith("sdeint")}
    kernel = ms["petic simulate(), fast engine (numba)"]
    # the plain numpy EM draws the same increments in the same order: equal to round-off
    np.testing.assert_allclose(ms["plain batched numpy EM (dense matmul)"], kernel[1:-1], rtol=1e-9)
    np.testing.assert_allclose(ms["petic simulate(), reference engine (numpy)"], kernel, rtol=1e-10)
    np.testing.assert_allclose(ms["petic simulate(), torch engine (cpu)"], kernel, rtol=1e-10)
    for name, v in ms.items():
        assert np.all(np.isfinite(v)), name


def test_quick_report(tmp_path):
    from benchmarks.run import run_all

    text = run_all(quick=True, repeats=1, only={"vector", "noise"}, figures=tmp_path, log=lambda s: None)
    assert "agent-steps per second" in text and "Machine" in text and "Wiener increments" in text


def test_bench_cli_registers():
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command")
    bench_cli.register(sub)
    args = p.parse_args(["bench", "--quick", "--only", "vector", "--repeats", "1"])
    assert args.quick and args.func is not None


def test_ppo_contenders_run_tiny():
    """The three SB3 contenders (batched, DummyVecEnv, zero-cost VecEnv) each collect a tiny rollout."""
    from benchmarks.envs import ppo_runner

    for kind in ("batched", "dummy", "null"):
        assert ppo_runner(kind, 2, "rollout", n_steps=8, iterations=1)() == 16


def test_analysis_text_has_no_control_characters():
    """The closing analysis is a normal string with LaTeX in it: a single backslash before ``a``, ``t``, ``b``,
    ``f`` or ``v`` would turn into a control character in the report (``\\\\alpha`` is right, ``\\alpha`` is BEL).
    Rendered without results, every figure it quotes falls back to ``n/a``."""
    import re

    from benchmarks import run

    text = run.analysis({})
    bad = [(m.start(), repr(text[max(0, m.start() - 30):m.start() + 10]))
           for m in re.finditer(r"[\x00-\x09\x0b-\x1f]", text)]
    assert not bad, bad
    assert "n/a" in text and "{" not in text  # no unformatted placeholder


def test_every_contender_imports_and_runs_on_the_resolved_versions():
    """Each comparison library of the benchmark imports and takes a few steps with the versions pip resolved
    (mpe2 1.2 renamed simple_spread_v3 to simple_spread_v4: `python -m benchmarks` failed on a fresh install)."""
    import importlib

    from benchmarks import envs

    for mod in ("torch", "torchsde", "sdeint", "stable_baselines3", "pettingzoo"):
        importlib.import_module(mod)
    assert envs.mpe_module().__name__ in envs.MPE_CANDIDATES
    assert envs.mpe_stepper("fixed", n_steps=3)() == 3
    assert envs.mpe_stepper("sampled", n_steps=3)() == 3
    assert envs.parallel_stepper("reference", n_steps=3)() == 3
    assert envs.vector_stepper(2, n_steps=2)() == 2 * 2 * 4
    pb = sim.problem(horizon=0.006)
    for name, (fn, kw, _cap) in sim.contenders().items():
        assert np.all(np.isfinite(fn(pb, 2, 0, **kw))), name


def test_benchmarks_run_from_any_directory(tmp_path):
    """`python -m benchmarks` with the repository on the path and `petic bench` work outside the repository
    root; default outputs go to the repository's docs/."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from benchmarks.__main__ import REPO, build_parser

    assert (REPO / "benchmarks" / "__main__.py").is_file()
    args = build_parser().parse_args([])
    assert Path(args.out) == REPO / "docs" / "benchmarks.md"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for cmd in ([sys.executable, "-m", "benchmarks", "--help"],
                [sys.executable, "-m", "petic_env.cli", "bench", "--help"]):
        r = subprocess.run(cmd, cwd=tmp_path, env=env if "benchmarks" in cmd else None, capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0 and "--quick" in r.stdout, (cmd, r.stderr)
    r = subprocess.run([sys.executable, "-m", "petic_env.cli", "bench", "--only", "nope"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--only: unknown section 'nope'" in r.stderr


def test_removed_rows_are_speed_ups_of_before_over_after(tmp_path):
    """Issue 22's side-by-side rows: times compare as after / before, rates as before / after (> 1: the removed
    machinery was faster); without ``--baseline`` the section says it was not measured."""
    from benchmarks import removed
    from benchmarks.run import run_all

    res = {"run (s)": {"before": [1.0, 2.0], "after": [2.0, 2.0], "load": [1.0] * 4, "unit": "s"},
           "train (timesteps/s)": {"before": [300.0, 200.0], "after": [100.0, 100.0], "load": [2.0] * 4,
                                   "unit": "/s"}}
    rows = removed.render_rows(res)
    assert [r[3] for r in rows] == ["1.33x", "2.5x"] and rows[0][5] == "2" and rows[1][6] == "2.0 - 2.0"
    assert removed.table(res).count("\n") == 3
    with pytest.raises(ValueError, match="unknown workload"):
        removed.measure(tmp_path, only=("nope",), log=None)
    text = run_all(quick=True, repeats=1, only={"removed"}, figures=tmp_path, log=lambda s: None)
    assert removed.TITLE in text and "needs `--baseline DIR`" in text


def test_scale_section_quick(tmp_path):
    """Issue 23 item 5: the scale section at tiny sizes (paper N = 4 and fleet-8), its rows and its targets."""
    from benchmarks import scale
    from benchmarks.run import run_all

    run, N = scale.vector_agent_stepper("fleet-8", 2, 40)
    assert N == 8 and run() == 2 * 2 * 8  # max(1, 40 // 16) steps of 2 envs x 8 agents
    run, N = scale.parallel_agent_stepper("paper", 8)
    assert N == 4 and run() == 2 * 4
    md, res = scale.bench_scale(True, 1, log=None)
    rows = res["scale"]["rows"]
    assert {(r[0], r[2], r[3]) for r in rows} >= {("ParallelEnv", 4, 1), ("ParallelEnv", 8, 1),
                                                 ("PeticVectorEnv", 4, 8), ("PeticVectorEnv", 8, 8)}
    assert all(r[4] > 0 for r in rows) and all(r[8] == 1.0 for r in rows if r[2] == 4)
    assert "ratio to N = 4" in md[0] and scale.target_rows(res["scale"]) == []  # quick: no N = 128, 256
    fake = {"rows": [("PeticVectorEnv", "fleet-128", 128, 256, 11e6, 0, 0, 5, 1.0, None, 1.0),
                     ("PeticVectorEnv", "fleet-256", 256, 64, 4e6, 0, 0, 5, 1.0, None, 1.0),
                     ("PeticVectorEnv", "fleet-256", 256, 256, 3e6, 0, 0, 5, 1.0, None, 1.0)]}
    t = scale.target_rows(fake)
    assert [r[3] for r in t] == ["met", "missed"] and "B = 64" in t[1][0]
    text = run_all(quick=True, repeats=1, only={"scale"}, figures=tmp_path, log=lambda s: None)
    assert "Scale: agent-steps per second against the number of followers" in text


def test_startup_times_alternate_each_checkout_and_the_numba_floor():
    """The start-up side by side (issue 22, item 6): one row per checkout and numba's import, every round."""
    from benchmarks import process

    t = process.startup_times({"this checkout": process.REPO}, 2, log=lambda m: None)
    assert list(t) == ["`petic simulate --paths 10`, this checkout", process.NUMBA_FLOOR]
    assert all(len(v) == 2 and all(s > 0 for s in v) for v in t.values())


def test_scale_side_by_side_runs_each_contender_in_its_checkout():
    """``--baseline`` in the scale section (issue 23's own workload beside its commit): one rate per contender
    and round, every rate positive, the baseline first (the ratios' reference)."""
    from benchmarks import scale

    res = scale.scale_vs_baseline(scale.Path(__file__).resolve().parent.parent, 1, log=None, steps=2, per_process=1,
                                  workload=("generated", 4, 2), tasks=(("paper", 2),))
    names = list(res)
    assert names[0].startswith("baseline (") and names[1:] == ["this checkout: generated N = 4, B = 2",
                                                                 "this checkout: paper, B = 2"]
    assert all(len(v) == 1 and v[0] > 0 for v in res.values())
    text = scale.render_vs_baseline(res)
    assert "ratio of the medians to the baseline's" in text and "median of per-round ratios" in text
