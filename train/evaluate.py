"""Evaluate one policy (``petic evaluate --policy NAME --episodes E``).

``NAME`` is a reference policy of :mod:`agents` (``petm``, ``fixed``,
``always``, ``never``, ``burst[:K]``, ``dynamic``: Girard's dynamic trigger at its defaults,
:class:`agents.DynamicPETMPolicy`), ``petm:<preset>`` (``dynamic:<preset>``) for the PETM with another preset's
parameters (e.g. ``petm:petic`` for the printed ones), or a training run
folder (``runs/ppo_agent_trigger_uav_ugv_s1``). It prints and writes (``--json``)
the metrics of :mod:`train.evaluation` with 95 % confidence intervals, and
checks the theory on the run:

* converged episodes (``--eps``), the fitted decay rate of the mean square next to the policy's certified rate
  (:func:`train.evaluation.policy_bound`), and the mean over episodes against that bound;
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

from petic_env.errors import ConfigError, check_float, check_int, check_seed
from petic_env.safeio import atomic_write_text, prepare_output_file, run_command
from train.args import check_episode, check_horizon, parse
from train.evaluation import METRICS, evaluate_policy, summarize

POLICY_NAMES = ("petm, petm:<preset>, fixed, always, never, burst, burst:<K>, dynamic, dynamic:<preset>, or a "
                "training run folder")


@dataclass
class Args:
    """Evaluate a reference or trained policy on held-out episodes."""

    policy: str = field(default="petm", metadata={"help": "petm | petm:<preset> | fixed | always | never | burst[:K] | "
                                                               "dynamic | dynamic:<preset> | RUN_DIR"})
    episodes: int = field(default=100, metadata={"help": "episodes (seeds eval_seed ...)"})
    eval_seed: int = field(default=10_000, metadata={"help": "first episode seed"})
    scenario: str = field(default="uav_ugv", metadata={"help": "built-in scenario or a scenario file"})
    controller: str = field(default="", metadata={"help": "reference preset of the env (default: certified, else first)"})
    period: int = field(default=1, metadata={"help": "for fixed: every k sampling instants"})
    horizon: float = field(default=0.0, metadata={"help": "episode length in seconds (0: the scenario's)"})
    json: str = field(default="", metadata={"help": "write the metrics to this JSON file"})
    deterministic: bool = field(default=False, metadata={"help": "trained policies: act with the mode instead of "
                                                         "sampling (seeded by --eval-seed)"})
    progress: bool = field(default=True, metadata={"help": "progress bar of the episodes' sampling instants"})
    eps: float = field(default=1e-6, metadata={"help": "converged: |y(T)|^2 <= eps |y(0)|^2"})

    def __post_init__(self) -> None:
        if not isinstance(self.policy, str) or not self.policy:
            raise ConfigError("policy", f"expected {POLICY_NAMES}; got {self.policy!r}")
        check_int(self.episodes, "episodes", 1)
        check_seed(self.eval_seed, "eval_seed")
        check_int(self.period, "period", 1)
        check_horizon(self.horizon)
        check_float(self.eps, "eps", 0.0, min_open=True, what="a tolerance > 0")


def resolve(args: Args) -> tuple[str, Any, dict[str, Any], str]:
    """``(view, policy, env_kwargs, label)`` for ``args.policy``."""
    from agents import REFERENCE_POLICIES, make_reference_policy
    from petic_env.envs import PeticGymEnv

    kw: dict[str, Any] = {"scenario": args.scenario}
    if args.horizon > 0:
        kw["horizon"] = args.horizon
    name = args.policy
    if name.split(":")[0] == "burst":  # burst:K, K the instants of the burst (not a preset)
        from agents import parse_policy_name

        base, k = parse_policy_name(name)
        check_episode(kw, args.episodes, bytes_per_instant=16)
        if args.controller:
            kw["controller"] = args.controller
        env = PeticGymEnv("agent_trigger", **kw)
        return "agent_trigger", make_reference_policy(base, env, k=k), kw, name
    if name.split(":")[0] in REFERENCE_POLICIES:
        base, _, preset = name.partition(":")
        if ":" in name and not preset:
            raise ConfigError("--policy", f"expected {base}:<preset>, got {name!r}")
        ctrl = preset or args.controller
        if ctrl:
            from petic_env.scenarios import load_scenario

            sc = load_scenario(args.scenario)
            if ctrl not in sc.controllers:
                field_ = "--policy" if preset else "--controller"
                raise ConfigError(field_, f"unknown preset {ctrl!r}; expected one of {', '.join(sc.controllers)}")
            kw["controller"] = ctrl
        check_episode(kw, args.episodes, bytes_per_instant=16)  # |y|^2 and t at every instant are recorded
        env = PeticGymEnv("agent_trigger", **kw)
        return "agent_trigger", make_reference_policy(base, env, period=args.period), kw, name
    run_dir = Path(name)
    if not run_dir.is_dir():
        raise ConfigError("--policy", f"expected {POLICY_NAMES}; {name!r} is none of them (no such folder)")
    from train.common import load_policy, run_env_kwargs, run_info, run_view

    info = run_info(run_dir)
    pol = load_policy(run_dir, deterministic=args.deterministic) if info.get("kind") != "rllib" \
        else load_policy(run_dir)
    if hasattr(pol, "seed"):
        pol.seed(args.eval_seed)
    # the env the run was trained in (its safe mode, reward, preset), with --horizon as the only override
    run_kw = run_env_kwargs(run_dir)
    for key, given in (("scenario", args.scenario), ("controller", args.controller)):
        trained = run_kw.get(key)
        if given and trained is not None and str(given) != str(trained) and not (key == "scenario"
                                                                                 and given == "uav_ugv"):
            raise ConfigError(f"--{key}", f"the run {run_dir} was trained with {key} {trained!r}, got {given!r}; "
                                          f"leave --{key} out to evaluate it in its own env")
    kw = {**run_kw, **({"horizon": args.horizon} if args.horizon > 0 else {})}
    view = run_view(run_dir)
    from petic_env.envs.gym_view import view_config

    cfg = view_config(view, kw)  # the view sets the mode and coordination (synchronous under a safe mode)
    check_episode({**kw, "action_mode": cfg.action_mode, "coordination": cfg.coordination}, args.episodes,
                  bytes_per_instant=16)
    return view, pol, kw, run_dir.name


def bound_check(cfg: Any, metrics: dict[str, np.ndarray]) -> dict[str, Any]:
    """Compare the Monte Carlo mean square at the sampling instants with Theorem 1/2's bound (``cfg``: the
    :class:`~petic_env.envs.core.EnvConfig` of the evaluation)."""
    from petic_env.theory import analyse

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
    """``petic evaluate``: the exit code (2 for a usage error)."""
    return run_command(lambda: _main(argv), "petic evaluate")


def _main(argv: Sequence[str] | None = None) -> int:
    args = parse(Args, argv)
    json_path = prepare_output_file(args.json, "--json") if args.json else None
    view, policy, kw, label = resolve(args)
    _warn_theory(args, kw)
    seeds = list(range(args.eval_seed, args.eval_seed + args.episodes))
    metrics = evaluate_policy(policy, view, kw, seeds, record=True, progress=args.progress, eps=args.eps)
    from petic_env.envs.gym_view import view_config

    cfg = view_config(view, kw)  # the env the policy was evaluated in (its view's mode and coordination)
    Delta = cfg.resolved.sampling_period
    result: dict[str, Any] = {"policy": label, "episodes": args.episodes, "seeds": [seeds[0], seeds[-1]]}
    print(f"{label}: {args.episodes} episodes (seeds {seeds[0]}..{seeds[-1]})")
    for m in METRICS:
        mean, half, n = summarize(metrics[m])
        result[m] = {"mean": mean, "ci95": half, "n": n}
        print(f"  {m:14s} {mean:12.5g} ± {half:.3g}  (n = {n})")
    from train.evaluation import fitted_decay_rate, policy_bound_check

    pb = metrics["bound"]
    mean_sq = metrics["sq"].mean(axis=0)
    t = metrics["times"][0]
    result["policy_decay_rate"] = float(fitted_decay_rate(t, mean_sq)) if t.size >= 4 else None
    result["policy_bound"] = {"gamma": pb.gamma, "M": pb.M, "certified": pb.certified, "source": pb.source,
                              **policy_bound_check(metrics["sq"], pb(t, float(metrics["sq0"][0])))}
    pbc = result["policy_bound"]
    print(f"  converged (|y(T)|^2 <= {args.eps:g} |y(0)|^2) on {int(metrics['converged'].sum())} of {args.episodes} "
          f"episodes; fitted rate of E|y|^2 on [T/2, T]: {math.nan if result['policy_decay_rate'] is None else result['policy_decay_rate']:.4g} against "
          f"{'the certified' if pb.certified else 'the reference (not certified)'} gamma = {pb.gamma:.4g}; mean over "
          f"episodes above M e^(-gamma t)|y(0)|^2 by 2 SE at {100 * pbc['above_by_z_se']:.0f} % of the instants")
    mins = metrics["min_interval"][np.isfinite(metrics["min_interval"])]
    result["min_inter_event_time"] = float(mins.min()) if mins.size else None
    result["no_zeno"] = bool(mins.size == 0 or mins.min() >= Delta - 1e-12)
    print(f"  minimum inter-event time {result['min_inter_event_time']} (Delta = {Delta}): "
          f"{'>= Delta, no Zeno' if result['no_zeno'] else 'BELOW Delta'}")
    try:
        result["bound"] = bound_check(cfg, metrics)
        b = result["bound"]
        print(f"  bound M e^(-gamma t) E|y(0)|^2 with M = {b['M']:.4g}, gamma = {b['gamma']:g} "
              f"(theorem's conditions {'hold' if b['theorem_conditions_hold'] else 'do NOT hold'}): exceeded at "
              f"{b['instants_bound_exceeded']} of {b['instants']} sampling instants")
    except ImportError:
        result["bound"] = None
    if json_path is not None:
        atomic_write_text(json_path, json.dumps(result, indent=1))
        print(f"wrote {json_path}")
    return 0


def _warn_theory(args: Args, kw: dict[str, Any]) -> None:
    """One warning line per reason the theorems do not cover the env's reference preset."""
    if args.policy.split(":")[0] not in ("petm", "fixed", "always"):
        return
    import sys

    from petic_env.envs.core import EnvConfig
    from petic_env.theory import applicability_warnings

    cfg = EnvConfig(**kw)
    horizon = args.horizon if args.horizon > 0 else None
    for line in applicability_warnings(cfg.scenario, cfg.resolved, horizon=horizon, scenario_arg=args.scenario):
        print(f"warning: {line}", file=sys.stderr, flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
