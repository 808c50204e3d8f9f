r"""Learned against analytic triggers on the same held-out episodes (``petic compare``).

1. trains PPO on the centralised views in ``--learn-views`` (free) and ``--safe-views`` (in their safe mode:
   ``SAFE_KWARGS``), and shared-policy PPO on the per-agent trigger env (``--shared``, ``--shared-safe``), for
   every seed in ``--seeds``, with the reward of ``--reward``/``--terminal-weight`` (``--jobs`` runs at once);
2. evaluates every policy on the same held-out episode seeds
   (``--eval-seed`` ... ``--eval-seed + --eval-episodes - 1``): each learned one sampled and in its mode (two
   rows, ``--eval-modes``), the certified PETM on the certificate's margin line (``--certified-points``), the
   analytic PETM with the reference (certified when the scenario has it) and the printed parameters over a
   sweep of :math:`\psi_2`, fixed-period impulses over a sweep of periods, and no control;
3. writes, as it goes, ``episodes.csv`` (one row per policy and episode, every metric of
   :mod:`train.evaluation`: messages, :math:`\int|y|^2dt`, ``converged``, ``time_to_eps``, the fitted decay
   rate, ``bound_violation``, ...) and ``curves/<policy>.npz`` (the mean square over episodes, the bound, the
   first episode's events); at the end ``summary.md`` (per policy: means and 95 % Student-t intervals; per
   learned method: rliable's IQM and mean of the normalised score with stratified bootstrap intervals, the
   probability of improvement; the aims) and ``figures/`` (:mod:`train.report`); with ``--docs DIR`` also
   ``DIR/results-headline.md`` and ``DIR/figures/results/``.

``--headline`` is the experiment of ``docs/results-headline.md`` (:func:`headline_args`); ``--quick`` a small budget that
exercises every column and the aggregation in minutes. ``--suite`` runs the benchmark protocol over the task suite
instead (:mod:`train.suite`, its own options: ``petic compare --suite --help``).

An interrupted comparison (Ctrl-C, ``kill -9``, a crash) resumes where it
stopped when the same command is run again: finished training runs
(``runs/<name>/model.zip``) and policies already in ``episodes.csv`` (with their curve file) are not
redone; unfinished training continues from its last checkpoint, and gives the
same model as an uninterrupted run (:mod:`train.common`). Every output file is
written atomically (``episodes.csv`` is rewritten whole after each policy), so
a kill leaves whole files only; a damaged ``episodes.csv`` (edited, truncated,
empty) is moved aside to ``episodes.csv.damaged`` with a message, and its whole,
valid policy blocks are kept. The final table is the same as an
uninterrupted run's (``tests/test_kill_resume.py``).

    petic compare --quick --out results/compare_quick
    petic compare --headline --out results/headline --docs docs
    python -m train.compare --seeds 1 2 3 --total-timesteps 300000 --out results/compare
"""

from __future__ import annotations

import csv
import io
import json
import math
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from petic_env.errors import MAX_LEGACY_SEED, ConfigError, Interrupted, check_float, check_int, check_seed
from petic_env.safeio import (
    atomic_write_text,
    lock_output_dir,
    prepare_output_dir,
    remove_stale_temporaries,
    run_command,
    with_output_session,
)
from train.args import check_episode, check_horizon, check_weights, parse
from train.evaluation import METRICS, evaluate_policy

LEARN_VIEWS = ("agent_trigger", "threshold", "trigger", "gain", "impulse", "none")
EVAL_MODES = ("sampled", "mode")
#: the safe mode a view is trained and evaluated in with ``--safe-views`` (docs/environments.md)
SAFE_KWARGS = {"agent_trigger": {"shield": "petm"}, "trigger": {"shield": "petm"},
               "threshold": {"psi_bounds": "certified"}, "gain": {"shield": "certified-gains"},
               "impulse": {"shield": "petm+certified-gains"}}
REWARDS = ("integrated", "log")


@dataclass
class Args:
    """Compare learned with analytic triggers on held-out episodes."""

    scenario: str = field(default="uav_ugv", metadata={"help": "built-in scenario or a scenario file"})
    controller: str = field(default="", metadata={"help": "reference preset of the envs (default: certified, else first)"})
    printed_preset: str = field(default="petic", metadata={"help": "preset evaluated as 'PETM printed' ('' to skip)"})
    learn_views: tuple[str, ...] = field(default=("agent_trigger", "threshold"),
                                         metadata={"help": "centralised views trained with PPO, free"})
    safe_views: tuple[str, ...] = field(default=(), metadata={"help": "centralised views trained with PPO in their safe "
                                                              "mode (agent_trigger/trigger: shield petm, threshold: "
                                                              "certified psi box, gain: certified-gains, impulse: "
                                                              "petm+certified-gains)"})
    extra_runs: tuple[str, ...] = field(default=(), metadata={"help": "more trained run folders to evaluate "
                                                               "(SB3 or RLlib, e.g. from train/rllib_ppo.py)"})
    shared: bool = field(default=True, metadata={"help": "also train shared-policy PPO on the per-agent trigger env"})
    shared_safe: bool = field(default=False, metadata={"help": "also train shared-policy PPO on the per-agent trigger "
                                                       "env with shield petm (synchronous)"})
    seeds: tuple[int, ...] = field(default=(1, 2, 3), metadata={"help": "training seeds"})
    total_timesteps: int = field(default=200_000, metadata={"help": "training budget per run"})
    num_envs: int = field(default=16, metadata={"help": "parallel envs in training"})
    n_steps: int = field(default=256, metadata={"help": "PPO rollout length per env (central; shared: half)"})
    learning_rate: float = field(default=3e-4, metadata={"help": "PPO step size"})
    gamma: float = field(default=0.99, metadata={"help": "PPO discount factor"})
    ent_coef: float = field(default=0.0, metadata={"help": "PPO entropy bonus"})
    shield_threshold: float = field(default=0.0, metadata={"help": "psi-bar of the shield of the safe trigger "
                                                          "methods (0: the env's default)"})
    shield_decay_rate: float = field(default=0.0, metadata={"help": "gamma_s of that shield (0: the env's default)"})
    reward: str = field(default="integrated", metadata={"help": "tracking cost of the reward, in training and "
                                                        "evaluation: integrated | log"})
    terminal_weight: float = field(default=0.0, metadata={"help": "w_T, the last step's ln-decay term"})
    jobs: int = field(default=1, metadata={"help": "training runs at once (separate processes)"})
    threads: int = field(default=1, metadata={"help": "torch and numba threads per training run"})
    eval_episodes: int = field(default=100, metadata={"help": "held-out episodes per policy"})
    eval_seed: int = field(default=10_000, metadata={"help": "first held-out episode seed"})
    eval_modes: tuple[str, ...] = field(default=EVAL_MODES, metadata={"help": "how learned policies act: sampled "
                                                                      "(seeded, as in training) and/or mode (the "
                                                                      "deterministic controller a user deploys)"})
    eps: float = field(default=1e-6, metadata={"help": "converged: |y(T)|^2 <= eps |y(0)|^2"})
    psi2_sweep: tuple[float, ...] = field(default=(1.0, 1.001, 1.01, 1.1, 1.3, 1.6, 2.0, 3.0, 5.0, 10.0),
                                          metadata={"help": "psi_2 values of the analytic PETM (empirical sweep)"})
    certified_points: int = field(default=6, metadata={"help": "certified PETMs along the certificate's margin: "
                                                       "psi = e^(m k/K), k = 0..K-1 (0: none)"})
    period_sweep: tuple[int, ...] = field(default=(1, 2, 4, 8, 16),
                                          metadata={"help": "fixed-period impulses every k sampling instants"})
    horizon: float = field(default=0.0, metadata={"help": "episode length in seconds (0: the scenario's)"})
    communication_weight: float = field(default=0.01, metadata={"help": "w_c of the reward"})
    tracking_weight: float = field(default=1.0, metadata={"help": "w_y of the reward"})
    out: str = field(default="results/compare", metadata={"help": "output folder (resumed if it exists)"})
    docs: str = field(default="", metadata={"help": "also write DOCS/results-headline.md and DOCS/figures/results/*.png "
                                            "from this run"})
    ray: str = field(default="", metadata={"help": "fan training runs and evaluations out as Ray tasks: "
                                           "'local' (a local Ray; also a bare --ray) or a cluster ADDRESS"})
    quick: bool = field(default=False, metadata={"help": "small budgets: finishes in minutes on 2 cores"})
    headline: bool = field(default=False, metadata={"help": "the headline experiment of docs/results-headline.md "
                                                    "(headline_args; about 2 hours on 2 cores)"})
    bootstrap_reps: int = field(default=2000, metadata={"help": "stratified bootstrap resamples (rliable)"})
    progress: bool = field(default=True, metadata={"help": "progress bars"})

    def __post_init__(self) -> None:
        for name in ("learn_views", "safe_views"):
            for v in getattr(self, name):
                if v not in LEARN_VIEWS or (name == "safe_views" and v == "none"):
                    raise ConfigError(name, f"expected views among {', '.join(LEARN_VIEWS)}; got {v!r}")
        if not self.seeds:
            raise ConfigError("seeds", "expected at least one training seed")
        for s_ in self.seeds:
            check_seed(s_, "seeds", MAX_LEGACY_SEED)
        check_int(self.total_timesteps, "total_timesteps", 1)
        check_int(self.num_envs, "num_envs", 1)
        check_int(self.n_steps, "n_steps", 2)
        check_float(self.learning_rate, "learning_rate", 0.0, min_open=True, what="a step size > 0")
        check_float(self.ent_coef, "ent_coef", 0.0, what="an entropy bonus >= 0")
        check_float(self.gamma, "gamma", 0.0, 1.0, min_open=True, what="a discount factor in (0, 1]")
        if self.reward not in REWARDS:
            raise ConfigError("reward", f"expected one of {', '.join(REWARDS)}, got {self.reward!r}")
        check_float(self.terminal_weight, "terminal_weight", 0.0, what="a finite weight >= 0")
        check_float(self.shield_threshold, "shield_threshold", 0.0, what="a threshold >= 1 (0: the default)")
        if 0 < self.shield_threshold < 1:
            raise ConfigError("shield_threshold", f"expected a threshold >= 1 (0: the default), got {self.shield_threshold}")
        check_float(self.shield_decay_rate, "shield_decay_rate", 0.0, what="a rate > 0 (0: the default)")
        check_int(self.jobs, "jobs", 1)
        check_int(self.threads, "threads", 1)
        check_int(self.eval_episodes, "eval_episodes", 1)
        check_seed(self.eval_seed, "eval_seed")
        if not self.eval_modes or any(m not in EVAL_MODES for m in self.eval_modes):
            raise ConfigError("eval_modes", f"expected one or both of {', '.join(EVAL_MODES)}; got {self.eval_modes}")
        check_float(self.eps, "eps", 0.0, min_open=True, what="a tolerance > 0")
        for psi in self.psi2_sweep:
            check_float(psi, "psi2_sweep", 1.0, what="a threshold psi_2 >= 1")
        check_int(self.certified_points, "certified_points", 0)
        for k in self.period_sweep:
            check_int(k, "period_sweep", 1)
        check_horizon(self.horizon)
        check_weights(self, "communication_weight", "tracking_weight")
        check_int(self.bootstrap_reps, "bootstrap_reps", 10)
        if not self.out:
            raise ConfigError("out", "expected an output folder, got an empty string")
        if self.quick and self.headline:
            raise ConfigError("headline", "--quick and --headline are two budgets; choose one")


def quick_args(args: Args) -> Args:
    """The ``--quick`` budget: every column and the rliable aggregation in minutes (one free and one safe view,
    two seeds, a tiny training budget)."""
    return replace(args, learn_views=("agent_trigger",), safe_views=("agent_trigger",), shared=False,
                   shared_safe=False, seeds=args.seeds[:2], total_timesteps=min(args.total_timesteps, 20_000),
                   num_envs=8, n_steps=128, eval_episodes=min(args.eval_episodes, 32),
                   psi2_sweep=(1.0, 1.1, 1.6, 3.0, 10.0), certified_points=min(args.certified_points, 3),
                   period_sweep=(1, 4, 16), bootstrap_reps=min(args.bootstrap_reps, 200))


def headline_args(args: Args) -> Args:
    """The headline experiment (``docs/results-headline.md``), chosen from the pilots of ``docs/training.md``: every action
    mode free and safe (PPO on the centralised views), shared-policy PPO in the trigger mode free and safe, five
    seeds each, :data:`HEADLINE_TIMESTEPS` timesteps per run, the integrated reward with the terminal ln-decay term
    (:data:`HEADLINE_TERMINAL_WEIGHT`), and the safe trigger methods' shield at the point
    :data:`HEADLINE_SHIELD_SHARE` of the margin line (the threshold takes that share of the certificate's margin,
    the rate the rest: the weakest shield, the most room for a learner)."""
    from petic_env.envs.core import EnvConfig
    from petic_env.shield import certify

    cfg = EnvConfig(**env_kwargs(args))
    cert = certify(cfg.scenario, cfg.resolved, cfg.T)
    f = HEADLINE_SHIELD_SHARE
    psi = math.exp(f * cert.margin)
    gamma = (1 - f) * cert.margin / (cert.rate_factor * cert.Delta)
    return replace(args, learn_views=("agent_trigger", "threshold", "gain", "impulse"),
                   safe_views=("agent_trigger", "threshold", "gain", "impulse"), shared=True, shared_safe=True,
                   seeds=(1, 2, 3, 4, 5), total_timesteps=HEADLINE_TIMESTEPS, num_envs=16, n_steps=256,
                   reward="integrated", terminal_weight=HEADLINE_TERMINAL_WEIGHT, jobs=2, eval_episodes=100,
                   certified_points=8, shield_threshold=psi, shield_decay_rate=gamma * (1 - 1e-9))


#: training budget per run of the headline (timesteps)
HEADLINE_TIMESTEPS = 500_000
#: w_T of the headline's reward
HEADLINE_TERMINAL_WEIGHT = 1.0
#: share of the certificate's margin given to the threshold of the headline's trigger shield
HEADLINE_SHIELD_SHARE = 0.9


def env_kwargs(args: Args, controller: str | None = None, safe_view: str | None = None) -> dict[str, Any]:
    """Env arguments of the comparison (the safe mode of ``safe_view`` added when given)."""
    kw: dict[str, Any] = {"scenario": args.scenario, "communication_weight": args.communication_weight,
                          "tracking_weight": args.tracking_weight}
    ctrl = controller if controller is not None else args.controller
    if ctrl:
        kw["controller"] = ctrl
    if args.horizon > 0:
        kw["horizon"] = args.horizon
    if args.reward != "integrated":
        kw["reward"] = args.reward
    if args.terminal_weight > 0:
        kw["terminal_weight"] = args.terminal_weight
    if safe_view is not None:
        kw.update(SAFE_KWARGS[safe_view])
        if SAFE_KWARGS[safe_view] == {"shield": "petm"}:  # the trigger shields: a chosen point of the margin line
            if args.shield_threshold > 0:
                kw["shield_threshold"] = args.shield_threshold
            if args.shield_decay_rate > 0:
                kw["shield_decay_rate"] = args.shield_decay_rate
    return kw


# ---------------------------------------------------------------------- training
def _train_job(job: tuple[str, Any]) -> str:
    """One training run (a Ray task, a worker process or a local call): ``(script, Args)`` -> run folder."""
    from train import ppo, ppo_shared

    script, a = job
    return str((ppo if script == "ppo" else ppo_shared).train(a))


def _worker_init(threads: int = 1) -> None:
    """A training process: ``threads`` torch (and numba) threads. On 2 cores the defaults oversubscribe them: a
    pilot PPO run of 32 768 steps took 137 s with the default threads, two at once, and 5 s with one thread each
    (``docs/training.md``)."""
    import torch

    torch.set_num_threads(threads)
    try:
        import numba

        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    except (ImportError, ValueError):
        pass


@dataclass(frozen=True)
class LearnedMethod:
    """A learned method of the comparison: its label, how it trains, and the run folder name of a seed."""

    label: str
    script: str
    view: str
    safe: bool

    def run_name(self, seed: int) -> str:
        base = "ppo_shared_trigger" if self.script == "ppo_shared" else f"ppo_{self.view}"
        return f"{base}{'_safe' if self.safe else ''}_s{seed}"

    @property
    def eval_view(self) -> str:
        return "agent_trigger" if self.script == "ppo_shared" else self.view


def learned_methods(args: Args) -> list[LearnedMethod]:
    """The learned methods of ``args`` in table order."""
    out = []
    for view in args.learn_views:
        if view != "none":
            out.append(LearnedMethod(f"PPO {view}", "ppo", view, False))
    for view in args.safe_views:
        out.append(LearnedMethod(f"PPO {view} safe", "ppo", view, True))
    if args.shared:
        out.append(LearnedMethod("PPO shared", "ppo_shared", "trigger", False))
    if args.shared_safe:
        out.append(LearnedMethod("PPO shared safe", "ppo_shared", "trigger", True))
    return out


def train_all(args: Args, out: Path) -> list[tuple[LearnedMethod, int, Path]]:
    """Train (or resume) every learned run; returns ``(method, seed, run_dir)``.

    Finished runs (``model.zip`` present) are skipped; with ``--ray`` the others run as Ray tasks (the workers
    must see ``--out``: one machine or a shared disk), with ``--jobs J`` in ``J`` local processes.
    """
    from train import ppo, ppo_shared

    runs, jobs = [], []
    for method in learned_methods(args):
        for seed in args.seeds:
            name = method.run_name(seed)
            common = dict(scenario=args.scenario, controller=args.controller, horizon=args.horizon,
                          communication_weight=args.communication_weight, tracking_weight=args.tracking_weight,
                          reward=args.reward, terminal_weight=args.terminal_weight, ent_coef=args.ent_coef,
                          learning_rate=args.learning_rate, gamma=args.gamma, total_timesteps=args.total_timesteps,
                          seed=seed,
                          run_dir=str(out / "runs"), run_name=name, resume=True,
                          progress=args.progress and not args.ray and args.jobs == 1,
                          checkpoint_freq=max(args.total_timesteps // 5, 1))
            kw = env_kwargs(args, safe_view=method.view if method.safe else None)
            common.update(shield_threshold=kw.get("shield_threshold", 0.0),
                          shield_decay_rate=kw.get("shield_decay_rate", 0.0))
            if method.script == "ppo":
                a: Any = ppo.Args(view=method.view, num_envs=args.num_envs, n_steps=args.n_steps,
                                  shield=kw.get("shield", ""), psi_bounds=kw.get("psi_bounds", ""), **common)
            else:
                a = ppo_shared.Args(action_mode="trigger", num_envs=max(1, args.num_envs // 4),
                                    n_steps=max(2, args.n_steps // 2),
                                    coordination="synchronous" if method.safe else "independent",
                                    shield=kw.get("shield", ""), **common)
            if not (out / "runs" / name / "model.zip").exists():
                jobs.append((method.script, a))
            runs.append((method, seed, out / "runs" / name))
    if jobs and args.ray:
        from petic_env.distributed import map_tasks

        map_tasks(_train_job, jobs, ray_address=None if args.ray == "local" else args.ray,
                  key=lambda job: f"train_{job[1].run_name}")
    elif jobs and args.jobs > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        from tqdm.auto import tqdm

        with ProcessPoolExecutor(max_workers=args.jobs, mp_context=mp.get_context("spawn"),
                                 initializer=_worker_init, initargs=(args.threads,)) as pool:
            for _ in tqdm(pool.map(_train_job, jobs), total=len(jobs), desc="train", disable=not args.progress):
                pass
    elif jobs:
        import torch

        before = torch.get_num_threads()
        _worker_init(args.threads)
        try:
            for job in jobs:
                _train_job(job)
        finally:
            torch.set_num_threads(before)
    return runs


# ---------------------------------------------------------------------- policies
@dataclass(frozen=True)
class LearnedRun:
    """A trained policy by its run folder, loaded where it is evaluated (picklable for Ray)."""

    run_dir: str
    deterministic: bool = False


@dataclass(frozen=True)
class PolicySpec:
    """One policy of the comparison: ``name`` (its rows), ``family`` (its colour), ``method`` (what rliable
    aggregates over training seeds), ``train_seed`` (-1 for analytic policies), ``eval_mode``."""

    name: str
    family: str
    view: str
    kw: dict
    policy: Any
    method: str
    train_seed: int = -1
    eval_mode: str = ""


def _eval_job(item: tuple[PolicySpec, tuple[int, ...], float]) -> dict[str, np.ndarray]:
    """Evaluate one policy on the held-out seeds (a Ray task or a local call)."""
    from train.common import load_policy

    spec, seeds, eps = item
    pol = spec.policy
    if isinstance(pol, LearnedRun):
        pol = load_policy(pol.run_dir, deterministic=pol.deterministic)
        if hasattr(pol, "seed"):
            pol.seed(seeds[0])  # stochastic policies sample reproducibly
    return evaluate_policy(pol, spec.view, spec.kw, list(seeds), eps=eps, record=True)


def certified_pairs(args: Args) -> list[tuple[float, float]]:
    """``(psi, gamma)`` on the certificate's margin line :math:`\\ln\\psi + c\\gamma\\Delta = m`
    (:mod:`petic_env.shield`): :math:`\\psi = e^{mk/K}`, :math:`k = 0..K-1`, each with the largest rate it keeps,
    and the pair of ``--shield-threshold``/``--shield-decay-rate`` when both are given (the safe trigger methods'
    shield alone: what a safe policy that never asks does)."""
    from petic_env.envs.core import EnvConfig
    from petic_env.shield import certify

    if args.certified_points == 0:
        return []
    cfg = EnvConfig(**env_kwargs(args))
    cert = certify(cfg.scenario, cfg.resolved, cfg.T)
    if cert.margin <= 0:
        return []
    K = args.certified_points
    pairs = []
    for k in range(K):
        psi = math.exp(cert.margin * k / K)
        pairs.append((psi, cert.rate(psi) * (1 - 1e-9)))
    if args.shield_threshold > 0 and args.shield_decay_rate > 0:  # the safe trigger methods' own shield, alone
        pairs.append((args.shield_threshold, args.shield_decay_rate))
    return pairs


def extra_run_env(args: Args, run_dir: str) -> tuple[str, str, dict[str, Any]]:
    """``(kind, view, env_kwargs)`` of an ``--extra-runs`` folder: the comparison's env with the run's own safe
    mode (``train.common.SAFE_KEYS``: what its actions mean); a run of another scenario or preset is refused."""
    from train.common import SAFE_KEYS, run_env_kwargs, run_info, run_view

    kw = env_kwargs(args)
    run_kw = run_env_kwargs(run_dir)
    ref = _resolved_names(kw)
    for key in ("scenario", "controller"):
        if key in run_kw and str(run_kw[key]) != str(kw.get(key, ref[key])):
            raise ConfigError("extra_runs", f"{run_dir} was trained with {key} {run_kw[key]!r}, the comparison "
                                            f"uses {kw.get(key, ref[key])!r}")
    kw.update({k: run_kw[k] for k in SAFE_KEYS if k in run_kw})
    return run_info(run_dir).get("kind", "?"), run_view(run_dir), kw


def _resolved_names(kw: dict[str, Any]) -> dict[str, str]:
    """The scenario name and reference preset the env arguments ``kw`` resolve to."""
    from petic_env.envs.gym_view import view_config

    cfg = view_config("agent_trigger", kw)
    return {"scenario": str(kw.get("scenario")), "controller": cfg.resolved.name}


def policies(args: Args, runs: list[tuple[LearnedMethod, int, Path]]) -> Iterator[PolicySpec]:
    """Every policy of the comparison, in table order."""
    from agents import make_reference_policy
    from petic_env.envs import PeticGymEnv

    for method, seed, run_dir in runs:
        kw = env_kwargs(args, safe_view=method.view if method.safe else None)
        for mode in args.eval_modes:
            yield PolicySpec(f"{run_dir.name} ({mode})", method.label, method.eval_view, kw,
                             LearnedRun(str(run_dir), mode == "mode"), f"{method.label} ({mode})", seed, mode)
    for extra in args.extra_runs:
        kind, view, kw = extra_run_env(args, extra)
        family = "RLlib PPO" if kind == "rllib" else f"extra ({kind})"
        # an RLlib policy acts deterministically only (train.rllib_policy): its one row is its mode
        for mode in ("mode",) if kind == "rllib" else args.eval_modes:
            yield PolicySpec(f"{Path(extra).name} ({mode})", family, view, kw,
                             LearnedRun(extra, mode == "mode"), f"{family} ({mode})", 0, mode)
    ref_env = PeticGymEnv("agent_trigger", **env_kwargs(args))
    ref_name = ref_env.config.resolved.name
    # certified: the PETM on the certificate's margin line (the shield's PETM alone: a policy that never asks),
    # each pair (psi, gamma) with its own rate in the condition
    for psi, gamma in certified_pairs(args):
        kw = {**env_kwargs(args), "shield": "petm", "shield_threshold": psi, "shield_decay_rate": gamma}
        env = PeticGymEnv("trigger", **kw)
        yield PolicySpec(f"PETM margin psi={psi:.4g} gamma={gamma:.3g}", "PETM margin line", "trigger", kw,
                         make_reference_policy("never", env), "PETM margin line")
    presets = [(f"PETM {ref_name} sweep", None)]  # psi2 < e^m certified (policy_bound), the rest empirical
    if args.printed_preset and args.printed_preset != ref_name:
        presets.append((f"PETM {args.printed_preset} (printed)", args.printed_preset))
    for family, preset in presets:  # the synchronous view: psi2 < e^m is then certified (policy_bound)
        kw = env_kwargs(args, preset)
        env = PeticGymEnv("trigger", **kw)
        for psi2 in args.psi2_sweep:
            pol = make_reference_policy("petm", env)
            pol.psi2 = float(psi2)
            yield PolicySpec(f"{family} psi2={psi2:g}", family, "trigger", kw, pol, family)
    for period in args.period_sweep:
        yield PolicySpec(f"fixed every {period}", "fixed period", "agent_trigger", env_kwargs(args),
                         make_reference_policy("fixed", ref_env, period=period), "fixed period")
    yield PolicySpec("no control", "no control", "agent_trigger", env_kwargs(args),
                     make_reference_policy("never", ref_env), "no control")


# ---------------------------------------------------------------------- results
FIELDS = ["policy", "family", "method", "view", "train_seed", "eval_mode", "episode_seed", *METRICS]
_INT_FIELDS = (FIELDS.index("train_seed"), FIELDS.index("episode_seed"))
_SEED = FIELDS.index("episode_seed")
_FIRST_METRIC = len(FIELDS) - len(METRICS)


def _check_row(row: list[str]) -> str | None:
    """Why a data row of ``episodes.csv`` is invalid (``None`` if it is valid)."""
    if len(row) != len(FIELDS):
        return f"{len(row)} fields instead of {len(FIELDS)}"
    if not row[0]:
        return "no policy name"
    try:
        for k in _INT_FIELDS:
            int(row[k])
        for v in row[_FIRST_METRIC:]:
            float(v)
    except ValueError:
        return "a value that is not a number"
    return None


def read_episodes(csv_path: Path, seeds: Sequence[int] | None = None) -> tuple[dict[str, list[list[str]]], list[str]]:
    """The whole, valid policy blocks of ``episodes.csv`` and what was wrong with the rest.

    A block is the rows of one policy; it is kept when every row is valid and its
    episode seeds are exactly ``seeds`` (when given). Returns ``(blocks, problems)``:
    ``blocks`` maps a policy to its rows (lists of strings, in file order),
    ``problems`` describes damage (empty for a sound file). The file is not changed.
    """
    if not csv_path.exists():
        return {}, []
    raw = csv_path.read_bytes()
    if not raw:
        return {}, ["the file is empty"]
    problems: list[str] = []
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        text = raw[:exc.start].decode("utf-8")
        problems.append(f"bytes that are not text at byte {exc.start}")
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):  # a cut last line: its numbers may be cut too
        problems.append(f"line {len(lines)} is cut short")
        lines = lines[:-1]
    rows = list(csv.reader(io.StringIO("".join(lines))))
    if not rows or rows[0] != FIELDS:
        problems.append("the header is not " + ",".join(FIELDS))
        return {}, problems
    blocks: dict[str, list[list[str]]] = {}
    bad: set[str] = set()
    for k, row in enumerate(rows[1:], start=2):
        why = _check_row(row)
        if why is not None:
            problems.append(f"line {k}: {why}")
            if row and row[0]:
                bad.add(row[0])
            continue
        blocks.setdefault(row[0], []).append(row)
    want = None if seeds is None else sorted(int(s) for s in seeds)
    for name, block in list(blocks.items()):
        got = sorted(int(r[_SEED]) for r in block)
        if name in bad or len({tuple(r[1:_SEED]) for r in block}) != 1:
            del blocks[name]
        elif want is not None and got != want:
            if len(set(got)) != len(got) or not set(got) <= set(want):
                problems.append(f"policy {name!r}: episode seeds repeated or not of this comparison")
            del blocks[name]  # incomplete (or another --eval-seed/--eval-episodes): evaluated again
    return blocks, problems


def write_episodes(csv_path: Path, blocks: dict[str, list[list[str]]], order: Sequence[str] = ()) -> None:
    """Write ``episodes.csv`` atomically: the header, then the blocks, those named in ``order`` first
    (in that order), the others after them in their own order."""
    names = [n for n in order if n in blocks] + [n for n in blocks if n not in set(order)]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(FIELDS)
    for n in names:
        w.writerows(blocks[n])
    atomic_write_text(csv_path, buf.getvalue())


def metric_rows(spec: PolicySpec | str, family: str = "", view: str = "", seeds: Sequence[int] = (),
                metrics: dict[str, np.ndarray] | None = None) -> list[list[str]]:
    """The rows of one policy (``repr`` of each float, so reading them back is exact): ``metric_rows(spec, seeds,
    metrics)``, or ``metric_rows(name, family, view, seeds, metrics)`` for an analytic policy."""
    if isinstance(spec, PolicySpec):
        seeds, metrics = family, view  # type: ignore[assignment]
        name, fam, method, v, ts, mode = (spec.name, spec.family, spec.method, spec.view, spec.train_seed,
                                          spec.eval_mode)
    else:
        name, fam, method, v, ts, mode = spec, family, family, view, -1, ""
    assert metrics is not None
    return [[name, fam, method, v, str(ts), mode, str(s), *(repr(float(metrics[m][e])) for m in METRICS)]
            for e, s in enumerate(seeds)]


def repair_episodes(csv_path: Path, seeds: Sequence[int]) -> dict[str, list[list[str]]]:
    """:func:`read_episodes`; a damaged file is moved aside (``episodes.csv.damaged``, numbered if that
    exists) with a message and rewritten with its whole blocks. Returns the blocks."""
    blocks, problems = read_episodes(csv_path, seeds)
    if problems:
        aside = csv_path.with_name(csv_path.name + ".damaged")
        k = 1
        while aside.exists():
            k += 1
            aside = csv_path.with_name(f"{csv_path.name}.damaged.{k}")
        csv_path.replace(aside)
        print(f"{csv_path} was damaged ({'; '.join(problems[:3])}{'; ...' if len(problems) > 3 else ''}); "
              f"moved it to {aside.name} and kept its {len(blocks)} whole policies; the others are evaluated "
              "again", file=sys.stderr, flush=True)
        write_episodes(csv_path, blocks)
    return blocks


def done_policies(csv_path: Path, seeds: Sequence[int] | None = None) -> set[str]:
    """Policies with whole blocks in ``episodes.csv`` (for ``seeds``, when given)."""
    return set(read_episodes(csv_path, seeds)[0])


def read_table(csv_path: Path) -> dict[str, dict[str, Any]]:
    """Per policy: family, method, view, train_seed, eval_mode and the metric columns as float arrays (from the
    CSV alone)."""
    table: dict[str, dict[str, Any]] = {}
    with csv_path.open() as fh:
        for row in csv.DictReader(fh):
            t = table.setdefault(row["policy"], {"family": row["family"], "method": row["method"],
                                                 "view": row["view"], "train_seed": int(row["train_seed"]),
                                                 "eval_mode": row["eval_mode"], "episode_seed": [],
                                                 **{m: [] for m in METRICS}})
            t["episode_seed"].append(int(row["episode_seed"]))
            for m in METRICS:
                t[m].append(float(row[m]))
    for t in table.values():
        for m in (*METRICS, "episode_seed"):
            t[m] = np.asarray(t[m])
    return table


# ---------------------------------------------------------------------- per-policy curves
def curve_path(out: Path, name: str) -> Path:
    """``out/curves/<name>.npz``: one policy's mean square over the held-out episodes and its first episode's
    events (:func:`write_curve`)."""
    return out / "curves" / ("".join(c if c.isalnum() or c in "-." else "_" for c in name) + ".npz")


def write_curve(path: Path, metrics: dict[str, Any]) -> None:
    """The policy-level series of one evaluation, atomically: ``times`` ``(S,)``, ``mean_sq`` and ``se_sq``
    (mean and standard error of :math:`|y|^2` over episodes), ``bound`` (:math:`M e^{-\\gamma t}|y(0)|^2`),
    ``gamma``/``M``/``certified`` of the bound, ``sq0``, ``fired0`` ``(S, N)`` and ``sq_first`` (the first
    episode's events and :math:`|y|^2`)."""
    from petic_env.safeio import atomic_path

    sq, t = metrics["sq"], metrics["times"][0]
    E = sq.shape[0]
    pb = metrics["bound"]
    sq0 = float(metrics["sq0"][0])
    data = {"times": t, "mean_sq": sq.mean(axis=0),
            "se_sq": sq.std(axis=0, ddof=1) / math.sqrt(E) if E > 1 else np.zeros(sq.shape[1]),
            "bound": pb(t, sq0), "gamma": np.float64(pb.gamma), "M": np.float64(pb.M),
            "certified": np.bool_(pb.certified), "sq0": np.float64(sq0), "fired0": metrics["fired0"],
            "sq_first": sq[0]}
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **data)


def read_curve(path: Path) -> dict[str, np.ndarray] | None:
    """:func:`write_curve`'s file (``None`` when it is missing or unreadable)."""
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, KeyError):
        return None


# ---------------------------------------------------------------------- main
def preflight(args: Args) -> Path:
    """Everything checked before any training or evaluation: the output folder (created), the scenario,
    the presets named, the extra run folders. Returns the output folder."""
    from petic_env.scenarios import load_scenario
    from train.common import run_info

    sc = load_scenario(args.scenario)
    for name, value in (("--controller", args.controller), ("--printed-preset", args.printed_preset)):
        if value and value not in sc.controllers:
            raise ConfigError(name, f"unknown preset {value!r}; expected one of {', '.join(sc.controllers)}")
    check_episode(env_kwargs(args))
    if args.safe_views or args.shared_safe:
        from petic_env.envs.gym_view import view_config

        for view in (*args.safe_views, *(("agent_trigger",) if args.shared_safe else ())):
            try:
                view_config(view, env_kwargs(args, safe_view=view))
            except ConfigError as exc:
                raise ConfigError("--safe-views", f"{view}: {str(exc).split(': ', 1)[-1]}") from None
    for extra in args.extra_runs:
        try:
            run_info(extra)
        except ConfigError as exc:
            raise ConfigError("--extra-runs", str(exc).split(": ", 1)[1]) from None
    try:  # the aggregation at the end needs it: fail now, not after hours of training
        import rliable  # noqa: F401
    except ImportError:
        raise ConfigError("rliable", "petic compare aggregates training seeds with rliable, which is not "
                                     "installed; pip install -e '.[train]'") from None
    if args.docs:
        prepare_output_dir(args.docs, "--docs")
    out = prepare_output_dir(args.out, "--out")
    lock_output_dir(out, "--out", subfolders=("figures",))  # a second comparison into OUT is refused
    prepare_output_dir(out / "runs", "--out")
    check_same_arguments(args, out)
    return out


#: arguments that do not change a comparison's numbers: a resumed run may give other values
RESUME_FREE = ("jobs", "threads", "progress", "ray", "docs", "bootstrap_reps", "out", "quick", "headline")


def check_same_arguments(args: Args, out: Path) -> None:
    """Refuse to resume ``out`` with arguments that change its numbers (its ``compare.json``): finished training
    runs and evaluated policies would be kept from the other configuration, giving a table that neither
    configuration gives (a :class:`~petic_env.errors.ConfigError` naming the fields). A field absent from an
    older ``compare.json`` counts as its default."""
    path = out / "compare.json"
    if not path.is_file():
        return
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise ConfigError("--out", f"{path} is damaged; remove it (or choose another --out) to start afresh") from None
    if not isinstance(old, dict):
        raise ConfigError("--out", f"{path}: expected a mapping of the comparison's arguments")
    defaults = Args()

    def same(a: Any, b: Any) -> bool:  # JSON values; floats to 1e-9 (derived ones, e.g. the headline's shield)
        if isinstance(a, list) and isinstance(b, list):
            return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
        if isinstance(a, float) or isinstance(b, float):
            return isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool) \
                and not isinstance(b, bool) and math.isclose(a, b, rel_tol=1e-9, abs_tol=0.0)
        return a == b

    def norm(v: Any) -> Any:
        return json.loads(json.dumps(v, default=list))

    changed = [k for k in args.__dataclass_fields__ if k not in RESUME_FREE
               and not same(norm(old.get(k, getattr(defaults, k))), norm(getattr(args, k)))]
    if changed:
        raise ConfigError("--" + changed[0].replace("_", "-"), f"differs from the comparison being resumed in {out} "
                          f"({', '.join(changed)}: see {path}); rerun with the same arguments or choose another "
                          f"--out")


def _warn_theory(args: Args) -> None:
    from petic_env.envs.core import EnvConfig
    from petic_env.theory import applicability_warnings

    cfg = EnvConfig(**env_kwargs(args))
    horizon = args.horizon if args.horizon > 0 else None
    for line in applicability_warnings(cfg.scenario, cfg.resolved, horizon=horizon, scenario_arg=args.scenario):
        print(f"warning: {line}", file=sys.stderr, flush=True)


def _record_session(out: Path, started: float, stage: str, loads: list[float]) -> None:
    """Append this invocation's wall time and load averages to ``out/timing.json`` (resumed runs add up)."""
    path = out / "timing.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(data, dict) or not isinstance(data.get("sessions"), list):
            data = {"sessions": []}
    except (OSError, ValueError):
        data = {"sessions": []}
    sessions = data["sessions"]
    entry = {"started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(started)), "seconds": None,
             "stage": stage, "load_1min": loads}
    key = entry["started"]
    sessions[:] = [s for s in sessions if s.get("started") != key]
    entry["seconds"] = round(time.time() - started, 1)
    sessions.append(entry)
    data["total_seconds"] = round(sum(float(s.get("seconds") or 0) for s in sessions), 1)
    atomic_write_text(path, json.dumps(data, indent=1))


@with_output_session
def run(args: Args, argv: Sequence[str] = ()) -> Path:
    import os

    if args.quick:
        args = quick_args(args)
    if args.headline:
        args = headline_args(args)
    out = preflight(args)
    remove_stale_temporaries(out)
    _warn_theory(args)
    atomic_write_text(out / "compare.json", json.dumps({k: getattr(args, k) for k in args.__dataclass_fields__},
                                                       indent=1, default=list))
    started = time.time()
    loads = [round(os.getloadavg()[0], 2)]
    t0 = time.perf_counter()
    try:
        runs = train_all(args, out)
        loads.append(round(os.getloadavg()[0], 2))
        _record_session(out, started, "trained", loads)
        print(f"training done in {time.perf_counter() - t0:.0f} s", flush=True)
        csv_path = out / "episodes.csv"
        seeds = list(range(args.eval_seed, args.eval_seed + args.eval_episodes))
        blocks = repair_episodes(csv_path, seeds)
        every = list(policies(args, runs))
        order = [p.name for p in every]
        blocks = {n: b for n, b in blocks.items() if n in set(order)}  # only this comparison's policies
        todo = [(spec, tuple(seeds), args.eps) for spec in every
                if spec.name not in blocks or read_curve(curve_path(out, spec.name)) is None]
        from tqdm.auto import tqdm

        from train import report

        bar = tqdm(total=len(todo), desc="evaluate", disable=not args.progress)

        def record(index: int, metrics: dict[str, np.ndarray], _cached: bool) -> None:
            spec = todo[index][0]
            write_curve(curve_path(out, spec.name), metrics)  # first: the CSV block marks the policy done
            blocks[spec.name] = metric_rows(spec, seeds, metrics)
            write_episodes(csv_path, blocks, order)  # as each policy finishes, atomically
            bar.update(1)

        if args.ray and todo:
            from petic_env.distributed import map_tasks

            map_tasks(_eval_job, todo, ray_address=None if args.ray == "local" else args.ray,
                      key=lambda item: "eval_" + "".join(c if c.isalnum() else "_" for c in item[0].name),
                      on_result=record)
        elif args.jobs > 1 and len(todo) > 1:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(max_workers=args.jobs, mp_context=mp.get_context("spawn"),
                                     initializer=_worker_init, initargs=(args.threads,)) as pool:
                futures = {pool.submit(_eval_job, item): k for k, item in enumerate(todo)}
                for fut in as_completed(futures):
                    record(futures[fut], fut.result(), False)
        else:
            for k, item in enumerate(todo):
                record(k, _eval_job(item), False)
        bar.close()
        write_episodes(csv_path, blocks, order)
        loads.append(round(os.getloadavg()[0], 2))
        _record_session(out, started, "evaluated", loads)
        report.write_all(out, args, argv)
        loads.append(round(os.getloadavg()[0], 2))
        _record_session(out, started, "done", loads)
        if args.docs:
            report.write_docs(out, args, Path(args.docs), argv)
    except KeyboardInterrupt:
        loads.append(round(os.getloadavg()[0], 2))
        _record_session(out, started, "interrupted", loads)
        raise
    print(f"wrote {out / 'episodes.csv'}, {out / 'summary.md'} and the figures in {out / 'figures'} "
          f"({time.perf_counter() - t0:.0f} s)")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """``petic compare``: the exit code (2: a usage error, 130: interrupted; rerun the same command)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--suite" in argv:  # the protocol over the task suite (train/suite.py), with its own options
        from train import suite

        return suite.main([a for a in argv if a != "--suite"])
    for k, a in enumerate(argv):  # a bare --ray means a local Ray
        if a == "--ray" and (k + 1 == len(argv) or argv[k + 1].startswith("--")):
            argv.insert(k + 1, "local")

    def go() -> int:
        args = parse(Args, argv)
        try:
            run(args, argv)
        except KeyboardInterrupt:
            raise Interrupted(f"finished training runs, checkpoints and evaluated policies are kept in {args.out}; "
                              "rerun the same command to resume (a resumed comparison gives the same table as an "
                              "uninterrupted one)") from None
        return 0

    return run_command(go, "petic compare")


if __name__ == "__main__":
    raise SystemExit(main())
