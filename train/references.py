r"""Tune and evaluate every task's reference policies (``petic references``): the numbers of ``docs/tasks.md``.

For each task of :data:`petic_env.tasks.TASKS` (``--tasks a,b`` to choose):

1. **Tuning** (on the family's *train* episode seeds, :attr:`petic_env.tasks.Family.train_seeds`). A black-box
   grid search over the PETM's threshold :math:`\psi_2` (``--psi-grid``, plus the task preset's own
   :math:`\psi_2`; :math:`\psi_1` stays the preset's) and, on tasks with persistent excitation (the features
   :data:`PERSISTENT_FEATURES`: the error never vanishes), over the mixed-threshold offset
   :math:`\varepsilon = \bar\varepsilon\, W(y(0))` (``--eps-grid`` :math:`\bar\varepsilon`, relative to the
   initial :math:`W`; :math:`\varepsilon = 0` elsewhere). Every candidate runs on the same ``--tune-episodes``
   episodes (common random numbers), so the budget is *candidates x tune episodes* episodes per task
   (defaults: 11 :math:`\psi` values, 12 where the preset's is not among them, x 32 episodes, x 4 offsets
   with persistent excitation; ``--quick``: 4 (5) x 4 episodes). The tuned PETM of a weight :math:`\lambda`
   (``--lambdas``) is the candidate with the smallest sample mean over those episodes of

   .. math:: J_\lambda = \int_0^T |y(t)|^2\,dt + \lambda\,\frac{\text{messages}}{N}

   (messages sent and received, summed over the :math:`N` followers, :mod:`train.evaluation`; ties: the first
   candidate in grid order); each :math:`\lambda` gives one point, so the tuned PETMs trace a front.

   Then the **dynamic trigger** (:class:`agents.DynamicPETMPolicy`: Girard's internal variable :math:`\eta`,
   periodic form, fire iff :math:`\eta_k + \theta\sigma_k < 0`) on top of each tuned PETM: its :math:`\psi_2`,
   :math:`\varepsilon` and :math:`\psi_1`, the forgetting rate :math:`\beta = \gamma` (the preset's rate of
   :math:`W`), :math:`\eta_{\text{init}} = 0`, and :math:`\theta = \bar\theta\,\Delta e^{\beta\Delta}` for
   :math:`\bar\theta` in ``--theta-grid`` (multiples of the smallest :math:`\theta` that keeps :math:`\eta \ge 0`;
   :math:`\bar\theta = 1` spends all the stored slack at once, larger is closer to the static PETM), tuned on the
   same train episodes by the same :math:`J_\lambda`, with :math:`\theta = \infty` (the tuned PETM itself, its
   tuning row) as the first candidate: the dynamic row is never worse than the PETM on the train seeds, and it
   *is* the PETM where no :math:`\theta` helps. Budget: *distinct tuned PETMs* (at most one per :math:`\lambda`)
   x ``--theta-grid`` values x tune episodes (defaults: at most 3 x 3 x 32; ``--quick``: at most 3 x 2 x 4).

   Then the **asynchronous PETMs** of the learned methods' ``threshold`` view (:func:`tune_asynchronous`): each
   follower fires on its own test with a constant threshold, one for every follower (``petm-async``, the grid
   ``--psi-grid`` inside the view's action box) or one per agent type (``petm-typed``, a coordinate search from
   ``petm-async``'s), tuned by the same :math:`J_\lambda`: the analytic counterparts of a learned
   :math:`\psi_i(t)`, in the same view, so a learned method is not credited for what asynchronous or per-type
   constant thresholds already give.

   Then the **time-scheduled PETM** of the same view (``petm-scheduled``, :func:`tune_scheduled`,
   :class:`agents.ScheduledPETMPolicy`): every follower's threshold is :math:`\psi_{\text{early}}` at the first
   :math:`K` sampling instants and :math:`\psi_{\text{late}}` after, a full grid over the ordered pairs of
   :func:`threshold_grid` values and :math:`K` in ``--switch-grid``, tuned by the same :math:`J_\lambda`, with
   ``petm-async``'s constant candidates (:math:`\psi_{\text{early}} = \psi_{\text{late}}`) among them: it is
   never worse than ``petm-async`` on the train seeds. The analytic counterpart of a learned threshold that is
   low during the transient and high after it. Budget: *grid x (grid - 1) x* ``--switch-grid`` candidates x
   tune episodes, shared by every :math:`\lambda` (default on the paper's task: 8 x 7 x 6 = 336 x 16). The
   candidates that are on the train seeds' front of messages against the task's error (:func:`front_error`) are
   also evaluated on the test seeds (rows ``petm-scheduled-sweep``, in ``references.csv``): the scheduled PETMs'
   front, not only its tuned points, as ``petm-sweep`` is the PETM's.
2. **Evaluation** (on the family's *test* episode seeds, disjoint from the train ones): the tuned PETM of
   every :math:`\lambda`, the tuned dynamic trigger of every :math:`\lambda`, the tuned asynchronous PETMs of
   every :math:`\lambda` and the tuned scheduled PETM of every :math:`\lambda` (in the ``threshold`` view), the
   PETM sweep (every
   :math:`\psi_2` of the tuning grid at :math:`\varepsilon = 0`: the PETM front on the test episodes, rows
   ``petm-sweep``), fixed-period impulses every
   ``--periods`` instants (a front), burst-then-PETM
   (``--bursts`` k: every follower fires at the first k sampling instants, then the preset's PETM,
   :class:`agents.BurstPolicy`), the preset's (certified) PETM where ``task.certified``, always and never. All
   act in the ``--view`` Gymnasium view (default ``trigger``: the synchronous PETM, which Theorem 1 covers).

Metrics per policy (mean and the half-width of the 95 % Student-t interval over the test episodes,
:func:`train.evaluation.summarize`): messages per follower per second (of the horizon :math:`T`), impulses per
follower per second, :math:`\int_0^T|y|^2dt` and its part from the first sampling instant at or after
:math:`T/2` to :math:`T` (the steady-state cost: the error never vanishes on tasks with persistent
excitation), :math:`J_\lambda` for every :math:`\lambda`, the counts of converged
(:math:`|y(T)|^2 \le 10^{-6}|y(0)|^2`, ``--eps``) and diverged episodes, and the env steps per second measured
(one env advancing one sampling period; the episodes of a row run as one batched simulation, policy included).

Outputs in ``--out`` (default ``results/tasks``; ``results/tasks-quick`` under ``--quick``), written as they
go: ``references.jsonl`` (one JSON line per (task, policy, setting): the tuning candidates, with their
per-episode costs, and the evaluated policies), ``references.csv`` (the evaluated rows, flat) and
``tasks_table.md`` (one markdown row per task x policy, for ``docs/tasks.md``). A rerun of the same command
skips the rows already in ``references.jsonl`` (and gives the same table); a rerun with other numbers
(``references_args.json`` holds them) is refused naming the fields. Every file is written atomically and the
folder is locked for the run (:mod:`petic_env.safeio`).

    petic references --quick                                  # paper and fleet-8, a tiny budget (< 2 min)
    petic references --tasks paper,fleet-8 --out results/tasks
    python -m train.references --tasks paper --lambdas 0.01 0.1 1 --eval-episodes 200
"""

from __future__ import annotations

import csv
import io
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from petic_env.errors import ConfigError, Interrupted, check_float, check_int, check_seed
from petic_env.safeio import atomic_write_text, lock_output_dir, prepare_output_dir, run_command
from train.args import apply_quick, check_horizon, parse
from train.evaluation import DEFAULT_EPS, summarize

__all__ = ["Args", "Candidate", "DEFAULT_PSI_GRID", "DEFAULT_SWITCH_GRID", "DEFAULT_THETA_GRID", "PERSISTENT_FEATURES", "QUICK", "candidates",
           "dynamic_candidates", "evaluation_specs", "main", "persistent_excitation", "run", "run_episodes",
           "split_seeds", "summary", "task_seeds", "tune", "tune_asynchronous", "tune_scheduled"]

#: task features under which the error never vanishes (additive noise, a maneuvering leader): the tuning then
#: also searches the mixed-threshold offset epsilon
PERSISTENT_FEATURES = ("additive-noise", "maneuvering-leader")
#: the default grid of the PETM's psi_2 (the task preset's own psi_2 is added)
DEFAULT_PSI_GRID = (1.001, 1.01, 1.05, 1.1, 1.2, 1.5, 2.0, 3.0, 5.0, 10.0, 20.0)
#: the default grid of the scheduled PETM's switch instant K (its early phase: the first K sampling instants)
DEFAULT_SWITCH_GRID = (1, 2, 5, 10, 20, 50)
#: the default grid of the dynamic trigger's theta, in units of its smallest value Delta e^(beta Delta)
#: (theta = inf, the tuned PETM itself, is always a candidate too)
DEFAULT_THETA_GRID = (1.0, 4.0, 16.0)
#: what ``--quick`` puts in place of the budget fields left at their defaults
QUICK: Mapping[str, Any] = {"tasks": "paper,fleet-8", "psi_grid": (1.001, 1.1, 2.0, 10.0), "eps_grid": (0.0, 1e-2),
                            "tune_episodes": 4, "eval_episodes": 8, "periods": (2, 10), "bursts": (1, 2),
                            "theta_grid": (1.0, 4.0), "switch_grid": (1, 10)}
#: the fields that change the numbers: a rerun into the same ``--out`` must have the same values
NUMBER_FIELDS = ("view", "psi_grid", "eps_grid", "lambdas", "periods", "bursts", "tune_episodes", "eval_episodes",
                 "seed", "horizon", "eps", "theta_grid", "switch_grid")
#: number fields an older run did not record: absent from its ``references_args.json`` they match (their rows
#: are added to the old ones, which they do not change)
LATER_FIELDS = ("theta_grid", "switch_grid")
VIEWS = ("trigger", "agent_trigger")
#: the metrics of a row: name -> (column of tasks_table.md or "" for none)
ROW_METRICS = {"messages_per_follower_per_s": "messages / follower / s", "impulses_per_follower_per_s": "",
               "sq_integral": "∫₀ᵀ |y|² dt", "sq_integral_late": "∫ over [T/2, T]", "final_sq": ""}
POLICY_ORDER = ("petm-tuned", "dynamic-tuned", "petm-async", "petm-typed", "petm-scheduled", "petm-sweep",
                "petm-scheduled-sweep", "petm-certified", "burst",
                "fixed", "always", "never")
#: the view of the asynchronous PETMs ``petm-async``, ``petm-typed`` and ``petm-scheduled``: the learned methods' ``threshold`` view,
#: where each follower fires on its own test with the threshold its action sets (here a constant one)
THRESHOLD_VIEW = "threshold"


@dataclass
class Args:
    """Tune the PETM of every task on its family's train seeds and evaluate the reference policies on its test
    seeds (docs/tasks.md)."""

    tasks: str = field(default="", metadata={"help": "comma-separated task names (petic tasks); empty: every task"})
    out: str = field(default="", metadata={"help": "output folder (empty: results/tasks, results/tasks-quick "
                                                   "under --quick)"})
    quick: bool = field(default=False, metadata={"help": "a tiny budget: the fields left at their defaults take "
                                                         "train.references.QUICK (tasks paper and fleet-8, 4 psi x 4 "
                                                         "tune episodes, 8 test episodes, periods 2 and 10)"})
    view: str = field(default="trigger", metadata={"help": "Gymnasium view the policies act in: trigger "
                                                           "(synchronous, the certified form) or agent_trigger"})
    psi_grid: tuple[float, ...] = field(default=DEFAULT_PSI_GRID, metadata={
        "help": "PETM psi_2 candidates (>= 1; the preset's psi_2 is added); budget: candidates x tune episodes"})
    eps_grid: tuple[float, ...] = field(default=(0.0, 1e-3, 1e-2, 1e-1), metadata={
        "help": "mixed-threshold offsets, relative to W(y(0)), searched on tasks with persistent excitation only"})
    lambdas: tuple[float, ...] = field(default=(0.01, 0.1, 1.0), metadata={
        "help": "weights of messages per follower in J = int |y|^2 dt + lambda messages/N (one tuned PETM each)"})
    periods: tuple[int, ...] = field(default=(2, 5, 10, 20), metadata={
        "help": "fixed-period policies: fire every k sampling instants (k = 1 is the row 'always')"})
    bursts: tuple[int, ...] = field(default=(1, 2), metadata={"help": "burst-then-PETM: k instants of burst"})
    theta_grid: tuple[float, ...] = field(default=DEFAULT_THETA_GRID, metadata={
        "help": "dynamic trigger on each tuned PETM: theta in units of Delta e^(beta Delta) (>= 1; inf, the PETM, "
                "is added); budget: distinct tuned PETMs x values x tune episodes"})
    switch_grid: tuple[int, ...] = field(default=DEFAULT_SWITCH_GRID, metadata={
        "help": "scheduled PETM: the instants K of its early phase (>= 1); budget: threshold grid x (grid - 1) x "
                "values x tune episodes"})
    tune_episodes: int = field(default=32, metadata={"help": "training episodes per tuning candidate"})
    eval_episodes: int = field(default=100, metadata={"help": "test episodes per evaluated policy"})
    seed: int = field(default=0, metadata={"help": "offset of the first episode seed in each split's seed range"})
    horizon: float = field(default=0.0, metadata={"help": "episode length in seconds (0: each task's)"})
    eps: float = field(default=DEFAULT_EPS, metadata={"help": "converged: |y(T)|^2 <= eps |y(0)|^2"})
    progress: bool = field(default=True, metadata={"help": "progress bars (tqdm, on stderr)"})

    def __post_init__(self) -> None:
        if not isinstance(self.out, str):
            raise ConfigError("out", f"expected a folder path, got {self.out!r}")
        apply_quick(self, QUICK)
        from petic_env.tasks import TASKS, task_names

        self.task_names: tuple[str, ...] = task_names(self.tasks, "tasks", empty=tuple(TASKS))
        if not self.out:
            self.out = "results/tasks-quick" if self.quick else "results/tasks"
        if self.view not in VIEWS:
            raise ConfigError("view", f"expected one of {', '.join(VIEWS)}, got {self.view!r}")
        self.psi_grid = _floats(self.psi_grid, "psi_grid", 1.0, "thresholds psi_2 >= 1")
        self.eps_grid = _floats(self.eps_grid, "eps_grid", 0.0, "offsets >= 0 (relative to W(y(0)))")
        self.lambdas = _floats(self.lambdas, "lambdas", 0.0, "message weights >= 0")
        self.periods = _ints(self.periods, "periods")
        self.bursts = _ints(self.bursts, "bursts")
        self.theta_grid = _floats(self.theta_grid, "theta_grid", 1.0, "theta multiples >= 1 (of Delta e^(beta Delta))")
        self.switch_grid = _ints(self.switch_grid, "switch_grid")
        self.tune_episodes = check_int(self.tune_episodes, "tune_episodes", 1)
        self.eval_episodes = check_int(self.eval_episodes, "eval_episodes", 1)
        self.seed = check_seed(self.seed, "seed")
        check_horizon(self.horizon)
        self.eps = check_float(self.eps, "eps", 0.0, min_open=True, what="a tolerance > 0")
        task_seeds(self)  # every split holds the episodes asked for (an error names --tune/--eval-episodes)


def _floats(values: Any, name: str, minimum: float, what: str) -> tuple[float, ...]:
    if isinstance(values, str | bytes) or not isinstance(values, Sequence) or len(values) == 0:
        raise ConfigError(name, f"expected a non-empty list of {what}, got {values!r}")
    out = tuple(check_float(v, name, minimum, what=what) for v in values)
    if len(set(out)) != len(out):
        raise ConfigError(name, f"expected distinct values, got {list(out)}")
    return out


def _ints(values: Any, name: str) -> tuple[int, ...]:
    if isinstance(values, str | bytes) or not isinstance(values, Sequence) or len(values) == 0:
        raise ConfigError(name, f"expected a non-empty list of integers >= 1, got {values!r}")
    out = tuple(check_int(v, name, 1) for v in values)
    if len(set(out)) != len(out):
        raise ConfigError(name, f"expected distinct values, got {list(out)}")
    return out


# ---------------------------------------------------------------------- seeds and candidates
def split_seeds(task: str, split: str, episodes: int, offset: int = 0) -> list[int]:
    """The ``episodes`` episode seeds of ``task``'s family split ``split`` (``train`` or ``test``), from
    ``offset`` into the split's range (:attr:`~petic_env.tasks.Family.train_seeds`, ``test_seeds``).

    Raises
    ------
    ConfigError
        Naming ``tune_episodes`` / ``eval_episodes`` when the range has too few seeds past ``offset``.
    """
    from petic_env.errors import check_choice
    from petic_env.tasks import FAMILIES, TASKS

    check_choice(split, "split", ("train", "test"))
    fam = FAMILIES[TASKS[task].family]
    start, stop = fam.train_seeds if split == "train" else fam.test_seeds
    first, last = start + offset, start + offset + episodes
    if last > stop:
        what = "tune_episodes" if split == "train" else "eval_episodes"
        raise ConfigError(what, f"the {split} seeds of family {fam.name!r} are [{start}, {stop}): {episodes} "
                                f"episodes from offset --seed {offset} do not fit; expected at most "
                                f"{max(0, stop - start - offset)}")
    return list(range(first, last))


def task_seeds(args: Args) -> dict[str, dict[str, list[int]]]:
    """Every task's ``{"train": seeds, "test": seeds}``: all the randomness of a run, fixed here (the env seeds
    each episode's generator from its seed, :func:`gymnasium.utils.seeding.np_random`)."""
    return {t: {"train": split_seeds(t, "train", args.tune_episodes, args.seed),
                "test": split_seeds(t, "test", args.eval_episodes, args.seed)} for t in args.task_names}


def front_error(task: str) -> str:
    """The error of ``task``'s fronts: ``sq_integral_late`` (:math:`\\int_{T/2}^T|y|^2dt`, the steady-state cost)
    on tasks with persistent excitation, else ``sq_integral`` (:math:`\\int_0^T|y|^2dt`: the error vanishes and
    the transient is all there is)."""
    return "sq_integral_late" if persistent_excitation(task) else "sq_integral"


def persistent_excitation(task: str) -> bool:
    """Whether the error of ``task`` never vanishes (a feature of :data:`PERSISTENT_FEATURES`)."""
    from petic_env.tasks import TASKS

    return any(f in PERSISTENT_FEATURES for f in TASKS[task].features)


@dataclass(frozen=True)
class Candidate:
    """One PETM of the tuning grid: :math:`\\psi_2`, the relative offset :math:`\\bar\\varepsilon` and the absolute
    one :math:`\\varepsilon = \\bar\\varepsilon W(y(0))`."""

    psi: float
    eps_rel: float
    offset: float

    @property
    def setting(self) -> str:
        return f"psi={self.psi:g},eps={self.eps_rel:g}"


def env_kwargs(task: str, args: Args) -> dict[str, Any]:
    """The env arguments of ``task`` (the task's own, ``--horizon`` the one override)."""
    return {"task": task, **({"horizon": args.horizon} if args.horizon > 0 else {})}


def initial_W(cfg: Any) -> float:
    """:math:`W(y(0)) = y(0)^TPy(0)` of the env ``cfg`` (its deterministic initial state)."""
    from petic_env.dynamics import StackedModel
    from petic_env.trigger import lyapunov_W

    model = StackedModel.build(cfg.scenario, cfg.model)
    y0 = model.virtual(model.initial_state[None])
    return float(lyapunov_W(y0, np.asarray(cfg.resolved.trigger_weight), cfg.resolved.decay_rate, 0.0)[0])


def candidates(task: str, args: Args) -> list[Candidate]:
    """The tuning grid of ``task``: ``--psi-grid`` plus the preset's :math:`\\psi_2` (in increasing order), times
    the offsets of ``--eps-grid`` on tasks with persistent excitation (else :math:`\\varepsilon = 0`)."""
    from petic_env.envs.gym_view import view_config

    cfg = view_config(args.view, env_kwargs(task, args))
    psis = sorted(set(args.psi_grid) | {float(cfg.resolved.trigger_threshold)})
    if persistent_excitation(task):
        w0 = initial_W(cfg)
        return [Candidate(p, e, e * w0) for p in psis for e in sorted(set(args.eps_grid))]
    return [Candidate(p, 0.0, 0.0) for p in psis]


@dataclass(frozen=True)
class DynamicCandidate:
    """One dynamic trigger of the tuning grid: the tuned PETM it extends (:class:`Candidate`) and
    :math:`\\bar\\theta = \\theta / (\\Delta e^{\\beta\\Delta})`."""

    petm: Candidate
    theta_rel: float

    @property
    def setting(self) -> str:
        return f"{self.petm.setting},theta={self.theta_rel:g}"


def dynamic_candidates(tuned: Mapping[float, Mapping[str, Any]], args: Args) -> list[DynamicCandidate]:
    """The dynamic triggers to tune: ``--theta-grid`` (increasing) on every distinct tuned PETM of ``tuned``
    (:func:`tune` per lambda), in lambda order."""
    petms: list[Candidate] = []
    for lam in args.lambdas:
        t = tuned[lam]
        c = Candidate(t["psi"], t["eps_rel"], t["offset"])
        if c not in petms:
            petms.append(c)
    return [DynamicCandidate(c, r) for c in petms for r in sorted(args.theta_grid)]


def theta_min(task: str, args: Args) -> float:
    """:math:`\\Delta e^{\\beta\\Delta}` of ``task``'s dynamic trigger at its default :math:`\\beta` (the unit of
    ``--theta-grid``)."""
    return float(make_policy("dynamic", task, args).theta_min)


# ---------------------------------------------------------------------- episodes
def run_episodes(policy: Any, view: str, kwargs: Mapping[str, Any], seeds: Sequence[int],
                 eps: float = DEFAULT_EPS) -> dict[str, Any]:
    """One episode per seed with ``policy`` acting in ``view``, batched: :func:`train.evaluation.evaluate_policy`
    with the steady-state cost ``sq_integral_late`` (``late=True``: :math:`\\int|y|^2dt` over :math:`[T/2, T]`),
    plus ``num_agents``, ``horizon`` :math:`T`, ``steps`` (env steps: episodes x instants) and ``wall_s`` (the
    episodes' wall time, policy included). ``bound_violation`` and ``certified_rate`` are ``nan`` (no bound is
    computed: certifying a fleet's PETM for every candidate would cost more than its episodes)."""
    from petic_env.envs.gym_view import view_config
    from train.evaluation import PolicyBound, evaluate_policy

    cfg = view_config(view, dict(kwargs))
    no_bound = PolicyBound(math.nan, math.nan, False, "none")  # bound_violation is not reported here
    t0 = time.perf_counter()
    metrics: dict[str, Any] = evaluate_policy(policy, view, dict(kwargs), seeds, eps=eps, bound=no_bound, late=True)
    wall = time.perf_counter() - t0
    N = len(cfg.scenario.followers)
    metrics.update(num_agents=N, horizon=float(cfg.T), steps=len(seeds) * cfg.episode_steps, wall_s=wall)
    return metrics


def row_metrics(m: Mapping[str, Any], lambdas: Sequence[float]) -> dict[str, Any]:
    """The summary of one evaluated row: every :data:`ROW_METRICS` and :math:`J_\\lambda` as ``{mean, ci95, n}``
    (95 % Student-t over episodes), the converged and diverged counts, env steps per second."""
    N, T = m["num_agents"], m["horizon"]
    per = {"messages_per_follower_per_s": m["messages"] / N / T,
           "impulses_per_follower_per_s": m["agent_updates"] / N / T,
           "sq_integral": m["sq_integral"], "sq_integral_late": m["sq_integral_late"], "final_sq": m["final_sq"]}
    out: dict[str, Any] = {name: summary(values) for name, values in per.items()}
    out["J"] = {f"{lam:g}": summary(cost(m, lam)) for lam in lambdas}
    E = len(m["converged"])
    out.update(episodes=E, converged=int(np.sum(m["converged"])), diverged=int(np.sum(m["diverged"])),
               steps_per_s=m["steps"] / m["wall_s"] if m["wall_s"] > 0 else math.nan, wall_s=m["wall_s"])
    return out


def summary(values: Any) -> dict[str, Any]:
    """``{mean, ci95, n}`` of :func:`train.evaluation.summarize` (95 % Student-t over episodes, NaN ignored),
    computed on the values divided by their largest finite magnitude and scaled back: the squares in the
    standard deviation of a converged path's :math:`10^{-168}` would underflow to an interval of 0."""
    v = np.asarray(values, dtype=float)
    finite = np.abs(v[np.isfinite(v)])
    scale = float(finite.max()) if finite.size and finite.max() > 0 else 1.0
    mean, half, n = summarize(v / scale)
    return {"mean": mean * scale, "ci95": half * scale, "n": n}


def cost(m: Mapping[str, Any], lam: float) -> np.ndarray:
    """Per-episode :math:`J_\\lambda = \\int_0^T|y|^2dt + \\lambda\\,\\text{messages}/N` (``nan`` -> ``inf``)."""
    j = np.asarray(m["sq_integral"], dtype=float) + lam * np.asarray(m["messages"], dtype=float) / m["num_agents"]
    return np.where(np.isnan(j), np.inf, j)


# ---------------------------------------------------------------------- tuning
def tune(tune_rows: Sequence[Mapping[str, Any]], lam: float) -> dict[str, Any]:
    """The tuned PETM (or dynamic trigger: rows with ``theta_rel``; the PETM's rows have :math:`\\theta = \\infty`)
    of weight ``lam`` from the tuning rows of one task (in grid order): the candidate with the
    smallest sample mean of :math:`J_\\lambda` over the training episodes (ties: the first), with that mean, the
    half-width of its 95 % interval and ``close``: how many other candidates are within two standard errors of
    the paired difference (the same episodes), i.e. not told apart by this budget."""
    Js = [np.asarray(r["per_episode"]["sq_integral"], float) + lam * np.asarray(r["per_episode"]["messages"], float)
          / r["num_agents"] for r in tune_rows]
    Js = [np.where(np.isnan(j), np.inf, j) for j in Js]
    means = np.array([j.mean() for j in Js])
    best = int(np.argmin(means))
    js = summary(Js[best])
    close = 0
    for k, j in enumerate(Js):
        if k == best or not np.all(np.isfinite(j)) or not np.all(np.isfinite(Js[best])):
            continue
        d = j - Js[best]
        se = d.std(ddof=1) / math.sqrt(d.size) if d.size > 1 else math.inf
        close += bool(d.mean() <= 2 * se)
    r = tune_rows[best]
    return {"psi": r["psi"], "eps_rel": r["eps_rel"], "offset": r["offset"], "candidate": r["setting"],
            "theta_rel": float(r.get("theta_rel", math.inf)), "theta": float(r.get("theta", math.inf)),
            "J_train": {**js, "mean": float(means[best])}, "close": close,
            "candidates": len(tune_rows)}


# ---------------------------------------------------------------------- the evaluated policies
@dataclass(frozen=True)
class Spec:
    """One evaluated row: its policy label, setting and how to build the policy (``view``: the Gymnasium view it
    acts in, empty for ``--view``)."""

    policy: str
    setting: str
    name: str                      # agents.make_reference_policy name
    options: tuple[tuple[str, Any], ...] = ()
    params: tuple[tuple[str, Any], ...] = ()
    view: str = ""


def evaluation_specs(task: str, args: Args, tuned: Mapping[float, Mapping[str, Any]],
                     dynamic: Mapping[float, Mapping[str, Any]] | None = None,
                     asynchronous: Mapping[str, Mapping[float, Mapping[str, Any]]] | None = None,
                     scheduled: Mapping[str, Any] | None = None) -> list[Spec]:
    """The evaluated rows of ``task`` in table order (module docstring); ``tuned``: :func:`tune` per lambda of the
    PETM, ``dynamic``: of the dynamic trigger (``None``: the tuned PETMs, :math:`\\theta = \\infty`),
    ``asynchronous``: ``{"petm-async": ..., "petm-typed": ...}`` per lambda (:func:`tune_asynchronous`; ``None``:
    no such rows), ``scheduled``: the scheduled PETM per lambda and its train front (:func:`tune_scheduled`;
    ``None``: no such rows)."""
    from petic_env.tasks import TASKS

    specs = []
    for lam in args.lambdas:
        t = tuned[lam]
        specs.append(Spec("petm-tuned", f"lambda={lam:g}", "petm", (("psi", t["psi"]), ("offset", t["offset"])),
                          (("psi", t["psi"]), ("eps_rel", t["eps_rel"]), ("offset", t["offset"]),
                           ("lambda", lam), ("J_train", t["J_train"]), ("close", t["close"]),
                           ("candidates", t["candidates"]))))
    for lam in args.lambdas:  # the dynamic trigger; theta = inf is the tuned PETM (its episodes are shared)
        t = dynamic[lam] if dynamic is not None else tuned[lam]
        inf = not math.isfinite(t["theta_rel"])
        opts = (("psi", t["psi"]), ("offset", t["offset"])) + (() if inf else (("theta", t["theta"]),))
        specs.append(Spec("dynamic-tuned", f"lambda={lam:g}", "petm" if inf else "dynamic", opts,
                          (("psi", t["psi"]), ("eps_rel", t["eps_rel"]), ("offset", t["offset"]),
                           ("theta_rel", t["theta_rel"]), ("theta", t["theta"]), ("lambda", lam),
                           ("J_train", t["J_train"]), ("close", t["close"]), ("candidates", t["candidates"]))))
    for policy, per_lam in (asynchronous or {}).items():  # constant thresholds in the learned methods' view
        for lam in args.lambdas:
            t = per_lam[lam]
            specs.append(Spec(policy, f"lambda={lam:g}", "petm", (("psi", tuple(t["psi"])),),
                              (("psi", list(t["psi"])), ("types", t["types"]), ("eps_rel", 0.0), ("offset", 0.0),
                               ("lambda", lam), ("J_train", t["J_train"]), ("close", t["close"]),
                               ("candidates", t["candidates"])), view=THRESHOLD_VIEW))
    def schedule(policy: str, setting: str, c: Mapping[str, Any], *extra: tuple[str, Any]) -> Spec:
        options = (("psi", c["psi_late"]), ("psi_early", c["psi_early"]), ("switch", c["switch"]))
        return Spec(policy, setting, "scheduled", options, (*options, ("psi_late", c["psi_late"]), *extra),
                    view=THRESHOLD_VIEW)

    for lam in (args.lambdas if scheduled is not None else ()):  # a threshold low in the transient, high after
        t = scheduled["tuned"][lam]
        specs.append(schedule("petm-scheduled", f"lambda={lam:g}", t, ("eps_rel", 0.0), ("offset", 0.0),
                              ("lambda", lam), ("J_train", t["J_train"]), ("close", t["close"]),
                              ("candidates", t["candidates"])))
    # the PETM front on the test episodes: every psi_2 of the tuning grid at epsilon = 0 (the tuned rows pick
    # points of the train seeds' grid; the front a learned method is compared with needs the whole sweep)
    specs += [Spec("petm-sweep", f"psi={c.psi:g}", "petm", (("psi", c.psi), ("offset", 0.0)), (("psi", c.psi),))
              for c in candidates(task, args) if c.eps_rel == 0.0]
    # the scheduled PETMs' front on the test episodes: its train front's candidates (as petm-sweep is the PETM's)
    for c in (scheduled or {}).get("front", ()):
        specs.append(schedule("petm-scheduled-sweep",
                              f"early={c['psi_early']:g},late={c['psi_late']:g},switch={c['switch']}", c))
    if TASKS[task].certified:
        specs.append(Spec("petm-certified", "preset", "petm"))
    specs += [Spec("burst", f"k={k}", f"burst:{k}") for k in args.bursts]
    specs += [Spec("fixed", f"period={p}", "fixed", (("period", p),)) for p in args.periods]
    specs += [Spec("always", "", "always"), Spec("never", "", "never")]
    return specs


def make_policy(name: str, task: str, args: Args, view: str = "", **options: Any) -> Any:
    """The reference policy ``name`` of :func:`agents.make_reference_policy` in ``task``'s env and ``view``
    (default ``--view``)."""
    from agents import make_reference_policy
    from petic_env.envs import PeticGymEnv

    env = PeticGymEnv(view or args.view, **env_kwargs(task, args))
    return make_reference_policy(name, env, **options)


def agent_types(task: str) -> list[str]:
    """The type of each follower of ``task`` (agent order): its name without the index (``uav_3`` -> ``uav``)."""
    from petic_env.tasks import task_scenario

    return [name.rsplit("_", 1)[0] for name in task_scenario(task).agent_names]


def threshold_grid(task: str, args: Args) -> tuple[float, ...]:
    """The thresholds the asynchronous PETMs search: ``--psi-grid`` inside the ``threshold`` view's action box,
    and the box's ends."""
    from petic_env.envs import PeticGymEnv

    box = PeticGymEnv(THRESHOLD_VIEW, **env_kwargs(task, args)).action_space
    lo, hi = float(np.max(box.low)), float(np.min(box.high))
    return tuple(sorted({lo, hi} | {p for p in args.psi_grid if lo <= p <= hi}))


def tune_asynchronous(task: str, args: Args, rows: dict[tuple[str, str, str, str], dict[str, Any]],
                      train: Sequence[int], save: Any = None
                      ) -> dict[str, dict[float, dict[str, Any]]]:
    """Tune the asynchronous PETMs of ``task`` on the ``train`` seeds: ``{"petm-async": {lambda: tuned},
    "petm-typed": {lambda: tuned}}`` (:func:`tune`'s dicts, with ``types``: the threshold of each agent type).

    Both act in the ``threshold`` view with constant thresholds (each follower fires on its own test
    :math:`W(y(t)) > \\psi_i W(y(t_{s,i}))` with the task's :math:`\\varepsilon`; the learned methods set the same
    :math:`\\psi_i`, state-dependent). ``petm-async``: one :math:`\\psi` for every follower, the grid
    :func:`threshold_grid`; ``petm-typed``: one per agent type, a coordinate search from ``petm-async``'s
    :math:`\\psi`: each type in turn takes the grid value that minimises :math:`J_\\lambda` with the others held
    (the current value first, so ties keep it), one pass. Budget per task: at most *grid* + *lambdas x types x
    grid* candidates x ``--tune-episodes`` (candidates shared between lambdas are run once). The candidates'
    rows (``petm-typed`` tuning rows; the uniform ones are those whose types all agree) are added to ``rows``
    and ``save(rows)`` is called after each."""
    types = agent_types(task)
    names = list(dict.fromkeys(types))
    grid = threshold_grid(task, args)

    def row(values: Mapping[str, float]) -> dict[str, Any]:
        setting = ",".join(f"{t}={values[t]:g}" for t in names)
        key = ("tune", task, "petm-typed", setting)
        if key not in rows:
            psi = [float(values[t]) for t in types]
            pol = make_policy("petm", task, args, view=THRESHOLD_VIEW, psi=psi)
            m = run_episodes(pol, THRESHOLD_VIEW, env_kwargs(task, args), train, args.eps)
            rows[key] = tune_row(task, "petm-typed", setting, m, train, args.lambdas, psi=psi, eps_rel=0.0,
                                 offset=0.0, types={t: float(values[t]) for t in names})
            if save is not None:
                save(rows)
        return rows[key]

    def tuned(cands: Sequence[Mapping[str, Any]], lam: float) -> dict[str, Any]:
        t = tune(cands, lam)
        return {**t, "types": dict(cands[[c["setting"] for c in cands].index(t["candidate"])]["types"])}

    uniform = [row({t: p for t in names}) for p in grid]
    out: dict[str, dict[float, dict[str, Any]]] = {"petm-async": {}, "petm-typed": {}}
    for lam in args.lambdas:
        best = tuned(uniform, lam)
        out["petm-async"][lam] = best
        current = dict(best["types"])
        seen = {c["setting"]: c for c in uniform}
        for t in names:
            cands = [row({**current, t: p}) for p in (current[t], *[p for p in grid if p != current[t]])]
            seen.update({c["setting"]: c for c in cands})
            current = dict(tuned(cands, lam)["types"])
        final = row(current)
        out["petm-typed"][lam] = {**tuned([final], lam), "close": tuned(list(seen.values()), lam)["close"],
                                  "candidates": len(seen)}
    return out


def tune_scheduled(task: str, args: Args, rows: dict[tuple[str, str, str, str], dict[str, Any]],
                   train: Sequence[int], save: Any = None, tick: Any = None) -> dict[str, Any]:
    """Tune the time-scheduled PETM of ``task`` on the ``train`` seeds: ``{"tuned": {lambda: tuned}, "front":
    [...]}``, ``tuned`` :func:`tune`'s dict with ``psi_early``, ``psi_late`` and ``switch``, ``front`` the
    ``{psi_early, psi_late, switch}`` of the candidates on the train seeds' front of messages per follower per
    second against :func:`front_error` (means over the train episodes; in grid order).

    It acts in the ``threshold`` view (:class:`agents.ScheduledPETMPolicy`): every follower's threshold is
    :math:`\\psi_{\\text{early}}` at the sampling instants :math:`\\Delta, \\dots, K\\Delta` and
    :math:`\\psi_{\\text{late}}` after. The candidates: every ordered pair of distinct values of
    :func:`threshold_grid` times every :math:`K` of ``--switch-grid`` (rows ``petm-scheduled``, added to ``rows``,
    ``save(rows)`` after each), and the constant thresholds of ``petm-async`` (the uniform ``petm-typed`` rows of
    :func:`tune_asynchronous`, which must have run: the same episodes, so the scheduled PETM is never worse than
    ``petm-async`` on the train seeds). Every candidate runs once, for all lambdas; ``tick()`` is called after
    each grid point (run or found in ``rows``), for a progress bar."""
    types = agent_types(task)
    names = list(dict.fromkeys(types))
    grid = threshold_grid(task, args)
    uniform = []
    for p in grid:
        key = ("tune", task, "petm-typed", ",".join(f"{t}={p:g}" for t in names))
        if key not in rows:
            raise ConfigError("tune_scheduled", f"the constant-threshold row {key[3]!r} of {task!r} is missing: "
                                                "run tune_asynchronous first")
        uniform.append({**rows[key], "psi_early": p, "psi_late": p, "switch": 1})
    cands = list(uniform)
    for K in sorted(args.switch_grid):
        for pe in grid:
            for pl in grid:
                if pe == pl:
                    continue
                setting = f"early={pe:g},late={pl:g},switch={K}"
                key = ("tune", task, "petm-scheduled", setting)
                if key not in rows:
                    pol = make_policy("scheduled", task, args, view=THRESHOLD_VIEW, psi=pl, psi_early=pe, switch=K)
                    m = run_episodes(pol, THRESHOLD_VIEW, env_kwargs(task, args), train, args.eps)
                    rows[key] = tune_row(task, "petm-scheduled", setting, m, train, args.lambdas, psi=pl,
                                         psi_early=pe, psi_late=pl, switch=K, eps_rel=0.0, offset=0.0)
                    if save is not None:
                        save(rows)
                if tick is not None:
                    tick()
                cands.append(rows[key])
    out: dict[float, dict[str, Any]] = {}
    for lam in args.lambdas:
        t = tune(cands, lam)
        best = cands[[c["setting"] for c in cands].index(t["candidate"])]
        out[lam] = {**t, "psi_early": float(best["psi_early"]), "psi_late": float(best["psi_late"]),
                    "switch": int(best["switch"])}
    from train.fronts import pareto_front

    metric = front_error(task)
    m = np.array([c["messages_per_follower_per_s"]["mean"] for c in cands], dtype=float)
    e = np.array([c[metric]["mean"] for c in cands], dtype=float)
    ok = np.flatnonzero(np.isfinite(m) & np.isfinite(e))  # a diverged candidate is on no front
    front = pareto_front(m[ok], e[ok]) if ok.size else None
    on_front = [] if front is None else sorted(int(ok[k]) for k in front.index)
    out_front = [{"psi_early": float(cands[i]["psi_early"]), "psi_late": float(cands[i]["psi_late"]),
                  "switch": int(cands[i]["switch"])} for i in on_front]
    return {"tuned": out, "front": out_front}


# ---------------------------------------------------------------------- the rows on disk
def _key(row: Mapping[str, Any]) -> tuple[str, str, str, str]:
    return (row["kind"], row["task"], row["policy"], row["setting"])


def read_rows(path: Path) -> dict[tuple[str, str, str, str], dict[str, Any]]:
    """The rows of ``references.jsonl`` by key; a line that does not parse (a file edited or cut by hand) is
    dropped with a message, and its row is redone."""
    rows: dict[tuple[str, str, str, str], dict[str, Any]] = {}
    if not path.is_file():
        return rows
    for k, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            rows[_key(row)] = row
        except (ValueError, KeyError, TypeError):
            print(f"warning: {path}: line {k} is not a row (damaged?); dropped, its row is redone", file=sys.stderr,
                  flush=True)
    return rows


def _json_default(value: Any) -> Any:
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON: {type(value).__name__}")


def write_rows(path: Path, rows: Mapping[tuple[str, str, str, str], Mapping[str, Any]]) -> None:
    """``references.jsonl``, whole and atomically (one JSON line per row)."""
    atomic_write_text(path, "".join(json.dumps(r, default=_json_default, allow_nan=True) + "\n"
                                    for r in rows.values()))


def _eval_rows(rows: Mapping[tuple[str, str, str, str], Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    from petic_env.tasks import TASKS

    order = {t: k for k, t in enumerate(TASKS)}
    pol = {p: k for k, p in enumerate(POLICY_ORDER)}
    ev = [r for r in rows.values() if r["kind"] == "eval"]
    return sorted(ev, key=lambda r: (order.get(r["task"], len(order)), pol.get(r["policy"], len(pol)),
                                     r.get("order", 0)))


def write_csv(path: Path, rows: Mapping[tuple[str, str, str, str], Mapping[str, Any]]) -> None:
    """``references.csv``: the evaluated rows, one per (task, policy, setting), every metric as mean, ci95, n."""
    ev = _eval_rows(rows)
    lambdas = sorted({lam for r in ev for lam in r["J"]}, key=float)
    head = ["task", "policy", "setting", "psi", "eps_rel", "offset", "theta_rel", "episodes", "converged", "diverged",
            "steps_per_s", "wall_s"]
    for m in ROW_METRICS:
        head += [f"{m}_mean", f"{m}_ci95", f"{m}_n"]
    for lam in lambdas:
        head += [f"J_{lam}_mean", f"J_{lam}_ci95"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(head)
    for r in ev:
        line = [r["task"], r["policy"], r["setting"], r["params"].get("psi", ""), r["params"].get("eps_rel", ""),
                r["params"].get("offset", ""), r["params"].get("theta_rel", ""), r["episodes"], r["converged"],
                r["diverged"],
                f"{r['steps_per_s']:.6g}", f"{r['wall_s']:.6g}"]
        for m in ROW_METRICS:
            line += [f"{r[m]['mean']:.10g}", f"{r[m]['ci95']:.6g}", r[m]["n"]]
        for lam in lambdas:
            j = r["J"].get(lam, {"mean": math.nan, "ci95": math.nan})
            line += [f"{j['mean']:.10g}", f"{j['ci95']:.6g}"]
        w.writerow(line)
    atomic_write_text(path, buf.getvalue())


def _pm(v: Mapping[str, Any]) -> str:
    mean, half = v["mean"], v["ci95"]
    if not math.isfinite(mean):
        return "–"
    return f"{mean:.3g}" if not math.isfinite(half) else f"{mean:.3g} ± {half:.2g}"


def write_table(path: Path, rows: Mapping[tuple[str, str, str, str], Mapping[str, Any]], args: Args) -> None:
    """``tasks_table.md``: how the numbers were made, then one row per task x policy (setting)."""
    ev = _eval_rows(rows)
    lines = [
        "<!-- written by `petic references` (train/references.py); do not edit by hand -->",
        "",
        f"Tuning: a grid search on each family's **train** seeds, {len(args.psi_grid)} values of ψ₂ "
        f"({', '.join(f'{p:g}' for p in args.psi_grid)}) and the preset's ψ₂ where it is not among them, "
        f"times {len(args.eps_grid)} offsets ε/W(y(0)) ({', '.join(f'{e:g}' for e in args.eps_grid)}) on tasks "
        f"with persistent excitation only, x {args.tune_episodes} episodes per candidate; the tuned PETM of λ "
        "minimises the mean of "
        f"J = ∫|y|²dt + λ·messages/N (λ ∈ {{{', '.join(f'{lam:g}' for lam in args.lambdas)}}}). The dynamic "
        "trigger (Girard's η, periodic form, β = the preset's γ, η₀ = 0) extends each tuned PETM with θ/θ_min ∈ "
        f"{{∞, {', '.join(f'{r:g}' for r in sorted(args.theta_grid))}}} (θ_min = Δe^(βΔ); ∞: the PETM), tuned "
        "the same way. The asynchronous PETMs (`petm-async`: one constant ψ for every follower; `petm-typed`: one "
        "per agent type, a coordinate search from it) act in the `threshold` view, each follower on its own test, "
        "tuned by the same J. The scheduled PETM (`petm-scheduled`, same view) uses ψ_early at the first K "
        f"sampling instants and ψ_late after, a full grid over ordered pairs of those thresholds x K ∈ "
        f"{{{', '.join(str(k) for k in sorted(args.switch_grid))}}} with the constant ones among them, tuned by "
        "the same J. Evaluation: "
        f"{args.eval_episodes} episodes on the family's **test** seeds (disjoint from the train ones), view "
        f"`{args.view}`. Entries: mean ± half-width of the 95 % Student-t interval over episodes; converged: "
        f"|y(T)|² ≤ {args.eps:g}·|y(0)|²; steps/s: env steps (one env, one sampling period) per second of wall "
        "time, the row's episodes batched, policy included, on the machine of the run. The PETM sweep (every ψ₂ "
        "of the grid at ε = 0 on the test episodes, the PETM front of `petic compare --suite`) is in "
        "`references.csv` (rows `petm-sweep`), not in this table, nor is the scheduled PETMs' front (the candidates "
        "on the train seeds' front, on the test episodes: rows `petm-scheduled-sweep`).",
        "",
        "| task | policy | setting | tuned ψ₂ (ε/W₀) [θ/θ_min] | messages / follower / s | ∫₀ᵀ \\|y\\|² dt | "
        "∫ over [T/2, T] | converged | diverged | steps/s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in ev:
        if r["policy"] in ("petm-sweep", "petm-scheduled-sweep"):
            continue
        p = r["params"]
        tuned = f"{p['psi']:g} ({p['eps_rel']:g})" if r["policy"] in ("petm-tuned", "dynamic-tuned") else ""
        if r["policy"] in ("petm-async", "petm-typed"):
            tuned = ", ".join(f"{t} {v:g}" for t, v in p["types"].items())
        if r["policy"] == "dynamic-tuned":
            tuned += f" [{p['theta_rel']:g}]"
        if r["policy"] == "petm-scheduled":
            tuned = f"{p['psi_early']:g} → {p['psi_late']:g} after K = {p['switch']}"
        lines.append(f"| {r['task']} | {r['policy']} | {r['setting']} | {tuned} | "
                     f"{_pm(r['messages_per_follower_per_s'])} | {_pm(r['sq_integral'])} | "
                     f"{_pm(r['sq_integral_late'])} | {r['converged']}/{r['episodes']} | "
                     f"{r['diverged']}/{r['episodes']} | {r['steps_per_s']:.3g} |")
    atomic_write_text(path, "\n".join(lines) + "\n")


def check_same_numbers(out: Path, args: Args) -> None:
    """Refuse a rerun into ``out`` with other numbers than the rows there (``references_args.json``), naming the
    fields; write the file on a first run."""
    path = out / "references_args.json"
    now = json.loads(json.dumps({k: getattr(args, k) for k in NUMBER_FIELDS}))
    if path.is_file():
        try:
            before = json.loads(path.read_text(encoding="utf-8"))
        except ValueError:
            before = None
        if isinstance(before, dict):
            diff = [k for k in NUMBER_FIELDS if before.get(k) != now[k] and not (k in LATER_FIELDS and k not in before)]
            if diff:
                opts = ", ".join("--" + k.replace("_", "-") for k in diff)
                raise ConfigError("--out", f"{out} holds rows made with other values of {opts} "
                                           f"({'; '.join(f'{k}: {before.get(k)!r}' for k in diff)}); choose "
                                           "another --out or the same values")
    atomic_write_text(path, json.dumps(now, indent=1) + "\n")


# ---------------------------------------------------------------------- the run
def tune_row(task: str, policy: str, setting: str, m: Mapping[str, Any], seeds: Sequence[int],
             lambdas: Sequence[float], **params: Any) -> dict[str, Any]:
    """One tuning row of ``references.jsonl``: the candidate's ``params``, its train seeds' range, the
    per-episode costs :func:`tune` reads and the summary of :func:`row_metrics`."""
    return {"kind": "tune", "task": task, "policy": policy, "setting": setting, **params,
            "num_agents": m["num_agents"], "seeds": [seeds[0], seeds[-1]],
            "per_episode": {"sq_integral": m["sq_integral"], "messages": m["messages"], "diverged": m["diverged"]},
            **row_metrics(m, lambdas)}


def run(args: Args) -> Path:
    """Tune and evaluate every task of ``args`` into ``args.out`` (module docstring); the output folder."""
    from tqdm.auto import tqdm

    seeds = task_seeds(args)  # every seed of the run, fixed at the top (seeding)
    out = prepare_output_dir(args.out, "--out")
    lock_output_dir(out, "--out")
    check_same_numbers(out, args)
    jsonl, csv_path, table = out / "references.jsonl", out / "references.csv", out / "tasks_table.md"
    rows = read_rows(jsonl)
    started = time.perf_counter()
    for task in args.task_names:
        cands = candidates(task, args)
        tune_todo = [c for c in cands if ("tune", task, "petm", c.setting) not in rows]
        n_eval = 2 * len(args.lambdas) + len(args.bursts) + len(args.periods) + 2 + 1 + len(args.psi_grid)
        bar = tqdm(total=len(cands) + n_eval, desc=task, unit="row", disable=not args.progress, file=sys.stderr)
        bar.update(len(cands) - len(tune_todo))
        for c in tune_todo:
            pol = make_policy("petm", task, args, psi=c.psi, offset=c.offset)
            m = run_episodes(pol, args.view, env_kwargs(task, args), seeds[task]["train"], args.eps)
            row = tune_row(task, "petm", c.setting, m, seeds[task]["train"], args.lambdas, psi=c.psi,
                           eps_rel=c.eps_rel, offset=c.offset)
            rows[_key(row)] = row
            write_rows(jsonl, rows)
            bar.update(1)
        tune_rows = [rows[("tune", task, "petm", c.setting)] for c in cands]
        tuned = {lam: tune(tune_rows, lam) for lam in args.lambdas}
        dcands = dynamic_candidates(tuned, args)
        bar.total = len(cands) + len(dcands) + n_eval
        bar.refresh()
        unit = theta_min(task, args)
        for d in dcands:
            if ("tune", task, "dynamic", d.setting) in rows:
                bar.update(1)
                continue
            pol = make_policy("dynamic", task, args, psi=d.petm.psi, offset=d.petm.offset, theta=d.theta_rel * unit)
            m = run_episodes(pol, args.view, env_kwargs(task, args), seeds[task]["train"], args.eps)
            row = tune_row(task, "dynamic", d.setting, m, seeds[task]["train"], args.lambdas, psi=d.petm.psi,
                           eps_rel=d.petm.eps_rel, offset=d.petm.offset, theta_rel=d.theta_rel,
                           theta=float(pol.theta), beta=float(pol.beta))
            rows[_key(row)] = row
            write_rows(jsonl, rows)
            bar.update(1)
        dynamic = {}
        for lam in args.lambdas:  # theta = inf (the tuned PETM's own row) first: ties keep the static PETM
            t = tuned[lam]
            petm_row = rows[("tune", task, "petm", Candidate(t["psi"], t["eps_rel"], t["offset"]).setting)]
            dyn_rows = [rows[("tune", task, "dynamic", d.setting)] for d in dcands
                        if (d.petm.psi, d.petm.offset) == (t["psi"], t["offset"])]
            dynamic[lam] = tune([petm_row, *dyn_rows], lam)
        asynchronous = tune_asynchronous(task, args, rows, seeds[task]["train"], lambda r: write_rows(jsonl, r))
        n_grid = len(threshold_grid(task, args))
        n_sched = n_grid * (n_grid - 1) * len(args.switch_grid)
        bar.total += n_sched
        bar.refresh()
        scheduled = tune_scheduled(task, args, rows, seeds[task]["train"], lambda r: write_rows(jsonl, r),
                                   bar.update)
        specs = evaluation_specs(task, args, tuned, dynamic, asynchronous, scheduled)
        bar.total = len(cands) + len(dcands) + n_sched + len(specs)
        bar.refresh()
        cache: dict[tuple[str, tuple[tuple[str, Any], ...]], dict[str, Any]] = {}
        for order, spec in enumerate(specs):
            key = ("eval", task, spec.policy, spec.setting)
            params = dict(spec.params)
            done = rows.get(key, {}).get("params", {})
            if key in rows and all(done.get(k) == params.get(k) for k in ("psi", "theta_rel", "psi_early", "switch")):
                bar.update(1)
                continue
            ck = (spec.name, spec.options, spec.view)
            if ck not in cache:  # two lambdas that tuned to the same PETM share its episodes
                pol = make_policy(spec.name, task, args, view=spec.view, **dict(spec.options))
                cache[ck] = run_episodes(pol, spec.view or args.view, env_kwargs(task, args), seeds[task]["test"],
                                         args.eps)
            m = cache[ck]
            row = {"kind": "eval", "task": task, "policy": spec.policy, "setting": spec.setting, "order": order,
                   "name": spec.name, "view": spec.view or args.view, "params": {**dict(spec.options), **params},
                   "seeds": [seeds[task]["test"][0], seeds[task]["test"][-1]], **row_metrics(m, args.lambdas)}
            rows[key] = row
            write_rows(jsonl, rows)
            bar.update(1)
        bar.close()
        write_csv(csv_path, rows)
        write_table(table, rows, args)
    write_csv(csv_path, rows)
    write_table(table, rows, args)
    print(f"wrote {jsonl}, {csv_path} and {table} ({time.perf_counter() - started:.0f} s)", flush=True)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """``petic references``: the exit code (2: a usage error, 130: interrupted; rerun the same command)."""

    def go() -> int:
        args = parse(Args, argv)
        try:
            run(args)
        except KeyboardInterrupt:
            raise Interrupted(f"the finished rows are kept in {args.out}/references.jsonl; rerun the same command "
                              "to resume") from None
        return 0

    return run_command(go, "petic references")


if __name__ == "__main__":
    raise SystemExit(main())
