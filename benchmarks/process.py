"""Whole-process rows: a command as a user runs it, timed (wall clock) and its peak memory (RSS), in a fresh
interpreter each time, the contenders alternating.

* ``petic simulate`` (B = 10,000, T = 5 s, fixed-period impulses, the ``certified`` preset) against a plain
  batched numpy Euler-Maruyama loop of the same system run as a script (target: >= 4x), beside three
  start-up rows: ``petic simulate --paths 10`` (the default run at B = 10: start-up-dominated), the start-up
  alone as a command pays it (``petic simulate --paths 1`` over 0.05 s: the imports, numba's runtime and
  the cached kernels loaded, not numba's compiler set-up (``petic_env.engines``), a few steps simulated) and
  ``import petic_env.cli`` alone (what every command pays before its own imports; issue 22: under 0.8 s with
  the rest);
* ``petic example`` (the main job), this checkout and, with ``--baseline DIR``, another checkout of the
  project (the commit before a change): before and after; and the start-up side by side, ``petic simulate
  --paths 10`` of each checkout with numba's import alone as the floor (:func:`startup_times`);
* the peak RSS of ``petic simulate`` at B = 10^4, 10^5, 10^6 (target: under 1.5 GB at every B).

Each run is ``python -c <wrapper>`` where the wrapper starts the command as its only child and reports the
child's ``ru_maxrss`` (``resource.RUSAGE_CHILDREN``), so interpreter start-up, imports and compilation (cached)
are part of the time, as for a user; as for an installed package, the bytecode of the Python sources is
cached (:data:`PYCACHE`, written by the warm-up runs), whatever ``PYTHONDONTWRITEBYTECODE`` says.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
#: The start-up rows of :func:`simulate_vs_plain` (names, used by ``benchmarks/run.py``).
SIM10 = "`petic simulate --paths 10` (the default run at B = 10: start-up-dominated)"
STARTUP = ("start-up alone: `petic simulate --paths 1 --horizon 0.05` (imports, numba's runtime, cached kernels "
           "loaded; 17 steps)")
IMPORT = "`python -c 'import petic_env.cli'` alone (context: what every command pays first)"
#: The floor of :func:`startup_times`: numba's import alone, which every command that simulates pays.
NUMBA_FLOOR = "`python -c 'import numba'` alone (the floor)"

_WRAPPER = """
import json, resource, subprocess, sys, time
t = time.perf_counter()
p = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
dt = time.perf_counter() - t
print(json.dumps({"rc": p.returncode, "s": dt, "rss": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024,
                  "err": p.stderr[-2000:]}))
"""

PLAIN_EM = """
import math, sys, numpy as np
sys.path.insert(0, {repo!r})
import petic_env as pe
from petic_env.engines.plan import KernelPlan
B, T = {B}, {T}
sc = pe.load_scenario("uav_ugv"); c = sc.controller("certified")
p = KernelPlan.build(sc, c); sm = p.model
AT, GT, MT = p.A.T.copy(), p.G.T.copy(), p.M.T.copy()
si, so, sa, sf = p.terms[:4]
rng = np.random.default_rng(0)
S = np.array(np.broadcast_to(sm.initial_state, (B, p.D)))
dt, sq = p.dt, math.sqrt(p.dt)
ms = []
for k in range(1, max(1, math.ceil(T / dt - 1e-9)) + 1):
    dW = rng.standard_normal((B, 1)) * sq
    drift = S @ AT
    drift[:, so] += sa * np.sin(sf * S[:, si])
    S = S + drift * dt + (S @ GT) * dW
    if k % p.q == 0:
        t = k * dt
        S[:, sm.n0:] += (S @ MT - p.mc) * (p.gains * np.exp(-p.alpha * (p.offset + p.power * t)))[p.agent_of]
    y = S @ p.Y.T - p.yc
    ms.append(np.einsum("bk,bk->b", y, y).mean())
print(ms[-1])
"""


def run(cmd: list[str], cwd: Path, env: dict | None = None, timeout: float = 3600) -> dict:
    """Wall time (s) and peak RSS (bytes) of ``cmd`` run as the only child of a fresh wrapper interpreter."""
    out = subprocess.run([sys.executable, "-c", _WRAPPER, *cmd], cwd=cwd, env=env, capture_output=True, text=True,
                         timeout=timeout)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    if res["rc"] != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed (exit {res['rc']}): {res['err']}")
    return res


#: Where the timed interpreters keep their bytecode (the warm-up runs write it): an installed package has its
#: ``.pyc`` files, so a timed run does not compile petic-env's sources again, even where the benchmark runs
#: with ``PYTHONDONTWRITEBYTECODE`` set (about 0.1 s of every command otherwise); outside the checkouts.
PYCACHE = Path(tempfile.gettempdir()) / "petic-env-bench-pycache"


def checkout_env(checkout: Path) -> dict:
    """The environment that makes ``python -m petic_env.cli`` run ``checkout``'s code, its bytecode cached
    (:data:`PYCACHE`) as an installed package's is."""
    env = {**os.environ, "PYTHONPATH": str(checkout), "PYTHONPYCACHEPREFIX": str(PYCACHE)}
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def petic(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "petic_env.cli", *args]


def simulate_vs_plain(B: int, T: float, repeats: int, log) -> dict:  # noqa: ANN001
    """Alternating rounds of ``petic simulate`` and the plain numpy loop; medians of the wall times."""
    sim_cmd = petic(["simulate", "--controller", "fixed", "--preset", "certified", "--paths", str(B),
                     "--horizon", str(T), "--seed", "0", "--no-progress"])
    with tempfile.TemporaryDirectory() as tmp:
        script = Path(tmp) / "plain_em.py"
        script.write_text(PLAIN_EM.format(repo=str(REPO), B=B, T=T))
        plain_cmd = [sys.executable, str(script)]
        run(sim_cmd, REPO, checkout_env(REPO))  # warm-up: compiled kernels cached
        order = [("petic simulate", sim_cmd), ("plain numpy EM script", plain_cmd),
                 (SIM10, petic(["simulate", "--paths", "10", "--no-progress"])),
                 (STARTUP, petic(["simulate", "--paths", "1", "--horizon", "0.05", "--no-progress"])),
                 (IMPORT, [sys.executable, "-c", "import petic_env.cli"])]
        run(order[2][1], REPO, checkout_env(REPO))  # warm-up of the default (PETM) run's kernels
        times: dict[str, list[float]] = {name: [] for name, _ in order}
        for r in range(repeats):
            for name, cmd in (order if r % 2 == 0 else order[::-1]):
                times[name].append(run(cmd, REPO, checkout_env(REPO))["s"])
                log(f"  [process] {name}: {times[name][-1]:.2f} s")
    return times


def example_times(checkouts: dict[str, Path], repeats: int, paths: int, log) -> dict:  # noqa: ANN001
    """``petic example`` wall time for each checkout (alternating rounds, each after one warm-up run)."""
    times: dict[str, list[float]] = {k: [] for k in checkouts}
    with tempfile.TemporaryDirectory() as tmp:
        def cmd(name: str) -> list[str]:
            return petic(["example", "--paths", str(paths), "--out", str(Path(tmp) / name), "--no-progress"])
        for name, path in checkouts.items():  # warm-up: the checkout's kernels compiled and cached
            run(cmd(name), path, checkout_env(path))
        for r in range(repeats):
            names = list(checkouts) if r % 2 == 0 else list(checkouts)[::-1]
            for name in names:
                times[name].append(run(cmd(name), checkouts[name], checkout_env(checkouts[name]))["s"])
                log(f"  [process] petic example ({name}): {times[name][-1]:.1f} s")
    return times


def startup_times(checkouts: dict[str, Path], rounds: int, log) -> dict:  # noqa: ANN001
    """``petic simulate --paths 10`` of each checkout and ``python -c "import numba"`` (the floor no checkout goes
    under), alternating round by round after one warm-up run each: the start-up side by side (issue 22, item 6)."""
    cmds = {f"`petic simulate --paths 10`, {name}": (petic(["simulate", "--paths", "10", "--no-progress"]), path)
            for name, path in checkouts.items()}
    cmds[NUMBA_FLOOR] = ([sys.executable, "-c", "import numba"], REPO)
    for cmd, path in cmds.values():
        run(cmd, path, checkout_env(path))
    times: dict[str, list[float]] = {k: [] for k in cmds}
    for r in range(rounds):
        names = list(cmds) if r % 2 == 0 else list(cmds)[::-1]
        for name in names:
            cmd, path = cmds[name]
            times[name].append(run(cmd, path, checkout_env(path))["s"])
        log(f"  [process] start-up round {r + 1}/{rounds}: "
            + ", ".join(f"{k.split(', ')[-1]} {v[-1]:.2f} s" for k, v in times.items()))
    return times


def peak_rss(Bs: tuple[int, ...], log) -> dict[int, dict]:  # noqa: ANN001
    """Peak RSS and wall time of ``petic simulate --paths B`` on the default settings (after a warm-up)."""
    run(petic(["simulate", "--paths", "10", "--no-progress"]), REPO, checkout_env(REPO))
    out = {}
    for B in Bs:
        t = time.perf_counter()
        out[B] = run(petic(["simulate", "--paths", str(B), "--no-progress"]), REPO, checkout_env(REPO))
        log(f"  [process] petic simulate --paths {B:,}: {out[B]['rss'] / 2**20:.0f} MiB, "
            f"{time.perf_counter() - t:.1f} s")
    return out
