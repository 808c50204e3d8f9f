"""Issue 22: what the removed low-level machinery paid on the workloads a user runs, end to end.

The single-env scalar loops (``_env1`` of ``envs/kernel.py``), the generated lane loops (``envs/fused.py``), the
MXCSR flush (``fpenv.py``, ``flush_subnormals``) and the polynomial sine (``laws/primitives.py: sin_fast``) were
kept only if each made a user workload at least :data:`KEEP_RATIO` faster end to end. Each row here runs whole
processes of a baseline checkout (the commit before the removal, which has all four: ``git worktree add DIR
f59b5e5``) and of this checkout, the two alternating run by run (the order flips every round):

* ``train``: ``python -m train.ppo --view agent_trigger`` (SB3 PPO on the batched VecEnv, a fixed small budget),
  timesteps/s of the training loop (the script's own timer) and of the whole process;
* ``simulate``: ``petic simulate --paths 10000 --horizon 5 --controller fixed``, whole process (the fast engine,
  where the polynomial sine was);
* ``compare``: ``petic compare --quick``, whole process (fresh ``--out`` every run);
* ``components``: the vector env at B = 8192 (agent-steps/s, one whole episode after a warm-up episode) and the
  ParallelEnv (``step()``/s, fixed valid actions), timed inside a fresh process of each checkout (context: the
  components the lane loops, the flush and ``_env1`` were in).

``python -m benchmarks.removed --baseline DIR [--rounds 5] [--only train,simulate,components,compare]`` prints
the table; ``python -m benchmarks --only removed --baseline DIR`` puts it into the report.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from benchmarks.process import REPO, checkout_env, petic

__all__ = ["KEEP_RATIO", "WORKLOADS", "measure", "render_rows"]

#: A removed piece of machinery was to be kept only if a user workload ran at least this much faster with it.
KEEP_RATIO = 1.5
WORKLOADS = ("train", "simulate", "components", "compare")
#: Timesteps and rollout length of the ``train`` row: 2 PPO iterations of 16 envs x 128 steps (train/ppo.py's
#: other defaults: 10 epochs, minibatches of 256).
TRAIN_TIMESTEPS, TRAIN_N_STEPS = 4096, 128

TITLE = "Removed in issue 22: what the low-level machinery paid end to end"
#: The paragraph under the table (rendered by ``python -m benchmarks --only removed --baseline DIR``).
TEXT = (
    "The rule (issue 22): the single-env scalar loops (`_env1`, folded into the chunked step `_chunk`), the "
    "generated lane loops (`envs/fused.py`), the MXCSR flush (`fpenv.py`, `flush_subnormals`) and the "
    "polynomial sine (`laws/primitives.py: sin_fast`) were to be kept only if each made a workload a user runs "
    f"at least {KEEP_RATIO:g}x faster end to end. Their component-level ratios (commit f59b5e5) were 1.25x "
    "(`_env1`, ParallelEnv step()/s), 1.21x (lane loops, vector env B = 8192), 1.23x (flush, opt-in) and 1.26x "
    "(sine, simulation kernel): a component made r times faster bounds the whole workload's speed-up by r "
    "(Amdahl), so none could reach 1.5x, and all four were removed. The rows below run whole processes of the "
    "commit before the removal and of this checkout, alternating (`benchmarks/removed.py`): the speed-up column "
    "is what the removed machinery paid end to end (> 1: the old code was faster). Every user-workload target "
    "is kept (`petic simulate` >= 4x the plain numpy script; SB3 rollout >= 3x DummyVecEnv); the vector env's "
    "absolute target (>= 10 M agent-steps/s at B = 8192) was met only with the lane loops and is restated "
    "(Targets).")

_COMPONENTS = """
import json, time, numpy as np
import petic_env
from petic_env.envs import PeticVectorEnv
B, S = {B}, {S}
v = PeticVectorEnv(num_envs=B, view="agent_trigger", autoreset_mode="SameStep")
v.reset(seed=0)
n, act = v.core.n_instants, np.ones((B, v.core.N), dtype=np.int8)
for _ in range(n):
    v.step(act)
t = time.perf_counter()
for _ in range(n):
    v.step(act)
vec = n * B * v.core.N / (time.perf_counter() - t)
env = petic_env.parallel_env(action_mode="trigger")
env.reset(seed=0)
fixed = {{a: 1 for a in env.possible_agents}}

def steps(k):
    for _ in range(k):
        if not env.agents:
            env.reset()
        env.step(fixed)

steps(S // 5)
t = time.perf_counter()
steps(S)
par = S / (time.perf_counter() - t)
print(json.dumps({{"vector": vec, "parallel": par}}))
"""


def _cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _timed(cmd: list[str], checkout: Path, timeout: float = 1800) -> tuple[float, str, float]:
    """Wall time (s), stdout and CPU time (user + system, s, the process and its children) of ``cmd`` run in
    ``checkout`` with that checkout's code first on the path. On a machine shared with other jobs the CPU time
    moves much less than the wall time (a process waiting for a core spends wall time, not CPU time)."""
    c, t = _cpu_children(), time.perf_counter()
    p = subprocess.run(cmd, cwd=checkout, env=checkout_env(checkout), capture_output=True, text=True,
                       timeout=timeout)
    dt, cpu = time.perf_counter() - t, _cpu_children() - c
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} in {checkout} failed (exit {p.returncode}): {p.stderr[-2000:]}")
    return dt, p.stdout, cpu


def _workload_runs(quick: bool, tmp: Path, train_timesteps: int = TRAIN_TIMESTEPS,
                   train_n_steps: int = TRAIN_N_STEPS) -> dict[str, Callable[[Path, str], dict[str, float]]]:
    """One run of each workload in a checkout: ``fn(checkout, tag) -> {row: value}`` (values: rates or seconds)."""
    paths, horizon = (500, 0.5) if quick else (10_000, 5.0)
    total = 512 if quick else train_timesteps
    counter = iter(range(10**6))

    def train(checkout: Path, tag: str) -> dict[str, float]:
        name = f"{tag}_{next(counter)}"
        cmd = [sys.executable, "-m", "train.ppo", "--view", "agent_trigger", "--total-timesteps", str(total),
               "--seed", "1", "--num-envs", "16", "--n-steps", "32" if quick else str(train_n_steps), "--run-dir", str(tmp),
               "--run-name", name, "--no-progress", "--checkpoint-freq", str(10 * total)]
        wall, out, cpu = _timed(cmd, checkout)
        line = next(x for x in out.splitlines() if x.startswith("trained "))
        loop = float(line.split(" in ", 1)[1].split(" s", 1)[0])
        return {"SB3 PPO training loop, batched VecEnv (timesteps/s)": total / loop,
                "`python -m train.ppo`, whole process (timesteps/s)": total / wall,
                "`python -m train.ppo`, whole process (timesteps per CPU-second)": total / cpu}

    def simulate(checkout: Path, tag: str) -> dict[str, float]:
        cmd = petic(["simulate", "--paths", str(paths), "--horizon", str(horizon), "--controller", "fixed",
                     "--seed", "0", "--no-progress"])
        wall, _, cpu = _timed(cmd, checkout)
        name = f"`petic simulate --paths {paths} --horizon {horizon:g} --controller fixed`, whole process"
        return {f"{name} (s)": wall, f"{name}, CPU time (s)": cpu}

    def compare(checkout: Path, tag: str) -> dict[str, float]:
        out = tmp / f"compare_{tag}_{next(counter)}"
        cmd = petic(["compare", "--quick", "--out", str(out), "--no-progress"])
        if quick:
            cmd += ["--seeds", "1", "--total-timesteps", "256", "--eval-episodes", "2"]
        wall, _, cpu = _timed(cmd, checkout)
        return {"`petic compare --quick`, whole process (s)": wall, "`petic compare --quick`, CPU time (s)": cpu}

    def components(checkout: Path, tag: str) -> dict[str, float]:
        src = _COMPONENTS.format(B=64 if quick else 8192, S=100 if quick else 2000)
        r = json.loads(_timed([sys.executable, "-c", src], checkout)[1].strip().splitlines()[-1])
        return {f"vector env B = {64 if quick else 8192:,}, fixed actions (agent-steps/s, context)": r["vector"],
                "ParallelEnv, fixed valid actions (step()/s, context)": r["parallel"]}

    return {"train": train, "simulate": simulate, "components": components, "compare": compare}


def measure(baseline: Path, rounds: int = 5, only: tuple[str, ...] = WORKLOADS, quick: bool = False,
            log: Callable[[str], None] | None = print, checkout: Path = REPO,
            rounds_of: dict[str, int] | None = None, train_timesteps: int = TRAIN_TIMESTEPS,
            train_n_steps: int = TRAIN_N_STEPS) -> dict[str, dict]:
    """Run every workload of ``only`` in ``baseline`` and in ``checkout``, alternating, ``rounds`` rounds.

    Parameters
    ----------
    baseline, checkout
        The checkout before the removal and the one after it (default: this repository).
    rounds
        Rounds of each workload (``rounds_of`` overrides it per workload); a round runs the workload once in each
        checkout, back to back, the order flipping every round, after one warm-up run of each (compiled kernels
        cached, files in the page cache; not recorded).
    quick
        Tiny sizes (a smoke test; the numbers mean nothing).
    train_timesteps, train_n_steps
        ``--total-timesteps`` and ``--n-steps`` of the ``train`` workload (16 envs).

    Returns
    -------
    dict
        ``{row: {"before": [...], "after": [...], "load": [...], "unit": "s" or "/s"}}``, one value per round; the
        load is the 1-minute load average read after each run.
    """
    unknown = sorted(set(only) - set(WORKLOADS))
    if unknown:
        raise ValueError(f"unknown workload {unknown[0]!r}; expected some of {', '.join(WORKLOADS)}")
    sides = {"before": Path(baseline).resolve(), "after": Path(checkout).resolve()}
    out: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        runs = _workload_runs(quick, Path(tmp), train_timesteps, train_n_steps)
        for w in (w for w in WORKLOADS if w in only):
            n = (rounds_of or {}).get(w, rounds)
            for side, path in sides.items():  # warm-up
                runs[w](path, f"warm_{side}")
            for r in range(n):
                order = list(sides) if r % 2 == 0 else list(sides)[::-1]
                for side in order:
                    for row, v in runs[w](sides[side], side).items():
                        rec = out.setdefault(row, {"before": [], "after": [], "load": [],
                                                   "unit": "s" if row.endswith("(s)") else "/s"})
                        rec[side].append(v)
                        rec["load"].append(os.getloadavg()[0])
                        if log:
                            log(f"  [removed] {w} round {r + 1}/{n} {side}: {row} {v:.4g}")
    return out


def _cell(v: list[float], fmt: str, mega: bool) -> str:
    med = statistics.median
    if mega:
        return f"{med(v) / 1e6:.3g} M ({min(v) / 1e6:.3g} - {max(v) / 1e6:.3g})"
    return f"{fmt.format(med(v))} ({fmt.format(min(v))} - {fmt.format(max(v))})"


def render_rows(res: dict[str, dict]) -> list[list[str]]:
    """Table rows: workload, before, after (median and min - max), speed-up of before over after (> 1: the removed
    machinery was faster), per-round speed-ups, rounds, load."""
    med = statistics.median
    rows = []
    for row, rec in res.items():
        b, a = rec["before"], rec["after"]
        if rec["unit"] == "s":
            sp = med(a) / med(b)
            per = [y / x for x, y in zip(b, a, strict=False)]
            fmt = "{:.2f} s"
        else:
            sp = med(b) / med(a)
            per = [x / y for x, y in zip(b, a, strict=False)]
            fmt = "{:,.0f}" if med(b) >= 100 else "{:.3g}"
        mega = med(b) >= 1e6 and rec["unit"] == "/s"
        rows.append([row, _cell(b, fmt, mega), _cell(a, fmt, mega), f"{sp:.3g}x", f"{min(per):.3g} - {max(per):.3g}x",
                     str(len(b)), f"{min(rec['load']):.1f} - {max(rec['load']):.1f}"])
    return rows


HEADER = ["workload", "before (f59b5e5; median, min - max)", "after (median, min - max)",
          "speed-up before / after", "per-round speed-ups", "rounds", "1-min load"]


def table(res: dict[str, dict]) -> str:
    rows = render_rows(res)
    out = ["| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    return "\n".join(out + ["| " + " | ".join(r) + " |" for r in rows])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.removed", description=__doc__.split("\n\n")[0])
    p.add_argument("--baseline", required=True, metavar="DIR", help="checkout before the removal (f59b5e5)")
    p.add_argument("--after", default=str(REPO), metavar="DIR",
                   help="checkout after the removal (default: this one; a copy keeps others' edits from "
                        "invalidating its compiled-kernel cache mid-run)")
    p.add_argument("--rounds", type=int, default=5, help="rounds of each workload (default 5)")
    p.add_argument("--compare-rounds", type=int, default=2, help="rounds of the compare workload (default 2)")
    p.add_argument("--only", default=",".join(WORKLOADS[:3]),
                   help=f"comma-separated workloads of {','.join(WORKLOADS)} (default: train,simulate,components)")
    p.add_argument("--train-timesteps", type=int, default=TRAIN_TIMESTEPS,
                   help=f"--total-timesteps of the train workload (default {TRAIN_TIMESTEPS})")
    p.add_argument("--train-n-steps", type=int, default=TRAIN_N_STEPS,
                   help=f"--n-steps of the train workload, 16 envs (default {TRAIN_N_STEPS})")
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    res = measure(Path(a.baseline), a.rounds, tuple(s.strip() for s in a.only.split(",") if s.strip()), a.quick,
                  log=lambda m: print(m, flush=True), checkout=Path(a.after), rounds_of={"compare": a.compare_rounds},
                  train_timesteps=a.train_timesteps, train_n_steps=a.train_n_steps)
    print(table(res))
    print(f"\nwall time {time.perf_counter() - t0:.0f} s; load average at the end "
          + ", ".join(f"{x:.1f}" for x in os.getloadavg()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
