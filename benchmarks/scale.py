"""Scale (issue 23, item 5): agent-steps per second of the ParallelEnv and the batched vector env against the
number of followers, on the task suite (``paper``: N = 4; ``fleet-32``, ``fleet-128``, ``fleet-256``).

Every contender steps with random firing actions (``agent_trigger`` view, each agent fires with probability
1/2 every period), drawn once from a seeded generator into a pool of :data:`ACTION_POOL` action sets that the
steps cycle through, so drawing actions costs nothing inside the timed loop. A run is a fixed number of env
steps (same-step autoreset: no reset steps), sized so that a run does comparable work at every N; the rounds
then walk through different phases of the episodes, and the medians over rounds are what the tables give.

Ratios: each row against the same env on the paper's task (N = 4) at the same ``B`` (1.0: the cost per
agent-step does not grow with N), and the ParallelEnv rows against PettingZoo MPE ``simple_spread`` with the
same number of agents where MPE runs in reasonable time (N <= 32; the baseline of the ParallelEnv section).
"""

from __future__ import annotations

import json
import math
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.harness import alternate

__all__ = ["ACTION_POOL", "BASELINE_WORKLOAD", "MPE_MAX_AGENTS", "RATIO_TARGET", "TARGETS", "Budget", "Size", "bench_scale", "budget",
           "mpe_agent_stepper", "parallel_agent_stepper", "scale_vs_baseline", "sizes", "target_rows",
           "vector_agent_stepper"]

#: action sets drawn once per contender (seeded) and cycled through by the steps
ACTION_POOL = 16
#: (N, B) -> agent-steps/s the vector env must reach on 2 cores (issue 23, item 5)
TARGETS = {128: 10e6, 256: 5e6}
#: MPE simple_spread is measured up to this many agents (its step grows like N^2 in Python)
MPE_MAX_AGENTS = 32


@dataclass(frozen=True)
class Size:
    """One measured size: the task, its followers ``N`` and the vector env's batch sizes.

    Parameters
    ----------
    task
        A task of :data:`petic_env.tasks.TASKS`.
    N
        Its number of followers (checked against the built env).
    batches
        ``B`` of the vector env rows.
    """

    task: str
    N: int
    batches: tuple[int, ...]


@dataclass(frozen=True)
class Budget:
    """Agent-steps per run of each kind of contender (a run is ``max(1, agent_steps // (B N))`` env steps),
    about a second each on this machine (the vector env's 8 M: 244 steps at N = 128, B = 256).

    The vector env's runs were 1 M agent-steps (30 steps at N = 128, B = 256; 0.1 s) until 2026-12-21. Right
    after a ParallelEnv run, such a short run of the vector env measured 9.36 M agent-steps/s at N = 128 where
    runs of 8 M measured 10.48 M (medians of 12 rounds, alternating with the ParallelEnv on ``fleet-128``;
    alone, both lengths gave 9.5 - 10 M). The switch between contenders cost about a tenth of a short run, so the
    runs are long enough now to measure the steady rate that the targets are about.

    Parameters
    ----------
    parallel, vector, mpe
        The ParallelEnv's, the vector env's and MPE's agent-steps per run.
    """

    parallel: int
    vector: int
    mpe: int


def sizes(quick: bool) -> list[Size]:
    """The measured sizes: N = 4, 32 at B = 256, N = 128 at B = 256 and 1024, N = 256 at B = 64 and 256; quick: N = 4, 8 at
    B = 8."""
    if quick:
        return [Size("paper", 4, (8,)), Size("fleet-8", 8, (8,))]
    return [Size("paper", 4, (256,)), Size("fleet-32", 32, (256,)), Size("fleet-128", 128, (256, 1024)),
            Size("fleet-256", 256, (64, 256))]


def budget(quick: bool) -> Budget:
    """The runs' sizes (quick: a few steps each)."""
    return Budget(200, 400, 100) if quick else Budget(50_000, 8_000_000, 1_000)


def _steps(agent_steps: int, B: int, N: int) -> int:
    return max(1, agent_steps // (B * N))


def vector_agent_stepper(task: str, B: int, agent_steps: int, seed: int = 0,
                         **config: object) -> tuple[Callable[[], float], int]:
    """A run of :class:`~petic_env.envs.PeticVectorEnv` (``agent_trigger`` view, same-step autoreset) on
    ``task`` with random firing actions; returns ``(run, N)``, ``run()`` giving its agent-steps (``steps B N``).

    Parameters
    ----------
    task
        Task name.
    B
        Number of envs.
    agent_steps
        Agent-steps per run (rounded down to whole env steps, at least one).
    seed
        Seed of the envs and of the action pool.
    **config
        Env arguments overriding the task's.
    """
    from petic_env.envs import PeticVectorEnv

    v = PeticVectorEnv(B, "agent_trigger", autoreset_mode="SameStep", task=task, **config)
    v.reset(seed=seed)
    N = v.core.N
    rng = np.random.default_rng(seed)
    pool = [rng.integers(0, 2, (B, N), dtype=np.int8) for _ in range(ACTION_POOL)]
    n = _steps(agent_steps, B, N)
    state = {"k": 0}

    def run() -> float:
        k = state["k"]
        for s in range(n):
            v.step(pool[(k + s) % ACTION_POOL])
        state["k"] = k + n
        return n * B * N
    return run, N


def parallel_agent_stepper(task: str, agent_steps: int, seed: int = 0,
                           **config: object) -> tuple[Callable[[], float], int]:
    """A run of the PettingZoo ParallelEnv (B = 1, ``action_mode="trigger"``) on ``task`` with random firing
    actions (dicts of Python ints); returns ``(run, N)``, ``run()`` giving its agent-steps."""
    import petic_env

    env = petic_env.parallel_env(task=task, **config)
    env.reset(seed=seed)
    agents = env.possible_agents
    N = len(agents)
    rng = np.random.default_rng(seed)
    pool = [dict(zip(agents, rng.integers(0, 2, N).tolist(), strict=True)) for _ in range(ACTION_POOL)]
    return _dict_stepper(env, pool, _steps(agent_steps, 1, N), N), N


def _dict_stepper(env: Any, pool: list[dict[str, int]], n: int, N: int) -> Callable[[], float]:
    """``run()``: ``n`` steps of the parallel-API ``env`` with the actions of ``pool`` in turn (a reset where an
    episode ended); gives its agent-steps, ``n * N``."""
    state = {"k": 0}

    def run() -> float:
        k = state["k"]
        for s in range(n):
            if not env.agents:
                env.reset()
            env.step(pool[(k + s) % ACTION_POOL])
        state["k"] = k + n
        return n * N
    return run


def mpe_agent_stepper(N: int, agent_steps: int, seed: int = 0) -> Callable[[], float]:
    """A run of MPE ``simple_spread`` with ``N`` agents (parallel API, random discrete actions from a seeded
    pool); ``run()`` gives its agent-steps."""
    from benchmarks.envs import mpe_module

    env = mpe_module().parallel_env(N=N, max_cycles=25, continuous_actions=False)
    env.reset(seed=seed)
    agents = env.possible_agents
    rng = np.random.default_rng(seed)
    pool = [dict(zip(agents, rng.integers(0, 5, N).tolist(), strict=True)) for _ in range(ACTION_POOL)]
    return _dict_stepper(env, pool, _steps(agent_steps, 1, N), N)


def _names(N: int, task: str) -> dict[str, str]:
    return {"parallel": f"ParallelEnv, {task} (N = {N}, B = 1)", "mpe": f"MPE simple_spread (N = {N}, B = 1)"}


def _vector_name(N: int, task: str, B: int) -> str:
    return f"PeticVectorEnv agent_trigger, {task} (N = {N}, B = {B})"


def bench_scale(quick: bool, repeats: int, log: Callable[[str], None] | None = print,
                only_sizes: Sequence[Size] | None = None) -> tuple[list[str], dict]:
    """The scale section: one :func:`~benchmarks.harness.alternate` comparison per N (every contender of that
    N alternating round by round), the N = 4 contenders (the first size) measured beside each N as the
    ratios' baseline.

    Returns
    -------
    (list of str, dict)
        The markdown blocks and ``{"scale": {"rows": [...], "build_s": {task: s}, "comparisons": {N: Comparison}}}``;
        a row is ``(env, task, N, B, median, min, max, rounds, ratio to N = 4, ratio to MPE, per CPU-second)``
        (ratios ``None`` where not measured; the last: median agent-steps per CPU-second of the process, every
        thread counted, a figure less sensitive to other jobs on the machine than the wall-clock rate).
    """
    from petic_env.tasks import task_scenario

    szs = list(only_sizes) if only_sizes is not None else sizes(quick)
    bud = budget(quick)
    build_s: dict[str, float] = {}
    for sz in szs:  # the fleets' certification runs once per process (cached): timed as context
        t0 = time.perf_counter()
        task_scenario(sz.task)
        build_s[sz.task] = time.perf_counter() - t0
        if log:
            log(f"  [scale] task {sz.task}: scenario built in {build_s[sz.task]:.1f} s")
    base = szs[0]
    all_B = sorted({b for sz in szs for b in sz.batches})
    runs: dict[str, Callable[[], float]] = {}
    cpu: dict[str, list[tuple[float, float]]] = {}  # name -> (work, CPU seconds of the process) of every run

    def timed(name: str, run: Callable[[], float]) -> Callable[[], float]:
        cpu[name] = []

        def measured() -> float:
            c0 = time.process_time()
            work = run()
            cpu[name].append((work, time.process_time() - c0))
            return work
        return measured

    def add(sz: Size) -> None:
        names = _names(sz.N, sz.task)
        run, N = parallel_agent_stepper(sz.task, bud.parallel)
        if N != sz.N:
            raise ValueError(f"task {sz.task}: expected {sz.N} followers, got {N}")
        runs[names["parallel"]] = timed(names["parallel"], run)
        if sz.N <= MPE_MAX_AGENTS:
            runs[names["mpe"]] = timed(names["mpe"], mpe_agent_stepper(sz.N, bud.mpe))
        for B in (all_B if sz is base else sz.batches):
            name = _vector_name(sz.N, sz.task, B)
            runs[name] = timed(name, vector_agent_stepper(sz.task, B, bud.vector)[0])

    add(base)
    rows, comps = [], {}
    b_names = _names(base.N, base.task)
    for sz in szs:
        if sz is not base:
            add(sz)
        names = _names(sz.N, sz.task)
        pairs = [("ParallelEnv", names["parallel"], 1, b_names["parallel"], names["mpe"])]
        if names["mpe"] in runs:
            pairs.append(("MPE simple_spread", names["mpe"], 1, b_names["mpe"], None))
        pairs += [("PeticVectorEnv", _vector_name(sz.N, sz.task, B), B, _vector_name(base.N, base.task, B), None)
                  for B in (all_B if sz is base else sz.batches)]
        wanted = list(dict.fromkeys(n for p in pairs for n in (p[1], p[3], p[4]) if n is not None and n in runs))
        seen = {n: len(cpu[n]) for n in wanted}
        comp = alternate(f"scale N={sz.N}", "agent-steps/s", {n: runs[n] for n in wanted}, repeats=repeats, log=log)
        comps[sz.N] = comp
        for env, name, B, base_name, mpe in pairs:
            v = comp.rates[name]
            rm = comp.ratio(name, mpe) if mpe is not None and mpe in comp.rates else None
            this = cpu[name][seen[name] + 1:]  # this comparison's rounds, after its warm-up
            per_cpu = statistics.median(w / c for w, c in this) if this and all(c > 0 for _, c in this) else math.nan
            rows.append((env, sz.task, sz.N, B, comp.median(name), min(v), max(v), len(v),
                         comp.ratio(name, base_name), rm, per_cpu))
    md = [_render(rows, build_s, quick)]
    return md, {"scale": {"rows": rows, "build_s": build_s, "comparisons": comps}}


def _fmt(x: float) -> str:
    from benchmarks.harness import _fmt as fmt

    return fmt(x)


def _render(rows: list[tuple], build_s: dict[str, float], quick: bool) -> str:
    from benchmarks.run import _table

    body = [[env, task, str(N), str(B), _fmt(med), f"{_fmt(lo)} - {_fmt(hi)}", str(n), f"{r0:.3g}x",
             "" if rm is None else f"{rm:.3g}x", "" if math.isnan(pc) else _fmt(pc)]
            for env, task, N, B, med, lo, hi, n, r0, rm, pc in rows]
    text = ("Agent-steps per second (env steps x N per second; random firing actions, `agent_trigger` view for "
            "the vector env, `trigger` for the ParallelEnv, default infos). Each N is one comparison: its "
            "contenders and the same envs on the paper's task (N = 4) alternate round by round, so the ratios "
            "to N = 4 are measured side by side (1x: the cost per agent-step does not grow with N). The "
            "vector env runs its chunks on both cores from B = 256 (`PARALLEL_MIN_ENVS`); below that on one. The "
            "last column divides by the CPU time of the process (all threads) instead of the wall time: on a "
            "machine shared with other jobs it moves less than the wall-clock rate, and for a contender on both "
            "cores it is about half its wall-clock rate on an idle machine.\n\n"
            + _table(["env", "task", "N", "B", "agent-steps/s (median)", "min - max", "rounds",
                      "ratio to N = 4 (same env, same B)", "ratio to MPE simple_spread (same N)",
                      "agent-steps per CPU-second (context)"], body))
    t = target_rows({"rows": rows})
    if t:
        text += "\n\n" + _table(["target", "required", "measured", "status"], t)
    text += "\n\nScenario build per process (the fleets' `certified` preset, `synthesize_uniform`; cached): " + \
        ", ".join(f"{k} {v:.1f} s" for k, v in build_s.items()) + "."
    if quick:
        text += " Quick mode: N = 4 and 8 at tiny sizes; the targets are not judged."
    return text


def target_rows(res: dict) -> list[list[str]]:
    """Rows of the Targets table: the vector env at N = 128 and 256 (the best B measured) against :data:`TARGETS`."""
    rows = []
    for N, need in TARGETS.items():
        got = [(r[4], r[3]) for r in res.get("rows", ()) if r[0] == "PeticVectorEnv" and r[2] == N]
        if not got:
            continue
        rate, B = max(got)
        rows.append([f"scale: vector env at N = {N} (fleet-{N}, B = {B}, random firing, 2 cores)",
                     f">= {need / 1e6:g} M agent-steps/s", f"{rate / 1e6:.3g} M", "met" if rate >= need else "missed"])
    vs = res.get("vs_baseline")
    if vs:  # the target as the ratio it asks of the baseline (10 M against its 6.1 M), side by side
        base = next(iter(vs.values()))
        for name, v in list(vs.items())[2:]:
            per_round = [a / b for a, b in zip(v, base, strict=True)]
            med = statistics.median(per_round)
            rows.append([f"scale, side by side with the baseline: {name.split(': ', 1)[1]} / the baseline's "
                         f"{BASELINE_WORKLOAD[0]} N = {BASELINE_WORKLOAD[1]} (median of per-round ratios)",
                         f">= {RATIO_TARGET:.3g}x (10 M / 6.1 M)", f"{med:.3g}x ({min(per_round):.3g} - "
                         f"{max(per_round):.3g}x)", "met" if med >= RATIO_TARGET else "missed"])
    return rows


# ---------------------------------------------------------------------- side by side with another checkout
#: The workload issue 23 measured its baseline on (6.1 M agent-steps/s at N = 128, B = 256, commit 0ad925c):
#: ``generated_scenario(128, "random")`` under its ``bench`` controller, random firing, which every checkout
#: since has (the fleets' tasks came later).
BASELINE_WORKLOAD = ("generated", 128, 256)
#: The N = 128 target as a ratio to that baseline: 10 M over the 6.1 M the issue measured (its machine's rate)
RATIO_TARGET = 10e6 / 6.1e6

_SIDE_SCRIPT = """
import json, statistics, sys, time
import numpy as np
from petic_env.envs.vector import PeticVectorEnv
kind, N, B, steps, rounds = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
if kind == "generated":
    from petic_env.scenarios.generated import generated_scenario
    env = PeticVectorEnv(B, "agent_trigger", autoreset_mode="SameStep", scenario=generated_scenario(N, "random"),
                         controller="bench")
else:
    env = PeticVectorEnv(B, "agent_trigger", autoreset_mode="SameStep", task=kind)
env.reset(seed=0)
N = env.core.N
rng = np.random.default_rng(0)
pool = [rng.integers(0, 2, (B, N), dtype=np.int8) for _ in range(16)]
for k in range(20):
    env.step(pool[k % 16])
rates = []
for r in range(rounds):
    t0 = time.perf_counter()
    for k in range(steps):
        env.step(pool[k % 16])
    rates.append(steps * B * N / (time.perf_counter() - t0))
print(json.dumps({"rate": statistics.median(rates)}))
"""


def scale_vs_baseline(baseline: Path, rounds: int, log: Callable[[str], None] | None = print,
                      steps: int = 150, per_process: int = 3, workload: tuple[str, int, int] = BASELINE_WORKLOAD,
                      tasks: Sequence[tuple[str, int]] = (("fleet-128", 256), ("fleet-128", 1024))
                      ) -> dict[str, list[float]]:
    """The vector env at N = 128 in this checkout and in ``baseline`` (another checkout, e.g. the commit an
    issue measured its target's baseline on), each contender in a fresh process per round, the contenders
    alternating round by round: :data:`BASELINE_WORKLOAD` in both checkouts, and this checkout's ``fleet-128``
    task at B = 256 and 1024 (``workload`` and ``tasks``: ``(task, B)`` pairs, other sizes). A process runs ``per_process`` rounds of ``steps`` steps (after 20 warm-up steps)
    and reports their median; the result maps each contender to one such median per round.

    The ratio of this checkout's rate to the baseline's on the same machine, at the same time, is what carries
    over to the machine an issue measured on (its absolute rate there moves with the machine).
    """
    from benchmarks.process import checkout_env

    kind, N, B = workload
    here = Path(__file__).resolve().parent.parent
    contenders = {f"baseline ({baseline.name}): generated N = {N}, B = {B}": (baseline, (kind, N, B)),
                  f"this checkout: generated N = {N}, B = {B}": (here, (kind, N, B))}
    for task, tb in tasks:
        contenders[f"this checkout: {task}, B = {tb}"] = (here, (task, 0, tb))
    out: dict[str, list[float]] = {k: [] for k in contenders}
    for r in range(rounds):
        names = list(contenders) if r % 2 == 0 else list(contenders)[::-1]
        for name in names:
            path, (k, n, b) = contenders[name]
            env = {**checkout_env(path), "OPENBLAS_NUM_THREADS": "1"}
            done = subprocess.run([sys.executable, "-c", _SIDE_SCRIPT, k, str(n), str(b), str(steps), str(per_process)],
                                  cwd=path, env=env, capture_output=True, text=True, timeout=1800)
            if done.returncode != 0:
                raise RuntimeError(f"{name} failed: {done.stderr[-2000:]}")
            out[name].append(json.loads(done.stdout.strip().splitlines()[-1])["rate"])
        if log:
            log(f"  [scale vs baseline] round {r + 1}/{rounds}: " + ", ".join(f"{k} {_fmt(v[-1])}" for k, v in out.items()))
    return out


def render_vs_baseline(res: dict[str, list[float]]) -> str:
    """The table of :func:`scale_vs_baseline`: medians over rounds and the ratios to the baseline."""
    from benchmarks.run import _table

    base = statistics.median(next(iter(res.values())))
    rows = [[k, _fmt(statistics.median(v)), f"{_fmt(min(v))} - {_fmt(max(v))}", str(len(v)),
             f"{statistics.median(v) / base:.3g}x"] for k, v in res.items()]
    return ("**Side by side with a baseline checkout** (`--baseline DIR`; the vector env at N = 128, random firing, "
            "same-step autoreset; each contender in a fresh process per round, the rounds alternating)\n\n"
            + _table(["contender", "agent-steps/s (median over rounds)", "min - max", "rounds",
                      "ratio of the medians to the baseline's"], rows)
            + "\n\n" + _table(["target", "required", "measured", "status"], target_rows({"vs_baseline": res})))
