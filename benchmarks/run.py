"""Runs the comparisons and renders ``docs/benchmarks.md``."""

from __future__ import annotations

import math
import statistics
import time
from pathlib import Path

import numpy as np

from benchmarks import envs, sim
from benchmarks.harness import Comparison, alternate, machine_description, matmul_gflops, memory_bandwidth
from petic_env.laws.sde import horizon_steps

PROJECT = "petic simulate(), fast engine (numba)"
#: Agent-steps/s of the vector env at B = 8192 (restated in issue 22; it was 10 M, met only with the lane loops).
VECTOR_TARGET = 7e6
TARGETS_SIM = {  # contender -> required ratio of PROJECT over it at B = 10,000
    "per-path numpy loop (MATLAB-style)": 100.0,
    "torchsde sdeint (Euler, batched)": 10.0,
    "plain batched numpy EM (dense matmul)": 8.0,
}


def _table(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def _work_fn(fn, pb, B, cap, kw):  # noqa: ANN001, ANN202
    n = B if cap is None else min(B, cap)
    seeds = iter(range(10_000))

    def run() -> float:
        fn(pb, n, next(seeds), **kw)
        return n * pb.n_steps
    return run


SHORT_HORIZON = 0.5  # s: slow contenders at the largest B run this horizon (rates are per path-step)


def bench_sim(quick: bool, repeats: int, log) -> tuple[list[str], dict]:  # noqa: ANN001
    pb = sim.problem(horizon=0.3 if quick else 5.0)
    pb_short = sim.problem(horizon=0.3 if quick else SHORT_HORIZON)
    batches = (1, 10) if quick else (1, 100, 10_000)
    md, results = [], {}
    # accuracy: float32 and torch against the float64 kernel on the same noise
    acc = _accuracy(pb, 200 if quick else 2000)
    for B in batches:
        cs = {}
        for name, (fn, kw, cap) in sim.contenders().items():
            if B >= 10_000 and name == "sdeint itoEuler (per path)":
                continue
            if B >= 10_000 and name == "petic simulate(), reference engine (numpy)" and quick:
                continue
            short = B >= 10_000 and name != PROJECT
            cs[name] = _work_fn(fn, pb_short if short else pb, B, cap, kw)
        comp = alternate(f"simulation B={B}", "path-steps/s", cs, repeats=repeats, log=log)
        for name, (_fn, _kw, cap) in sim.contenders().items():
            if name not in comp.rates:
                continue
            notes = []
            if cap is not None and B > cap:
                notes.append(f"loop over {cap} of the {B:,} paths")
            if B >= 10_000 and name != PROJECT:
                notes.append(f"T = {pb_short.n_steps * pb.scenario.dt:.3g} s ({pb_short.n_steps} steps)")
            if notes:
                comp.notes[name] = "; ".join(notes) + " (rate is per path-step)"
        results[B] = comp
        md.append(f"### B = {B:,} paths\n\n" + _table(
            ["contender", "path-steps/s (median)", "min - max", "rounds", "fast engine's speed-up over it", "note"],
            [[r[0], r[1], r[2], r[3], f"{comp.ratio(PROJECT, r[0]):.3g}x", r[5]] for r in comp.rows(PROJECT)]))
    return md, {"sim": results, "accuracy": acc, "problem": pb}


def _accuracy(pb, B: int) -> dict:  # noqa: ANN001
    import petic_env as pe

    kw = dict(trigger="periodic", paths=min(B, 500), seed=7, horizon=pb.n_steps * pb.scenario.dt,
              record_every=pb.q, keep_paths=1)
    runs = {e: pe.simulate(pb.scenario, pb.controller, engine=e, **kw) for e in ("reference", "fast", "torch")}
    rel = lambda a, b: float(np.nanmax(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))  # noqa: E731
    return {"B": kw["paths"], "fast_vs_reference": rel(runs["fast"].mean_square, runs["reference"].mean_square),
            "torch_vs_reference": rel(runs["torch"].mean_square, runs["reference"].mean_square),
            "events_equal": all(np.array_equal(runs[e].updates, runs["reference"].updates) for e in runs)}


def bench_parallel(quick: bool, repeats: int, log) -> tuple[list[str], dict]:  # noqa: ANN001
    n = 50 if quick else 1000
    cs = {
        "PETIC ParallelEnv, fixed valid actions": envs.parallel_stepper("fixed", n),
        "PETIC ParallelEnv, sampled actions": envs.parallel_stepper("sampled", n),
        "PETIC ParallelEnv, reference PETM policy": envs.parallel_stepper("reference", n),
        "PETIC ParallelEnv, fixed valid actions, numpy reference path": envs.parallel_stepper("fixed", n,
                                                                                               backend="numpy"),
        "MPE simple_spread (4 agents), fixed actions": envs.mpe_stepper("fixed", n),
        "MPE simple_spread (4 agents), sampled actions": envs.mpe_stepper("sampled", n),
    }
    comp = alternate("ParallelEnv", "step()/s", cs, repeats=repeats, log=log)
    base = "MPE simple_spread (4 agents), fixed actions"
    md = _table(["contender", "step()/s (median)", "min - max", "rounds", "ratio to MPE (fixed)", "note"],
                comp.rows(base))
    return [md], {"parallel": comp}


def bench_vector(quick: bool, repeats: int, log) -> tuple[list[str], dict]:  # noqa: ANN001
    # a round is whole episodes (quick: a few steps): the cost of a step depends on its phase in the
    # episode (subnormal stretches, docs/environments.md), so rounds of part-episodes would measure different work
    sizes = {1: {"n_steps": 20}, 64: {"n_steps": 5}} if quick else \
        {1: {"episodes": 40}, 64: {"episodes": 4}, 1024: {"episodes": 1}, 8192: {"episodes": 1}}
    cs = {f"PeticVectorEnv B={B}": envs.vector_stepper(B, **n) for B, n in sizes.items()}
    comp = alternate("vector env", "agent-steps/s", cs, repeats=repeats, log=log)
    md = _table(["contender", "agent-steps/s (median)", "min - max", "rounds", "note"],
                [[r[0], r[1], r[2], r[3], r[4]] for r in comp.rows()])
    return [md], {"vector": comp}


def bench_noise(quick: bool, repeats: int, log) -> tuple[list[str], dict]:  # noqa: ANN001
    """Wiener increments: NumPy's ``Generator.standard_normal`` against numba's Generator (same numbers,
    tested) for one large block, and the vector env's top-up of every env's stream, one generator call per
    env against the compiled parallel refill."""
    from numba.typed import List

    from petic_env.engines.noise import standard_normal
    from petic_env.envs.kernel import refill_streams

    n = 200_000 if quick else 4_000_000
    B, L = (64, 64) if quick else (8192, 1024)
    g_np, g_nb = np.random.default_rng(0), np.random.default_rng(0)
    out = np.empty(n)

    def numpy_block() -> float:
        g_np.standard_normal(out=out)
        return n

    def numba_block() -> float:
        standard_normal(g_nb, (n,))
        return n

    rngs = [np.random.default_rng(i) for i in range(B)]
    typed = List(rngs)
    buf = np.zeros((B, L + 3, 1))
    pos, fill, idx = np.zeros(B, np.int64), np.zeros(B, np.int64), np.arange(B)

    def loop_refill() -> float:
        for b in range(B):
            rngs[b].standard_normal(out=buf[b, :L])
        return B * L

    def compiled_refill() -> float:
        pos[:] = fill
        refill_streams(typed, buf, pos, fill, idx, 3, L)
        return B * L

    out_md, res = [], {}
    for key, title, cs in (
            ("block", f"one block of {n:,} normals (the batched simulator's draw)",
             {"numpy Generator.standard_normal": numpy_block, "numba Generator (same numbers)": numba_block}),
            ("refill", f"vector env top-up, {B} envs x {L} sub-steps",
             {"one generator call per env (NumPy)": loop_refill,
              "refill_streams (numba, parallel over envs)": compiled_refill})):
        comp = alternate(f"noise {key}", "normals/s", cs, repeats=repeats, log=log)
        base = list(cs)[0]
        out_md.append(f"**{title}**\n\n" + _table(
            ["contender", "normals/s (median)", "min - max", "rounds", "ratio to NumPy", "note"], comp.rows(base)))
        res[key] = comp
    return out_md, {"noise": res}


def bench_ppo(quick: bool, repeats: int, log) -> tuple[list[str], dict]:  # noqa: ANN001
    n_envs = 4 if quick else 16
    n_steps, it = (16, 1) if quick else (64, 6)
    out, md = {}, []
    for phase in ("rollout", "train"):
        # a round is `it` iterations of each contender, one at a time and interleaved (harness.alternate)
        cs = {f"batched VecEnv ({n_envs} envs), {phase}": envs.ppo_runner("batched", n_envs, phase, n_steps, 1),
              f"DummyVecEnv of {n_envs} single envs, {phase}": envs.ppo_runner("dummy", n_envs, phase, n_steps, 1),
              f"zero-cost VecEnv ({n_envs} envs; SB3's own cost, the ceiling), {phase}":
                  envs.ppo_runner("null", n_envs, phase, n_steps, 1)}
        comp = alternate(f"PPO {phase}", "timesteps/s", cs, repeats=repeats, log=log, slices=it)
        base = list(cs)[1]
        md.append(f"**{phase}** ({'collect_rollouts' if phase == 'rollout' else 'learn'}, "
                  f"n_steps={n_steps}, {it} iteration(s) per round, interleaved one at a time)\n\n" +
                  _table(["contender", "timesteps/s (median)", "min - max", "rounds", "ratio to DummyVecEnv", "note"],
                         comp.rows(base)))
        out[phase] = comp
    return md, {"ppo": out}


def bench_pays(quick: bool, repeats: int, log) -> tuple[list[str], dict]:  # noqa: ANN001
    """The named contracts' call cost: a numba call with one structref against thirty positional arrays."""
    from benchmarks import pays

    calls = alternate("calls", "calls/s", pays.structref_call_contenders(calls=2000 if quick else 20_000),
                      repeats=repeats, log=log)
    md = ["**Named contracts** (a numba call reading two arrays)\n\n" + _table(
        ["contender", "calls/s (median)", "min - max", "rounds", "ratio to positional", "note"],
        calls.rows("30 positional arrays (the previous form)"))]
    return md, {"pays": {"calls": calls}}


def bench_removed(quick: bool, repeats: int, baseline: Path | None, log) -> tuple[list[str], dict]:  # noqa: ANN001
    """Issue 22: the workloads a user runs, before (``--baseline``, the commit with the removed machinery) and
    after (this checkout), whole processes alternating (:mod:`benchmarks.removed`)."""
    from benchmarks import removed

    if baseline is None:
        return [removed.TEXT, "Not measured in this run: it needs `--baseline DIR`, a checkout of the commit before the removal "
                "(`git worktree add DIR f59b5e5`)."], {}
    reps = 1 if quick else max(3, min(repeats, 5))
    res = removed.measure(baseline, reps, removed.WORKLOADS, quick=quick, log=log,
                          rounds_of={"compare": 1 if quick else 2})
    return [removed.TEXT, f"Before: `{baseline.name}`; after: this checkout.\n\n" + removed.table(res)], \
        {"removed": res}


def bench_process(quick: bool, repeats: int, baseline: Path | None, log) -> tuple[list[str], dict]:  # noqa: ANN001
    """Whole processes: petic simulate against a plain numpy script, petic example before/after, peak RSS."""
    from benchmarks import process

    reps = 1 if quick else max(3, min(repeats, 5))
    B, T = (500, 0.5) if quick else (10_000, 5.0)
    sv = process.simulate_vs_plain(B, T, reps, log)
    checkouts = {"this checkout": process.REPO}
    if baseline is not None:
        checkouts = {f"baseline ({baseline.name})": baseline, **checkouts}
    ex = process.example_times(checkouts, 1 if quick else 3, 20 if quick else 1000, log)
    st = process.startup_times(checkouts, 1 if quick else 2 * reps + 1, log) if baseline is not None else {}
    Bs = (1000, 10_000) if quick else (10_000, 100_000, 1_000_000)
    rss = process.peak_rss(Bs, log)
    med = statistics.median
    md = [f"**`petic simulate`, whole process** (B = {B:,}, T = {T:g} s, fixed-period impulses, `certified`; "
          f"medians of {reps} alternating runs)\n\n" + _table(
              ["command", "wall time (s, median)", "min - max", "runs", "ratio to the plain script"],
              [[k, f"{med(v):.2f}", f"{min(v):.2f} - {max(v):.2f}", str(len(v)),
                f"{med(sv['plain numpy EM script']) / med(v):.3g}x"] for k, v in sv.items()]),
          "**`petic example`, whole process** (every preset under fixed-period impulses and the PETM, 1000 "
          "paths each; medians of alternating runs after a warm-up)\n\n" + _table(
              ["checkout", "wall time (s, median)", "min - max", "runs"],
              [[k, f"{med(v):.1f}", f"{min(v):.1f} - {max(v):.1f}", str(len(v))] for k, v in ex.items()]),
          *([f"**Start-up side by side** (`petic simulate --paths 10` of each checkout, warm kernel caches, and "
             f"numba's import alone; {len(next(iter(st.values())))} alternating rounds)\n\n" + _table(
                 ["command", "wall time (s, median)", "min - max", "runs", "ratio to this checkout's"],
                 [[k, f"{med(v):.2f}", f"{min(v):.2f} - {max(v):.2f}", str(len(v)),
                   f"{med(v) / med(st['`petic simulate --paths 10`, this checkout']):.3g}x"]
                  for k, v in st.items()])] if st else []),
          "**Peak memory of `petic simulate`** (default settings: the `certified` preset under its PETM, T = 5 s)"
          "\n\n" + _table(["paths", "peak RSS (MiB)", "wall time (s)"],
                            [[f"{b:,}", f"{r['rss'] / 2**20:.0f}", f"{r['s']:.1f}"] for b, r in rss.items()])]
    return md, {"process": {"simulate": sv, "example": ex, "startup": st, "rss": rss, "B": B}}


def bench_integrations(quick: bool, repeats: int, log) -> tuple[list[str], dict]:  # noqa: ANN001
    from benchmarks import integrations

    rows = integrations.integration_rows(repeats=1 if quick else repeats, n_steps=20 if quick else 300, log=log)
    return [_table(integrations.HEADER, rows)], {}


def bench_roofline(sim_res: dict, quick: bool) -> tuple[list[str], dict]:
    pb = sim_res["problem"]
    p = pb.plan
    nnz = lambda M: int(np.count_nonzero(M))  # noqa: E731
    D, nz, ny = p.D, p.E.shape[0], p.Y.shape[0]
    n_sin = len(p.terms[0])
    # useful floating-point operations per path-step of the kernel (adds and multiplies)
    flops = (2 * nnz(p.A) + 2 * nnz(p.G) + 5 * D + 30 * n_sin
             + (2 * nnz(p.M) + 3 * nz + 4 * ny) / p.q)
    dense = 4 * D * D + 5 * D + 30 * n_sin + (2 * nz * D + 2 * ny * D) / p.q
    gf64 = matmul_gflops(512 if quick else 1024, np.float64)
    gf32 = matmul_gflops(512 if quick else 1024, np.float32)
    bw = memory_bandwidth(64 if quick else 256)
    B = max(sim_res["sim"])
    comp: Comparison = sim_res["sim"][B]
    rate = comp.median(PROJECT)
    bytes_per = 8 + 2 * 8 * D / 64  # one float64 increment per path-step + state in/out per block of >= 64 steps
    rows = [
        ["dense matmul, float64 (numpy BLAS, 2 cores)", f"{gf64:.1f} GFLOP/s", "", ""],
        ["dense matmul, float32", f"{gf32:.1f} GFLOP/s", "", ""],
        ["memory copy bandwidth", f"{bw:.1f} GB/s", "", ""],
        [f"kernel at B = {B:,}: useful flops ({flops:.0f}/path-step)", f"{rate * flops / 1e9:.2f} GFLOP/s",
         f"{rate * flops / 1e9 / gf64:.1%} of float64 matmul", ""],
        [f"kernel, dense-equivalent flops ({dense:.0f}/path-step)", f"{rate * dense / 1e9:.2f} GFLOP/s",
         f"{rate * dense / 1e9 / gf64:.1%} of float64 matmul", "what a dense formulation would have to sustain"],
        [f"kernel DRAM traffic ({bytes_per:.0f} B/path-step)", f"{rate * bytes_per / 1e9:.2f} GB/s",
         f"{rate * bytes_per / 1e9 / bw:.1%} of copy bandwidth", "states stay in L1/L2 for a block of steps"],
    ]
    return [_table(["quantity", "measured", "fraction", "note"], rows)], {
        "gf64": gf64, "gf32": gf32, "bw": bw, "flops": flops, "dense": dense,
        "useful_frac": f"{rate * flops / 1e9 / gf64:.1%}", "dram_frac": f"{rate * bytes_per / 1e9 / bw:.1%}"}


def bench_scaling(quick: bool, repeats: int, figures: Path, log) -> tuple[list[str], dict]:  # noqa: ANN001
    import petic_env as pe
    from petic_env.scenarios.generated import generated_scenario

    reps = max(3, min(repeats, 5)) if not quick else 1
    pb = sim.problem(horizon=1.0)

    def timed(fn) -> float:  # noqa: ANN001
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return statistics.median(ts)

    def kern(sc, c, B, T):  # noqa: ANN001, ANN202
        return lambda: pe.simulate(sc, c, trigger="periodic", paths=B, horizon=T, record_every=3, keep_paths=1)

    rows_B, rows_N, rows_T = [], [], []
    Bs = (1, 10, 100, 1000) if quick else (1, 10, 100, 1000, 10_000, 100_000)
    for B in Bs:
        n = horizon_steps(1.0, pb.scenario.dt)
        t_k = timed(kern(pb.scenario, pb.controller, B, 1.0))
        t_np = timed(lambda B=B: sim.run_plain_numpy(sim.problem(horizon=1.0), B, 0)) if B <= 1000 else math.nan
        rows_B.append((B, t_k, t_k / (B * n) * 1e9, t_np / (B * n) * 1e9))
        log(f"  [scaling B] {B}: {t_k:.3f} s")
    Ns = (4, 16) if quick else (4, 16, 64, 256)
    for graph in ("ring", "random"):
        for N in Ns:
            sc = generated_scenario(N, graph)
            D = sc.leader.dim + sum(sc.follower_dims)
            B, T = (100, 0.3) if quick else (1000, 1.0)
            n = horizon_steps(T, sc.dt)
            t_k = timed(kern(sc, "bench", B, T))
            rows_N.append((graph, N, D, t_k, t_k / (B * n) * 1e9, t_k / (B * n * N) * 1e9))
            log(f"  [scaling N] {graph} {N}: {t_k:.3f} s")
    Ts = (0.3, 1.0) if quick else (0.5, 1.0, 2.0, 5.0, 10.0)
    for T in Ts:
        B = 100 if quick else 1000
        n = horizon_steps(T, pb.scenario.dt)
        t_k = timed(kern(pb.scenario, pb.controller, B, T))
        rows_T.append((T, n, t_k, t_k / (B * n) * 1e9))
        log(f"  [scaling T] {T}: {t_k:.3f} s")
    md = [
        "**Batch size** (UAV-UGV, T = 1 s, fixed-period impulses)\n\n" + _table(
            ["B", "kernel time (s)", "kernel ns/path-step", "plain numpy ns/path-step"],
            [[f"{B:,}", f"{t:.4f}", f"{ns:.1f}", "" if math.isnan(nn) else f"{nn:.1f}"] for B, t, ns, nn in rows_B]),
        f"**Number of followers** (generated family, B = {1000 if not quick else 100}, "
        f"T = {1.0 if not quick else 0.3} s)\n\n" + _table(
            ["graph", "N", "D", "kernel time (s)", "ns/path-step", "ns/agent-path-step"],
            [[g, str(N), str(D), f"{t:.4f}", f"{ns:.1f}", f"{na:.2f}"] for g, N, D, t, ns, na in rows_N]),
        f"**Horizon** (UAV-UGV, B = {1000 if not quick else 100})\n\n" + _table(
            ["T (s)", "steps", "kernel time (s)", "ns/path-step"],
            [[f"{T:g}", str(n), f"{t:.4f}", f"{ns:.1f}"] for T, n, t, ns in rows_T]),
    ]
    fig = _figure(rows_B, rows_N, rows_T, figures)
    if fig:
        md.append(f"![scaling]({fig})")
    return md, {"B": rows_B, "N": rows_N, "T": rows_T}


def _figure(rows_B, rows_N, rows_T, figures: Path) -> str | None:  # noqa: ANN001
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    figures.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    B = [r[0] for r in rows_B]
    ax[0].loglog(B, [r[1] for r in rows_B], "o-", label="kernel (numba, float64)")
    ax[0].loglog(B, [B_ * 1e-7 for B_ in B], "k:", label="slope 1")
    ax[0].set(xlabel="paths B", ylabel="seconds (T = 1 s)", title="cost vs B")
    for g in ("ring", "random"):
        rs = [r for r in rows_N if r[0] == g]
        ax[1].loglog([r[1] for r in rs], [r[3] for r in rs], "o-", label=g)
    ax[1].set(xlabel="followers N", ylabel="seconds", title="cost vs N")
    ax[2].loglog([r[0] for r in rows_T], [r[2] for r in rows_T], "o-", label="kernel")
    ax[2].set(xlabel="horizon T (s)", ylabel="seconds", title="cost vs horizon")
    for a in ax:
        a.grid(True, which="both", alpha=0.3)
        a.legend()
    fig.tight_layout()
    path = figures / "scaling.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return "figures/benchmarks/scaling.png" if figures.as_posix().endswith("docs/figures/benchmarks") \
        else path.as_posix()


def run_all(quick: bool = False, repeats: int = 5, only: set[str] | None = None,
            figures: Path = Path("docs/figures/benchmarks"), log=print,  # noqa: ANN001
            baseline: Path | None = None) -> str:
    want = lambda k: only is None or k in only  # noqa: E731
    t0 = time.perf_counter()
    info = machine_description()
    sections, res = [], {}
    if want("sim") or want("roofline"):
        md, r = bench_sim(quick, repeats, log)
        res.update(r)
        sections.append(("Simulation: path-steps per second", md))
    if want("roofline") and "sim" in res:
        md, r = bench_roofline(res, quick)
        res["roofline"] = r
        sections.append((f"How close to the hardware (B = {max(res['sim']):,})", md))
    if want("parallel"):
        md, r = bench_parallel(quick, repeats, log)
        res.update(r)
        sections.append(("ParallelEnv step() per second (4 agents)", md))
    if want("vector"):
        md, r = bench_vector(quick, repeats, log)
        res.update(r)
        sections.append(("Batched vector env: agent-steps per second", md))
    if want("noise"):
        md, r = bench_noise(quick, repeats, log)
        res.update(r)
        sections.append(("Wiener increments", md))
    if want("ppo"):
        md, r = bench_ppo(quick, repeats, log)
        res.update(r)
        sections.append(("stable-baselines3 PPO: timesteps per second", md))
    if want("pays"):
        md, r = bench_pays(quick, repeats, log)
        res.update(r)
        sections.append(("The named contracts' call cost", md))
    if want("removed"):
        md, r = bench_removed(quick, repeats, baseline, log)
        res.update(r)
        from benchmarks.removed import TITLE

        sections.append((TITLE, md))
    if want("process"):
        md, r = bench_process(quick, repeats, baseline, log)
        res.update(r)
        sections.append(("Whole processes: wall time and memory", md))
    if want("integrations"):
        md, r = bench_integrations(quick, repeats, log)
        sections.append(("Through the RL clients (full against lean infos)", md))
    if want("scaling"):
        md, r = bench_scaling(quick, repeats, figures, log)
        res["scaling"] = r
        sections.append(("Scaling", md))
    if want("scale"):  # issue 23 item 5: agent-steps/s against N on the task suite (benchmarks/scale.py)
        from benchmarks.scale import bench_scale

        md, r = bench_scale(quick, repeats, log)
        if baseline is not None and not quick:  # the issue's own workload, side by side with its commit
            from benchmarks.scale import render_vs_baseline, scale_vs_baseline

            vs = scale_vs_baseline(baseline, max(3, min(repeats, 5)), log)
            md.append(render_vs_baseline(vs))
            r["scale"]["vs_baseline"] = vs
        res.update(r)
        sections.append(("Scale: agent-steps per second against the number of followers", md))
    info["load average at the end"] = ", ".join(f"{x:.1f}" for x in __import__("os").getloadavg())
    info["wall time of the run"] = f"{time.perf_counter() - t0:.0f} s"
    return render(info, sections, res, quick, repeats)


def _targets(res: dict) -> list[list[str]]:
    rows = []
    if "sim" in res and res["sim"]:
        B = max(res["sim"])
        comp = res["sim"][B]
        for name, need in TARGETS_SIM.items():
            if name in comp.rates:
                r = comp.ratio(PROJECT, name)
                rows.append([f"simulation B = {B:,}: kernel / {name}", f">= {need:g}x", f"{r:.3g}x",
                             "met" if r >= need else "missed"])
        rate = comp.median(PROJECT)
        rows.append([f"simulation B = {B:,}: absolute (context)", "~25 M path-steps/s", f"{rate / 1e6:.3g} M",
                     "met" if rate >= 25e6 else "missed"])
    if "parallel" in res:
        c = res["parallel"]
        f = "PETIC ParallelEnv, fixed valid actions"
        m = "MPE simple_spread (4 agents), fixed actions"
        rows.append(["ParallelEnv fixed actions: absolute", ">= 30,000 step()/s", f"{c.median(f):,.0f}",
                     "met" if c.median(f) >= 30_000 else "missed"])
        rows.append(["ParallelEnv fixed actions / MPE simple_spread", ">= 10x", f"{c.ratio(f, m):.3g}x",
                     "met" if c.ratio(f, m) >= 10 else "missed"])
    if "vector" in res and "PeticVectorEnv B=8192" in res["vector"].rates:
        v = res["vector"].median("PeticVectorEnv B=8192")
        rows.append(["vector env B = 8192 (float64): absolute (restated in issue 22: the 10 M target was met only "
                     "with the generated lane loops, removed; they made no user workload 1.5x faster)",
                     f">= {VECTOR_TARGET / 1e6:g} M agent-steps/s", f"{v / 1e6:.3g} M",
                     "met" if v >= VECTOR_TARGET else "missed"])
    if "scale" in res:  # issue 23 item 5 (benchmarks/scale.py): the vector env at N = 128, 256
        from benchmarks.scale import target_rows

        rows += target_rows(res["scale"])
    if "pays" in res:
        c = res["pays"]["calls"]
        a, b = list(c.rates)
        r = c.ratio(a, b)
        rows.append(["named contracts: a call with one structref / with 30 positional arrays", ">= 0.95x "
                     "(costs < 5 %)", f"{r:.3g}x", "met" if r >= 0.95 else "missed"])
    if "removed" in res:
        from benchmarks.removed import KEEP_RATIO, render_rows

        for row in render_rows(res["removed"]):
            rows.append([f"issue 22, removed machinery: {row[0]}, before / after (context: kept only at >= "
                         f"{KEEP_RATIO:g}x)", f"< {KEEP_RATIO:g}x", row[3],
                         "removal confirmed" if float(row[3].rstrip("x")) < KEEP_RATIO else "REVISIT: it paid"])
    if "process" in res:
        p = res["process"]
        med = statistics.median
        r = med(p["simulate"]["plain numpy EM script"]) / med(p["simulate"]["petic simulate"])
        rows.append([f"`petic simulate` whole process (B = {p['B']:,}, T = 5 s, fixed, certified) / plain "
                     "batched numpy EM script", ">= 4x", f"{r:.3g}x", "met" if r >= 4 else "missed"])
        for name, v in p["example"].items():
            rows.append([f"`petic example` wall time, {name} (context)", "before / after", f"{med(v):.0f} s", ""])
        for b, rr in p["rss"].items():
            rows.append([f"`petic simulate --paths {b:,}` peak RSS", "< 1.5 GB", f"{rr['rss'] / 2**30:.2f} GB",
                         "met" if rr["rss"] < 1.5 * 2**30 else "missed"])
    if "ppo" in res:
        for phase, need in (("rollout", 3.0), ("train", 1.5)):
            c = res["ppo"][phase]
            a, b, *ceiling = list(c.rates)
            r = c.ratio(a, b)
            rows.append([f"SB3 PPO {phase}: batched / DummyVecEnv", f">= {need:g}x", f"{r:.3g}x",
                         "met" if r >= need else "missed"])
            if ceiling:
                rows.append([f"SB3 PPO {phase}: zero-cost VecEnv / DummyVecEnv (ceiling, context)",
                             f"(>= {need:g}x possible?)", f"{c.ratio(ceiling[0], b):.3g}x",
                             "reachable" if c.ratio(ceiling[0], b) >= need else "out of reach"])
    return rows


def render(info: dict, sections: list, res: dict, quick: bool, repeats: int) -> str:
    parts = ["# Benchmarks", "",
             "Generated by `python -m benchmarks` (also `petic bench`); every comparison below ran in **one "
             "process**, its contenders alternating round by round (the order rotates each round), after one "
             f"warm-up round; figures are medians of {repeats} rounds with the min - max range. The machine is "
             "shared with other jobs, so absolute rates are noisy and the ratios of medians measured side by side "
             "are what the targets judge." + (" **Quick mode: tiny sizes, numbers are not meaningful.**" if quick
                                               else ""), "",
             "## Machine", "", _table(["", ""], [[k, str(v)] for k, v in info.items()]), "",
             "## Problem", "",
             "The paper's UAV-UGV scenario (section IV; leader and 4 followers, D = 26 stacked states, one shared "
             "Wiener process), analysis model (03), Euler-Maruyama, dt = 0.003, T = 5 s (1667 steps), "
             "fixed-period impulses (00) every Delta = 0.009 (555 impulses), with the printed PETIC constants and "
             f"the stabilising uniform gain k_i = {sim.BENCH_GAIN} (the printed gains diverge under fixed-period "
             "impulses, `docs/conventions.md`). Every contender produces the final states and E|y|^2 at the "
             "sampling instants. Per-path contenders loop over a subset of the paths (noted); their rate per "
             "path-step does not depend on B.", ""]
    if "accuracy" in res:
        a = res["accuracy"]
        parts += ["## Accuracy of the engines", "", _table(["check", "value"], [
            [f"fast vs reference engine, same seed (B = {a['B']}): max relative difference of E|y|^2",
             f"{a['fast_vs_reference']:.2e}"],
            ["torch vs reference engine, same seed", f"{a['torch_vs_reference']:.2e}"],
            ["impulse counts of every path equal on all three engines", "yes" if a["events_equal"] else "NO"]]), "",
            "`tests/test_engines.py` checks every engine against the reference on every registered variant.", ""]
    t = _targets(res)
    if t:
        parts += ["## Targets", "", _table(["target", "required", "measured", "status"], t), ""]
    for title, md in sections:
        parts += [f"## {title}", ""]
        for block in md:
            parts += [block, ""]
    parts += [analysis(res)]
    return "\n".join(parts)


def analysis(res: dict) -> str:
    """The closing section: where the time goes (figures from this run where it has them)."""
    med = statistics.median

    def get(fn, default: str = "n/a") -> str:  # noqa: ANN001
        try:
            return fn()
        except (KeyError, ValueError, ZeroDivisionError, StopIteration, TypeError, AttributeError):
            return default

    B = max(res["sim"]) if res.get("sim") else None
    sim = res["sim"][B] if B else None
    fast = PROJECT
    ref_ratio = get(lambda: f"{sim.ratio(fast, next(k for k in sim.rates if 'reference engine' in k)):.3g}x")
    torch_ratio = get(lambda: f"{sim.ratio(fast, next(k for k in sim.rates if 'torch engine' in k)):.3g}x")
    roof = res.get("roofline", {})
    proc = res.get("process", {}).get("simulate", {})
    from benchmarks.process import STARTUP

    t_sim = get(lambda: f"{med(proc['petic simulate']):.2f} s")
    t_start = get(lambda: f"{med(proc[STARTUP]):.2f} s")
    ppo = res.get("ppo", {}).get("rollout")
    ceiling_us = get(lambda: "{:.0f} us".format(16e6 / ppo.median(next(k for k in ppo.rates if "batched" in k))
                                                - 16e6 / ppo.median(next(k for k in ppo.rates if "zero-cost" in k))))
    return f"""## Where the time goes, and what would close the gaps

**Batched simulation (the fast engine).** `engines/fast.py: _run_block` advances a block of steps for every
path in one numba call: the paths in cache-resident chunks of up to 256 held as `(D, C)` rows, so every
inner loop runs over paths and vectorises; the drift and diffusion as two-entry (ELL) or CSR rows of the
plan (`engines/rows.py`); the nonlinearity terms from the registry of `laws/nonlinearity.py`, the sine
through libm's `math.sin` (the branch-free polynomial sine was removed in issue 22: 1.26x on the kernel, no
user workload 1.5x faster, section "Removed in issue 22"); chunks in parallel threads (`prange`); the next
block of Wiener increments
drawn by numba's `Generator` (NumPy's numbers, section "Wiener increments") in a background thread while
the kernel runs. Every field of its `SimPlan`/`SimState` structrefs is read once into a local at the top
of the call: a structref field read inside a loop touches a reference count and kept the loops from
vectorising. The kernel's useful flops are {roof.get('useful_frac', 'n/a')} of the float64 matmul rate and
its DRAM traffic {roof.get('dram_frac', 'n/a')} of the copy bandwidth (roofline table): it is bound by its
instruction count, not by memory. At B = {B or 0:,} the reference engine (a few dozen NumPy calls per step
on `(B, D)` arrays) is {ref_ratio} slower, the torch engine (the dense formulation, on this CPU) {torch_ratio};
the torch engine is there for GPUs, where it has not been measured (no GPU in this project's machines).

**A whole `petic simulate`.** Of the {t_sim} of `petic simulate` at B = {res.get("process", {}).get("B", 0):,} (median of the
process section), {t_start} is the start-up alone (the interpreter, NumPy, SciPy and numba imported, the
scenario registry read); numba's first call in a process then sets up its target context and loads the
cached machine code, and the rest is the simulation itself. The structrefs are built by constructors
compiled with `cache=True` (`engines/structs.py`): numba's own proxy constructors are compiled anew in
every process, which cost about 1 s per run before this was changed (the same command went from 2.5 to
about 1.8 s, measured with `/usr/bin/time`, three runs after a warm-up). The plain script pays the same
imports; per path-step the kernel is {get(lambda: f"{sim.ratio(fast, next(k for k in sim.rates if 'plain batched' in k)):.3g}x")}
faster than its loop (simulation table).

**ParallelEnv (B = 1).** A `step()` is one sampling period: the PETM decision, the impulse (00), three SDE
sub-steps, the reward, 4 observations and 4 info dicts. The numpy reference path (row above) spends it in a
few dozen NumPy calls on arrays of 1 to 26 numbers. The default path (`envs/kernel.py`) does the whole step
in one numba call, the same chunked step `_chunk` as the vector env with a chunk of one env (the single-env
scalar loops `_env1` were removed in issue 22: 1.25x on `step()`/s, no user workload 1.5x faster, section
"Removed in issue 22"). The rest of a `step()` is PettingZoo's dict API: the action dict, 4
observation arrays and 4 info dicts. `infos="lean"` and `infos="none"` (`docs/environments.md`) cut that
part, which matters under the RL clients' wrappers (section "Through the RL clients").

**Vector env (B = 8192).** The compiled step `_chunk` over chunks of envs, the state as `(D, B)` so the
loops over envs vectorise, chunks on both cores from 256 envs (`prange`), the drift and diffusion as the
plan's ELL/CSR rows, the Wiener increments topped up per env stream by one parallel compiled call. With
every agent firing each period, two stretches of each episode compute on subnormal numbers (squares of
decaying components below about 1e-154, later the components themselves below 1e-308); every operation on a
subnormal takes a microcode assist, and the code keeps IEEE gradual underflow. Issue 22 removed the lane
loops generated per scenario (`envs/fused.py`, 1.21x on this row) and the opt-in MXCSR flush of subnormals
(`fpenv.py`, `flush_subnormals=True`, 1.23x): neither made a user workload 1.5x faster (section "Removed in
issue 22"), so the 10 M agent-steps/s met only with the lane loops is restated (Targets). The rounds of the
vector rows are whole episodes, so each round does the same work.

**SB3 PPO.** Once the env is batched, rollout collection is dominated by SB3's own per-step work: the
zero-cost VecEnv row (constant arrays, no simulation) is the ceiling any environment could reach under
`collect_rollouts`. In this run the batched env's vector step of 16 envs cost {ceiling_us} more than the
zero-cost VecEnv's; its compiled call takes about 30 us of that in a tight loop, and the rest is SB3 and
torch running slower beside it (the caches and branch predictors are shared with the policy's forward
pass; earlier releases measured this around `policy.forward`). The rollout ratio moves with the machine's
state: per-round ratios within one run spread by about a third, and the 3x target lies inside the
run-to-run spread. The PPO section run back to back on the code before the architecture change (commit
4a93c02) and after it, under the same load, gave 2.97x and 2.96x. What would raise the ratio further:
fewer instructions per step on both sides of the call, or a leaner `collect_rollouts` (SB3's).
"""
