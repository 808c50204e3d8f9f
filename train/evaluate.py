"""Evaluate one policy (``petic evaluate --policy NAME --episodes E``).

``NAME`` is a reference policy of :mod:`agents` (``petm``, ``fixed``,
``always``, ``never``), ``petm:<preset>`` for the PETM with another preset's
parameters (e.g. ``petm:petic`` for the printed ones), or a training run
folder (``runs/ppo_agent_trigger_uav_ugv_s1``). It prints and writes (``--json``)
the metrics of :mod:`train.evaluation` with 95 % confidence intervals, and
checks the theory on the run:

* the minimum inter-event time of the PETM stays :math:`\\ge \\Delta` (no Zeno);
* how often the Monte Carlo :math:`\\mathbb{E}|y(t)|^2` at the sampling instants
  exceeds the bound :math:`M e^{-\\gamma t}\\mathbb{E}|y(0)|^2` of Theorems 1-2
  (``M`` from :func:`petic_env.theory.analyse`), counting an instant only when
  the lower end of its 95 % confidence interval is above the bound.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from train.args import parse
from train.evaluation import METRICS, evaluate_policy, summarize


@dataclass
class Args:
    """Evaluate a reference or trained policy on held-out episodes."""

    policy: str = field(default="petm", metadata={"help": "petm | petm:<preset> | fixed | always | never | RUN_DIR"})
    episodes: int = field(default=100, metadata={"help": "episodes (seeds eval_seed ...)"})
    eval_seed: int = field(default=10_000, metadata={"help": "first episode seed"})
    scenario: str = field(default="uav_ugv", metadata={"help": "built-in scenario or a scenario file"})
    controller: str = field(default="", metadata={"help": "reference preset of the env (default: certified, else first)"})
    period: int = field(default=1, metadata={"help": "for fixed: every k sampling instants"})
    horizon: float = field(default=0.0, metadata={"help": "episode length in seconds (0: the scenario's)"})
    json: str = field(default="", metadata={"help": "write the metrics to this JSON file"})
    deterministic: bool = field(default=False, metadata={"help": "trained policies: act with the mode instead of "
                                                         "sampling (seeded by --eval-seed)"})


def resolve(args: Args) -> tuple[str, Any, dict[str, Any], str]:
    """``(view, policy, env_kwargs, label)`` for ``args.policy``."""
    from agents import REFERENCE_POLICIES, make_reference_policy
    from petic_env.envs import PeticGymEnv

    kw: dict[str, Any] = {"scenario": args.scenario}
    if args.horizon > 0:
        kw["horizon"] = args.horizon
    name = args.policy
    if name.split(":")[0] in REFERENCE_POLICIES:
        base, _, preset = name.partition(":")
        ctrl = preset or args.controller
        if ctrl:
            kw["controller"] = ctrl
        env = PeticGymEnv("agent_trigger", **kw)
        return "agent_trigger", make_reference_policy(base, env, period=args.period), kw, name
    run_dir = Path(name)
    from train.common import load_policy, run_info, run_view

    info = run_info(run_dir)
    pol = load_policy(run_dir, deterministic=args.deterministic) if info.get("kind") != "rllib" \
        else load_policy(run_dir)
    if hasattr(pol, "seed"):
        pol.seed(args.eval_seed)
    ref = info.get("reference") or info.get("args", {}).get("controller")
    if ref:
        kw["controller"] = ref
    return run_view(run_dir), pol, kw, run_dir.name


def bound_check(kw: dict[str, Any], metrics: dict[str, np.ndarray]) -> dict[str, Any]:
    """Compare the Monte Carlo mean square at the sampling instants with Theorem 1/2's bound."""
    from petic_env.envs.core import EnvConfig
    from petic_env.theory import analyse

    cfg = EnvConfig(**kw)
    rep = analyse(cfg.scenario, cfg.resolved)
    M, gamma = rep.quantities.get("M", math.nan), cfg.resolved.decay_rate
    from petic_env.dynamics import StackedModel

    model = StackedModel.build(cfg.scenario, cfg.model)
    y0 = model.virtual(model.initial_state[None])  # (1, N, m), deterministic initial value
    ms0 = float(np.sum(y0 ** 2))
    sq, t = metrics["sq"], metrics["times"][0]
    mean = sq.mean(axis=0)
    half = 1.96 * sq.std(axis=0, ddof=1) / math.sqrt(sq.shape[0]) if sq.shape[0] > 1 else np.zeros_like(mean)
    bound = M * np.exp(-gamma * t) * ms0
    exceed = (mean - half) > bound
    return {"M": M, "gamma": gamma, "E|y(0)|^2": ms0, "theorem_conditions_hold": bool(rep.certified),
            "instants": int(t.size), "instants_bound_exceeded": int(exceed.sum()),
            "fraction_exceeded": float(exceed.mean()) if t.size else math.nan}


def main(argv: Sequence[str] | None = None) -> int:
    args = parse(Args, argv)
    view, policy, kw, label = resolve(args)
    seeds = list(range(args.eval_seed, args.eval_seed + args.episodes))
    metrics = evaluate_policy(policy, view, kw, seeds, record_mean_square=True)
    from petic_env.envs.core import EnvConfig

    Delta = EnvConfig(**kw).resolved.sampling_period
    result: dict[str, Any] = {"policy": label, "episodes": args.episodes, "seeds": [seeds[0], seeds[-1]]}
    print(f"{label}: {args.episodes} episodes (seeds {seeds[0]}..{seeds[-1]})")
    for m in METRICS:
        mean, half, n = summarize(metrics[m])
        result[m] = {"mean": mean, "ci95": half, "n": n}
        print(f"  {m:14s} {mean:12.5g} ± {half:.3g}  (n = {n})")
    mins = metrics["min_interval"][np.isfinite(metrics["min_interval"])]
    result["min_inter_event_time"] = float(mins.min()) if mins.size else None
    result["no_zeno"] = bool(mins.size == 0 or mins.min() >= Delta - 1e-12)
    print(f"  minimum inter-event time {result['min_inter_event_time']} (Delta = {Delta}): "
          f"{'>= Delta, no Zeno' if result['no_zeno'] else 'BELOW Delta'}")
    try:
        result["bound"] = bound_check(kw, metrics)
        b = result["bound"]
        print(f"  bound M e^(-gamma t) E|y(0)|^2 with M = {b['M']:.4g}, gamma = {b['gamma']:g} "
              f"(theorem's conditions {'hold' if b['theorem_conditions_hold'] else 'do NOT hold'}): exceeded at "
              f"{b['instants_bound_exceeded']} of {b['instants']} sampling instants")
    except ImportError:
        result["bound"] = None
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
