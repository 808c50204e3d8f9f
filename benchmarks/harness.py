"""Timing harness: alternate contenders, medians of >= 5 rounds, machine description and roofline probes."""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Comparison", "alternate", "machine_description", "matmul_gflops", "memory_bandwidth"]


@dataclass
class Comparison:
    """Rates (work units per second) of each contender over the rounds, in one process."""

    title: str
    unit: str
    rates: dict[str, list[float]] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)

    def median(self, name: str) -> float:
        return statistics.median(self.rates[name])

    def ratio(self, a: str, b: str) -> float:
        """Median rate of ``a`` over median rate of ``b``."""
        return self.median(a) / self.median(b)

    def round_ratios(self, a: str, b: str) -> tuple[float, float, float]:
        """Median, min and max of the per-round ratios ``a/b`` (each pair measured back to back)."""
        r = [x / y for x, y in zip(self.rates[a], self.rates[b], strict=False)]
        return statistics.median(r), min(r), max(r)

    def rows(self, baseline: str | None = None) -> list[list[str]]:
        out = []
        for name, v in self.rates.items():
            row = [name, _fmt(statistics.median(v)), f"{_fmt(min(v))} - {_fmt(max(v))}", str(len(v))]
            if baseline is not None:
                row.append(f"{self.ratio(name, baseline):.3g}x")
            row.append(self.notes.get(name, ""))
            out.append(row)
        return out


def _fmt(x: float) -> str:
    if x >= 1e9:
        return f"{x / 1e9:.3g} G"
    if x >= 1e6:
        return f"{x / 1e6:.3g} M"
    if x >= 1e3:
        return f"{x / 1e3:.3g} k"
    return f"{x:.3g}"


def alternate(title: str, unit: str, contenders: dict[str, Callable[[], float]], repeats: int = 5,
              warmup: int = 1, log: Callable[[str], None] | None = print, slices: int = 1) -> Comparison:
    """Run every contender once per round, rotating the order each round; each returns its work units.

    With ``slices`` > 1 a round runs every contender ``slices`` times, interleaved (the order rotating
    each slice), and records each one's total work over its total time: the machine here has slow
    periods of a fraction of a second to seconds, and contenders whose calls differ in length would
    otherwise meet them in different proportions. A warm-up round (not recorded) compiles kernels and
    fills caches.
    """
    if slices < 1:
        raise ValueError(f"slices: expected an integer >= 1, got {slices!r}")
    comp = Comparison(title, unit, {name: [] for name in contenders})
    names = list(contenders)
    for r in range(warmup + repeats):
        work = dict.fromkeys(names, 0.0)
        el = dict.fromkeys(names, 0.0)
        for k in range(slices):
            j = (r * slices + k) % len(names)
            for name in names[j:] + names[:j]:
                t0 = time.perf_counter()
                work[name] += contenders[name]()
                el[name] += time.perf_counter() - t0
        if r >= warmup:
            for name in names:
                comp.rates[name].append(work[name] / el[name])
        if log and r >= warmup:
            log(f"  [{title}] round {r - warmup + 1}/{repeats}: " +
                ", ".join(f"{n} {_fmt(comp.rates[n][-1])}" for n in names))
    return comp


def matmul_gflops(n: int = 1024, dtype: type = np.float64, repeats: int = 5) -> float:
    """Best measured dense matmul throughput of numpy's BLAS on this machine (GFLOP/s)."""
    a = np.random.default_rng(0).standard_normal((n, n)).astype(dtype)
    a @ a
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ a
        best = max(best, 2 * n ** 3 / (time.perf_counter() - t0) / 1e9)
    return best


def memory_bandwidth(mb: int = 256, repeats: int = 5) -> float:
    """Best measured copy bandwidth (GB/s, read + write) of a ``mb`` MB array."""
    a = np.ones(mb * (1 << 20) // 8)
    b = np.empty_like(a)
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.copyto(b, a)
        best = max(best, 2 * a.nbytes / (time.perf_counter() - t0) / 1e9)
    return best


def machine_description() -> dict[str, str]:
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    info = {"cpu": cpu, "cores": str(os.cpu_count()), "python": platform.python_version(),
            "platform": platform.platform(), "numpy": np.__version__}
    try:
        info["load average (1, 5, 15 min)"] = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        pass
    for mod in ("numba", "torch", "torchsde", "sdeint", "pettingzoo", "mpe2", "stable_baselines3"):
        try:
            info[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001 - optional
            info[mod] = "not installed"
    return info
