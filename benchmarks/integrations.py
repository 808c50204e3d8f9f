"""Steps/s through the RL clients' own wrappers, full against lean infos (``docs/integrations.md``).

:func:`integration_rows` measures, in one process and in alternating rounds
(:func:`benchmarks.harness.alternate`), TorchRL's ``PettingZooWrapper`` over the
ParallelEnv with full, lean (``infos="lean"``) and no infos (``infos="none"``), TorchRL's
``GymEnv`` on a registered id with both, skrl's PettingZoo wrapper with both,
and the raw ParallelEnv with both (constant actions; TorchRL's rollouts draw
random actions from the action spec, skrl's steps take constant ones). The clients that are not
installed are left out. Run alone: ``python -m benchmarks.integrations``.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable

import numpy as np

from benchmarks.harness import Comparison, alternate

__all__ = ["HEADER", "integration_comparison", "integration_rows"]

HEADER = ["client and infos", "env steps/s (median)", "min - max", "rounds", "ratio to TorchRL full", "note"]
ENV = {"controller": "certified", "seed": 0}  # the default env: 555-step episodes of the paper's example


def _torchrl_parallel(infos: str, n_steps: int) -> Callable[[], float]:
    import torch

    from petic_env.integrations.torchrl import make_parallel_env

    env = make_parallel_env(controller=ENV["controller"], infos=infos, seed=ENV["seed"])
    torch.manual_seed(0)

    def run() -> float:
        env.rollout(n_steps, break_when_any_done=False)
        return float(n_steps)

    return run


def _torchrl_gym(infos: str, n_steps: int) -> Callable[[], float]:
    from petic_env.integrations.torchrl import make_gym_env

    env = make_gym_env("petic_env/PETIC-AgentTrigger-v0", infos=infos)
    env.set_seed(ENV["seed"])

    def run() -> float:
        env.rollout(n_steps, break_when_any_done=False)
        return float(n_steps)

    return run


def _skrl_parallel(infos: str, n_steps: int) -> Callable[[], float]:
    import torch

    from petic_env.integrations.skrl import make_parallel_env

    env = make_parallel_env(controller=ENV["controller"], infos=infos)
    env.reset()
    acts = {a: torch.zeros((1, 1), dtype=torch.int64) for a in env.possible_agents}

    def run() -> float:
        for _ in range(n_steps):
            _, _, term, trunc, _ = env.step(acts)
            if any(bool(t.any()) for t in trunc.values()):
                env.reset()
        return float(n_steps)

    return run


def _raw_parallel(infos: str, n_steps: int) -> Callable[[], float]:
    from petic_env.envs import parallel_env

    env = parallel_env(controller=ENV["controller"], infos=infos)
    env.reset(seed=ENV["seed"])
    acts = dict.fromkeys(env.possible_agents, 0)

    def run() -> float:
        for _ in range(n_steps):
            env.step(acts)
            if not env.agents:
                env.reset()
        return float(n_steps)

    return run


def integration_comparison(repeats: int = 5, n_steps: int = 300, log: Callable[[str], None] | None = print,
                           slices: int = 3) -> Comparison:
    """The contenders of the installed clients, alternated over ``repeats`` rounds, each of ``slices``
    interleaved runs of ``n_steps`` env steps per contender (the TorchRL wrapper is ~50x slower than the raw
    env, so the contenders' runs differ in length and meet this machine's slow periods unevenly)."""
    makers: dict[str, tuple[str, Callable]] = {"TorchRL PettingZooWrapper": ("torchrl", _torchrl_parallel),
                                              "TorchRL GymEnv (AgentTrigger id)": ("torchrl", _torchrl_gym),
                                              "skrl PettingZooWrapper": ("skrl", _skrl_parallel),
                                              "raw ParallelEnv": ("numpy", _raw_parallel)}
    contenders: dict[str, Callable[[], float]] = {}
    for name, (module, make) in makers.items():
        if importlib.util.find_spec(module) is None:
            continue
        for infos in ("full", "lean") + (("none",) if make is _torchrl_parallel else ()):
            contenders[f"{name}, {infos} infos"] = make(infos, n_steps)
    return alternate("clients", "env steps/s", contenders, repeats=repeats, log=log, slices=slices)


def integration_rows(repeats: int = 5, n_steps: int = 300, log: Callable[[str], None] | None = print,
                     slices: int = 3) -> list[list[str]]:
    """Table rows (:data:`HEADER`): steps/s through each installed client, full and lean infos (and, for
    TorchRL's PettingZoo wrapper, ``infos="none"``: no info entry at all)."""
    comp = integration_comparison(repeats, n_steps, log, slices)
    base = "TorchRL PettingZooWrapper, full infos"
    rows = comp.rows(base if base in comp.rates else None)
    for row in rows:
        if base not in comp.rates:
            row.insert(4, "")
        name = row[0]
        if name.endswith(("lean infos", "none infos")):
            full = name.replace("lean", "full").replace("none", "full")
            med, lo, hi = comp.round_ratios(name, full)
            row[-1] = f"{name.rsplit(', ', 1)[1].split()[0]}/full {med:.2f}x (rounds {lo:.2f}-{hi:.2f})"
    return rows


def _main() -> None:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5, help="alternating rounds")
    p.add_argument("--steps", type=int, default=300, help="env steps per contender and slice")
    p.add_argument("--slices", type=int, default=3, help="interleaved runs per contender and round")
    a = p.parse_args()
    rows = integration_rows(a.repeats, a.steps, slices=a.slices)
    print("| " + " | ".join(HEADER) + " |")
    print("|" + "---|" * len(HEADER))
    for r in rows:
        print("| " + " | ".join(r) + " |")
    print(f"(numpy {np.__version__})")


if __name__ == "__main__":
    _main()
