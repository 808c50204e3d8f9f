"""``kill -9`` at random moments: the rerun of ``petic compare`` and ``petic reproduce`` gives the table of an
uninterrupted run.

Each command first runs uninterrupted twice (the two tables must agree; the second run's wall time is
``T``). Then, for each of
``KILL_POINTS`` kill moments drawn from a seeded generator in ``(0, T)``, a fresh output folder gets a
run that is killed with SIGKILL at that moment and a rerun of the same command to the end; the final
table (``summary.md`` and ``episodes.csv``; ``reproduction.md`` and every piece) must equal the
reference byte for byte. A last round kills the same folder several times in a row before finishing.

The commands run in a small configuration (seconds each, documented in ``docs/training.md``):
``petic compare`` with one PPO run of 8192 timesteps in four checkpointed segments, 6 held-out episodes
of 0.45 s and short sweeps; ``petic reproduce --paths 100 --mc-paths 200``. Slow (minutes):
``pytest -m slow tests/test_kill_resume.py``.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

KILL_POINTS = 10
SEED = 19

COMPARE = ["compare", "--learn-views", "agent_trigger", "--seeds", "1", "--total-timesteps", "8192",
           "--num-envs", "2", "--eval-episodes", "6", "--psi2-sweep", "1.0", "1.3", "--period-sweep", "1", "3",
           "--no-shared", "--controller", "petic-delay", "--horizon", "0.45", "--no-progress"]
REPRODUCE = ["reproduce", "--paths", "100", "--mc-paths", "200", "--no-progress"]


def _cmd(args: list[str], out: Path) -> list[str]:
    return [sys.executable, "-m", "petic_env.cli", *args, "--out", str(out)]


def _run(args: list[str], out: Path) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(_cmd(args, out), capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    return time.perf_counter() - t0


def _kill_at(args: list[str], out: Path, delay: float) -> int | None:
    """Start the command, SIGKILL it after ``delay`` seconds; its exit code if it finished first."""
    proc = subprocess.Popen(_cmd(args, out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        return proc.wait(timeout=delay)
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        return None


def _table(out: Path, command: str) -> dict[str, bytes]:
    if command == "compare":
        names = ["summary.md", "episodes.csv"]
    else:
        names = ["reproduction.md", *sorted(p.name for p in out.glob("*.json"))]
    return {n: (out / n).read_bytes() for n in names}


def _state(out: Path, command: str) -> str:
    """What a killed run left: checkpoints, finished model, evaluated policies; or pieces."""
    if command == "compare":
        ckpts = len(list(out.glob("runs/*/checkpoints/model_*_steps.zip")))
        model = any(out.glob("runs/*/model.zip"))
        csv = out / "episodes.csv"
        rows = max(0, len(csv.read_text().splitlines()) - 1) if csv.exists() else 0
        return f"{ckpts} checkpoints, model {'yes' if model else 'no'}, {rows} CSV rows"
    return f"{len(list(out.glob('*.json')))} pieces"


@pytest.mark.parametrize("command", ["compare", "reproduce"])
def test_sigkill_at_random_moments_then_rerun_gives_the_same_table(tmp_path, command, capsys):
    args = COMPARE if command == "compare" else REPRODUCE
    _run(args, tmp_path / "reference0")  # compiles and caches what the runs need
    T = _run(args, tmp_path / "reference")  # the length of a warm run: where the kills are drawn
    expected = _table(tmp_path / "reference", command)
    assert _table(tmp_path / "reference0", command) == expected  # two uninterrupted runs agree
    rng = np.random.default_rng(SEED)
    delays = np.sort(rng.uniform(0.05 * T, 0.95 * T, KILL_POINTS))
    report = []
    for k, delay in enumerate(delays):
        out = tmp_path / f"kill{k}"
        finished = _kill_at(args, out, float(delay)) is not None
        state = _state(out, command)
        t_rerun = _run(args, out)
        assert _table(out, command) == expected, f"kill at {delay:.1f} s ({state}): the rerun's table differs"
        report.append(f"{delay:.1f}s{' (finished first)' if finished else ''} [{state}] -> rerun {t_rerun:.1f}s")
        shutil.rmtree(out)
    # several kills of the same folder, then the end
    out = tmp_path / "chain"
    for delay in rng.uniform(0.2 * T, 0.6 * T, 3):
        _kill_at(args, out, float(delay))
    _run(args, out)
    assert _table(out, command) == expected
    with capsys.disabled():
        print(f"\n{command}: uninterrupted {T:.1f} s; kills: " + "; ".join(report))
