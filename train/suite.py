r"""The benchmark protocol over the task suite (``petic compare --suite``): learned against tuned analytic
triggers on each task's held-out episodes, with seed-level statistics.

For each task of ``--tasks`` (default: the paper's, ``noisy`` (additive noise and a maneuvering leader),
``lossy-0.1`` and ``fleet-32``):

1. **Analytic references** (:mod:`train.references`, into ``OUT/references``): the PETM tuned on the family's
   *train* episode seeds for each weight :math:`\lambda` of ``--lambdas`` (a grid search, budget
   *candidates x* ``--tune-episodes``), the PETM sweep over the whole grid of :math:`\psi_2`, the fixed-period
   front, burst-then-PETM, the dynamic event trigger, the asynchronous and time-scheduled PETMs of the
   ``threshold`` view (``petm-async``, ``petm-typed``, ``petm-scheduled``) and the certified PETM where the theory
   applies, each evaluated on the family's *test* seeds.
2. **Learned triggers** (``--methods``, :data:`METHODS`), for every :math:`\lambda` and every training seed of
   ``--seeds``: ``ppo-threshold``, SB3 PPO on the ``threshold`` Gymnasium view (one controller outputs each
   follower's threshold :math:`\psi_i`, so its deterministic (mean) action *is* the controller a user deploys: a
   PETM with state-dependent thresholds); ``ppo-shared-threshold``, one PPO network shared by the followers of the
   ParallelEnv, each choosing its own :math:`\psi_i` from its own observation (it acts for any number of followers);
   ``sac-threshold``, SAC on the ``threshold`` view with PPO's network size (two hidden layers of 64) and one
   gradient step per env transition (not in the default list: on these 2 cores SAC's update per env step makes a
   run of 50,000 steps take about 9 minutes, several times PPO's); ``ippo-threshold`` and ``mappo-threshold``
   (:mod:`train.skrl_marl`, not in the default list either), skrl's multi-agent PPO: a Gaussian policy per
   follower choosing its own :math:`\psi_i` from its own observation, with a value net of the agent's observation
   (IPPO) or of the ParallelEnv's global ``state()`` (MAPPO: centralised critics), rollouts of ``--n-steps`` env
   steps of one env, every follower getting the team's reward. Each acts in :math:`[-1, 1]` mapped onto the env's
   threshold box (``--action-rescale`` of the training scripts: a Gaussian policy's initial mean is then the
   box's middle, not its edge). Every method gets the same env steps
   (``--total-timesteps``; the shared policy's budget counts agent-steps, so it gets :math:`N` times that; IPPO and
   MAPPO count env steps, each moving every follower, as the central controller does). The
   reward is the env's per-step

   .. math:: r = -\sum_i \Big(y_i^T P_{ii} y_i\,\Delta + \frac{\lambda}{N}(\text{sent}_i + \text{received}_i)\Big)

   (``tracking_weight`` 1, ``communication_weight`` :math:`\lambda/N`, no terminal term; the shared policy's
   followers, and IPPO's and MAPPO's, each get this team reward), so the return is :math:`-(\int y^TPy\,dt + \lambda\,\text{messages}/N)`,
   the training counterpart of the metric :math:`J_\lambda` of :mod:`train.references` (which weights
   :math:`|y|^2`), with discount ``--gamma`` (default 0.999: a 555-step episode's last steps still count at the
   first). Training episodes are drawn from the generator of the training seed; none is a test episode.
   ``--jobs J`` trains J runs at once (processes of one thread each).
3. **Evaluation**: every trained run in its deterministic form on the same test episodes as the references; with
   ``--transfer train:test`` pairs of one family (default ``noisy:noisy-2x,lossy-0.1:lossy-0.3``: twice the noise,
   an unseen loss rate) the runs trained on the train task are also evaluated on the test task, against the test
   task's own reference front (its rows are labelled ``method (trained on train)``): generalisation.
4. **Statistics** (:mod:`train.fronts`): per task, the *reference front* is the lower envelope of every analytic
   policy's (error, messages) point (messages per follower per second; the error is the steady-state cost
   :math:`\int_{T/2}^T|y|^2dt` on tasks with persistent excitation, else :math:`\int_0^T|y|^2dt`). Per learned
   method and :math:`\lambda`: the **messages saved at matched error**, :math:`1 - m/m_{\text{front}}(e)`, one
   value per training run (its test episodes averaged first), interpolated only inside the front's range (runs
   outside are counted, not dropped silently), with a 95 % bootstrap interval over runs; and the area between
   the learned front (its per-:math:`\lambda` means) and the reference front (the mean :math:`\log_{10}` ratio
   of messages at matched error).

Outputs in ``--out`` (default ``results/suite``; ``results/suite-quick`` under ``--quick``), written as they go:
``references/`` (the analytic rows), ``runs/<method>_<task>_lam<λ>_s<seed>/`` (the training runs, checkpointed),
``learned.jsonl`` (one line per evaluated run), ``suite.csv`` (every evaluated point, flat), ``summary.md``
(the summary table: task x method) and ``figures/front_<task>.png`` and ``figures/learning_<task>.png`` (each run's
training episode returns). A rerun of the same command resumes: the
finished references, trained runs and evaluated runs are not redone; a rerun with other numbers is refused
naming the fields (``suite_args.json``).

    petic compare --suite --quick                  # every column and figure in minutes
    petic compare --suite --out results/suite      # the protocol (budget: see docs/results.md)
    python -m train.suite --tasks paper,noisy --seeds 1 2 3 --lambdas 0.01 0.1 1 --transfer noisy:noisy-2x
"""

from __future__ import annotations

import csv
import io
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from petic_env.errors import ConfigError, check_float, check_int, check_seed
from petic_env.safeio import atomic_write_text, lock_output_dir, prepare_output_dir, run_command
from train.args import apply_quick, parse

__all__ = ["Args", "DEFAULT_TASKS", "QUICK", "error_metric", "main", "reference_points", "run", "summary_rows"]

#: the protocol's default tasks (issue 24: the paper's, additive noise + maneuvering leader, lossy, a 32-fleet)
DEFAULT_TASKS = "paper,noisy,lossy-0.1,fleet-32"
#: what ``--quick`` puts in place of the budget fields left at their defaults
QUICK: Mapping[str, Any] = {"seeds": (1, 2), "lambdas": (0.01, 1.0), "methods": ("ppo-threshold",),
                            "total_timesteps": 1280, "num_envs": 2, "n_steps": 64, "tune_episodes": 4,
                            "eval_episodes": 8, "transfer": "noisy:noisy-2x"}
#: learned method -> (training script, algorithm, action mode: the view it acts in when evaluated)
METHODS: Mapping[str, tuple[str, str, str]] = {"ppo-threshold": ("ppo", "ppo", "threshold"),
                                               "ppo-shared-threshold": ("ppo_shared", "ppo", "threshold"),
                                               "sac-threshold": ("ppo", "sac", "threshold"),
                                               "ippo-threshold": ("skrl_marl", "ippo", "threshold"),
                                               "mappo-threshold": ("skrl_marl", "mappo", "threshold")}
DEFAULT_METHODS = ("ppo-threshold", "ppo-shared-threshold")
#: the default generalisation pairs (train task: test task of one family, docs/tasks.md)
DEFAULT_TRANSFER = "noisy:noisy-2x,lossy-0.1:lossy-0.3"
#: the fields that change the numbers: a rerun into the same ``--out`` must have the same values
NUMBER_FIELDS = ("tasks", "seeds", "lambdas", "methods", "transfer", "total_timesteps", "num_envs", "n_steps",
                 "gamma", "learning_rate", "tune_episodes", "eval_episodes")
#: analytic rows of the references that take part in the reference front (``never`` sends nothing: no point on
#: a log axis; ``always`` is the fixed period 1)
FRONT_POLICIES = ("petm-tuned", "petm-sweep", "petm-certified", "dynamic-tuned", "petm-async", "petm-typed",
                  "petm-scheduled", "petm-scheduled-sweep", "burst", "fixed", "always")


@dataclass
class Args:
    """Learned against tuned analytic triggers on the task suite's held-out episodes (issue 24's protocol)."""

    tasks: str = field(default=DEFAULT_TASKS, metadata={"help": "comma-separated task names (petic tasks)"})
    out: str = field(default="", metadata={"help": "output folder (empty: results/suite, results/suite-quick "
                                                   "under --quick)"})
    quick: bool = field(default=False, metadata={"help": "a tiny budget: the fields left at their defaults take "
                                                         "train.suite.QUICK (ppo-threshold, 2 seeds, 2 lambdas, "
                                                         "1280 steps on 2 envs: one finished episode per env)"})
    seeds: tuple[int, ...] = field(default=(1, 2, 3, 4, 5), metadata={"help": "training seeds (one run each)"})
    lambdas: tuple[float, ...] = field(default=(0.01, 0.1, 1.0), metadata={
        "help": "weights of messages per follower (the reward's and J's lambda; one tuned PETM and one learned "
                "run per seed each)"})
    methods: tuple[str, ...] = field(default=DEFAULT_METHODS, metadata={
        "help": "learned methods (train.suite.METHODS): ppo-threshold (one PPO controller of the threshold view), "
                "ppo-shared-threshold (one PPO network shared by the followers, each choosing its own psi_i), "
                "sac-threshold (SAC on the threshold view), ippo-threshold / mappo-threshold (skrl's IPPO / MAPPO: "
                "a policy per follower choosing its own psi_i; MAPPO's critics read the global state)"})
    transfer: str = field(default=DEFAULT_TRANSFER, metadata={
        "help": "generalisation: comma-separated train:test task pairs of one family; the runs trained on the train "
                "task are also evaluated on the test task's episodes against its reference front ('' : none)"})
    jobs: int = field(default=1, metadata={"help": "training runs at once (processes of one thread each)"})
    total_timesteps: int = field(default=50_000, metadata={"help": "environment steps per training run"})
    num_envs: int = field(default=16, metadata={"help": "parallel environments per training run"})
    n_steps: int = field(default=256, metadata={"help": "PPO rollout length per env"})
    gamma: float = field(default=0.999, metadata={"help": "discount factor (>= 0.999: the reward is per step)"})
    learning_rate: float = field(default=3e-4, metadata={"help": "PPO step size"})
    tune_episodes: int = field(default=16, metadata={"help": "training episodes per PETM tuning candidate"})
    eval_episodes: int = field(default=50, metadata={"help": "test episodes per evaluated policy"})
    progress: bool = field(default=True, metadata={"help": "progress bars (tqdm, on stderr)"})
    docs: str = field(default="", metadata={"help": "also write DOCS/results.md, DOCS/results-appendix.md, "
                                                    "DOCS/results/*.csv and DOCS/figures/suite/*.png from this run "
                                                    "(train.results_page)"})

    def __post_init__(self) -> None:
        apply_quick(self, QUICK)
        if not isinstance(self.out, str):
            raise ConfigError("out", f"expected a folder path, got {self.out!r}")
        if not self.out:
            self.out = "results/suite-quick" if self.quick else "results/suite"
        from petic_env.tasks import task_names

        self.task_names: tuple[str, ...] = task_names(self.tasks, "tasks")
        if isinstance(self.seeds, str | bytes) or not isinstance(self.seeds, Sequence) or not self.seeds:
            raise ConfigError("seeds", f"expected a non-empty list of seeds, got {self.seeds!r}")
        self.seeds = tuple(check_seed(s, "seeds") for s in self.seeds)
        if len(set(self.seeds)) != len(self.seeds):
            raise ConfigError("seeds", f"expected distinct seeds, got {list(self.seeds)}")
        if isinstance(self.lambdas, str | bytes) or not isinstance(self.lambdas, Sequence) or not self.lambdas:
            raise ConfigError("lambdas", f"expected a non-empty list of weights > 0, got {self.lambdas!r}")
        self.lambdas = tuple(check_float(v, "lambdas", 0.0, min_open=True, what="weights > 0")
                             for v in self.lambdas)
        if len(set(self.lambdas)) != len(self.lambdas):
            raise ConfigError("lambdas", f"expected distinct weights, got {list(self.lambdas)}")
        if isinstance(self.methods, str | bytes) or not isinstance(self.methods, Sequence) or not self.methods:
            raise ConfigError("methods", f"expected a non-empty list of {', '.join(METHODS)}, got {self.methods!r}")
        for mth in self.methods:
            if mth not in METHODS:
                raise ConfigError("methods", f"unknown method {mth!r}; expected names from {', '.join(METHODS)}")
        if len(set(self.methods)) != len(self.methods):
            raise ConfigError("methods", f"a method named twice in {list(self.methods)}")
        skrl_methods = [m for m in self.methods if METHODS[m][0] == "skrl_marl"]
        if skrl_methods:
            import importlib.util

            if importlib.util.find_spec("skrl") is None:
                raise ConfigError("methods", f"{', '.join(skrl_methods)} need skrl, which is not installed; expected "
                                  "the [skrl] extra (pip install -e '.[skrl]') or other methods")
        self.methods = tuple(self.methods)
        self.transfer_pairs: tuple[tuple[str, str], ...] = transfer_pairs(self.transfer, self.task_names)
        self.jobs = check_int(self.jobs, "jobs", 1)
        self.total_timesteps = check_int(self.total_timesteps, "total_timesteps", 1)
        self.num_envs = check_int(self.num_envs, "num_envs", 1)
        self.n_steps = check_int(self.n_steps, "n_steps", 2)
        self.gamma = check_float(self.gamma, "gamma", 0.0, 1.0, min_open=True, what="a discount factor in (0, 1]")
        self.learning_rate = check_float(self.learning_rate, "learning_rate", 0.0, min_open=True,
                                         what="a step size > 0")
        self.tune_episodes = check_int(self.tune_episodes, "tune_episodes", 1)
        self.eval_episodes = check_int(self.eval_episodes, "eval_episodes", 1)

    def numbers(self) -> dict[str, Any]:
        """The fields of :data:`NUMBER_FIELDS` (JSON types)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items() if k in NUMBER_FIELDS}


# ---------------------------------------------------------------------- what is measured
def error_metric(task: str) -> str:
    """The error of ``task``'s fronts: ``sq_integral_late`` (:math:`\\int_{T/2}^T|y|^2dt`, the steady-state cost)
    on tasks with persistent excitation, else ``sq_integral`` (:math:`\\int_0^T|y|^2dt`: the error vanishes and
    the transient is all there is)."""
    from train.references import front_error

    return front_error(task)


def reference_args(args: Args) -> Any:
    """The :class:`train.references.Args` of the analytic references of ``args`` (same tasks, lambdas and
    episode budgets; the other grids at their defaults, or their ``--quick`` values)."""
    from train import references

    tasks = list(args.task_names) + [d for _, d in args.transfer_pairs if d not in args.task_names]
    kw: dict[str, Any] = dict(tasks=",".join(dict.fromkeys(tasks)), out=str(Path(args.out) / "references"),
                              lambdas=args.lambdas, tune_episodes=args.tune_episodes,
                              eval_episodes=args.eval_episodes, progress=args.progress)
    if args.quick:
        kw.update({k: v for k, v in references.QUICK.items() if k not in ("tasks", "tune_episodes", "eval_episodes")})
    return references.Args(**kw)


def transfer_pairs(text: Any, tasks: Sequence[str]) -> tuple[tuple[str, str], ...]:
    """``--transfer``'s ``train:test`` pairs: the train task among ``tasks`` (its runs are trained), both of one
    family, the first in the family's train split and the second in its test split.

    Raises
    ------
    ConfigError
        Naming ``transfer``, with what was expected.
    """
    from petic_env.tasks import FAMILIES, TASKS, check_task

    if not isinstance(text, str):
        raise ConfigError("transfer", f"expected comma-separated train:test task pairs, got {text!r}")
    pairs = []
    for item in (t.strip() for t in text.split(",") if t.strip()):
        parts = item.split(":")
        if len(parts) != 2 or not all(parts):
            raise ConfigError("transfer", f"expected train:test task pairs, got {item!r}")
        src, dst = parts
        for name in (src, dst):
            check_task(name, "transfer")
        if src not in tasks:
            raise ConfigError("transfer", f"the train task {src!r} of {item!r} is not in --tasks ({', '.join(tasks)})")
        fam = FAMILIES[TASKS[src].family]
        if TASKS[dst].family != fam.name or src not in fam.train or dst not in fam.test:
            raise ConfigError("transfer", f"{item!r}: expected a train task and a test task of one family (family "
                                          f"{fam.name!r}: train {', '.join(fam.train)}, test {', '.join(fam.test)})")
        pairs.append((src, dst))
    if len(set(pairs)) != len(pairs):
        raise ConfigError("transfer", f"a pair named twice in {text!r}")
    return tuple(pairs)


def run_name(method: str, task: str, lam: float, seed: int) -> str:
    """The run folder of one training run (seed in the name)."""
    return f"{method}_{task}_lam{lam:g}_s{seed}"


def method_label(method: str, trained_on: str = "") -> str:
    """The table's label of a learned method (and of its runs evaluated on another task)."""
    return method + (f" (trained on {trained_on})" if trained_on else "")


def learned_env_kwargs(task: str, lam: float) -> dict[str, Any]:
    """The env of a learned run of weight ``lam``: the task, tracking weight 1, communication weight
    :math:`\\lambda/N` per message of an agent (module docstring)."""
    from petic_env.tasks import task_scenario

    N = len(task_scenario(task).followers)
    return {"task": task, "tracking_weight": 1.0, "communication_weight": lam / N}


def training_job(args: Args, method: str, task: str, lam: float, seed: int) -> tuple[str, Any]:
    """``(script, arguments)`` of one training run of ``method`` (same env steps for every method: the shared
    policy's budget counts agent-steps, so it gets ``N x --total-timesteps``; skrl's IPPO / MAPPO step one env,
    ``--total-timesteps`` env steps in rollouts of ``--n-steps``)."""
    from petic_env.tasks import TASKS, task_scenario
    from train import ppo, ppo_shared, skrl_marl

    script, algo, mode = METHODS[method]
    kw = learned_env_kwargs(task, lam)
    common = dict(task=task, tracking_weight=1.0, communication_weight=kw["communication_weight"],
                  gamma=args.gamma, learning_rate=args.learning_rate, seed=seed, run_dir=str(Path(args.out) / "runs"),
                  run_name=run_name(method, task, lam, seed), resume=True, progress=False)
    # a checkpoint segment restarts the envs (SB3's learn()): each segment must hold a whole episode per env, or
    # no training episode ever finishes (no learning curve, and a return that never sees the episode's end)
    episode = TASKS[task].episode_steps
    if script == "ppo":
        # SAC: PPO's network size (64, 64) and one gradient step per env transition (update-to-data ratio 1)
        sac = {"net_arch": (64, 64), "gradient_steps": -1} if algo == "sac" else {}
        return script, ppo.Args(view=mode, algo=algo, action_rescale=True, total_timesteps=args.total_timesteps,
                                num_envs=args.num_envs, n_steps=args.n_steps, **sac,
                                checkpoint_freq=max(args.total_timesteps // 5, args.num_envs * episode), **common)
    if script == "skrl_marl":
        return script, skrl_marl.Args(algorithm=algo, action_mode=mode, team_reward=True,
                                      total_timesteps=args.total_timesteps, rollouts=args.n_steps,
                                      mini_batches=min(4, args.n_steps),
                                      checkpoint_freq=max(args.total_timesteps // 5, episode), **common)
    N = len(task_scenario(task).followers)
    steps = args.total_timesteps * N
    envs = max(1, args.num_envs // 4)
    return script, ppo_shared.Args(action_mode=mode, team_reward=True, action_rescale=True, total_timesteps=steps,
                                   num_envs=envs, n_steps=args.n_steps,
                                   checkpoint_freq=max(steps // 5, envs * N * episode), **common)


def _train_job(job: tuple[str, Any]) -> str:
    from train import ppo, ppo_shared, skrl_marl

    script, a = job
    return str({"ppo": ppo, "ppo_shared": ppo_shared, "skrl_marl": skrl_marl}[script].train(a))


def train_all(args: Args, jobs: Sequence[tuple[str, Any]]) -> None:
    """Train (or resume) ``jobs``: one after another in this process (torch on one thread), or ``--jobs`` at
    once in processes of one thread each (:func:`train.compare._worker_init`)."""
    from tqdm.auto import tqdm

    from train.compare import _worker_init

    if not jobs:
        return
    bar = tqdm(total=len(jobs), desc="train", unit="run", disable=not args.progress, file=sys.stderr)
    if args.jobs > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=args.jobs, mp_context=mp.get_context("spawn"),
                                 initializer=_worker_init, initargs=(1,)) as pool:
            for _ in pool.map(_train_job, jobs):
                bar.update(1)
    else:
        _worker_init(1)  # run() restores the threads at its end
        for job in jobs:
            _train_job(job)
            bar.update(1)
    bar.close()


def evaluate_run(args: Args, method: str, task: str, lam: float, seed: int, run_dir: Path,
                 test_seeds: Sequence[int], trained_on: str = "") -> dict[str, Any]:
    """One trained run, deterministic, on ``task``'s test episodes (``trained_on``: the task it was trained on,
    when another): a row of ``learned.jsonl``. A shared policy acts for however many followers the task has; a
    centralised one and skrl's per-follower policies only for the followers they were trained with."""
    from train.common import load_policy
    from train.references import row_metrics, run_episodes

    mode = METHODS[method][2]
    pol = load_policy(run_dir, deterministic=True)
    kw = learned_env_kwargs(task, lam)
    if trained_on:
        from petic_env.envs.core import PeticCore
        from petic_env.envs.gym_view import view_config

        probe = PeticCore(view_config(mode, kw), 1)
        if pol.kind == "shared" and pol.obs_dim == probe.obs_dim:
            pol.num_agents = probe.N
        elif (pol.num_agents, pol.obs_dim) != (probe.N, probe.obs_dim):
            raise ConfigError("transfer", f"{run_dir.name} acts on {pol.num_agents} followers x {pol.obs_dim} "
                                          f"observations; {task} has {probe.N} x {probe.obs_dim}")
    m = run_episodes(pol, mode, kw, test_seeds)
    per = {"messages_per_follower_per_s": (np.asarray(m["messages"], float) / m["num_agents"] / m["horizon"]),
           "sq_integral": np.asarray(m["sq_integral"], float),
           "sq_integral_late": np.asarray(m["sq_integral_late"], float)}
    key = run_dir.name + (f"@{task}" if trained_on else "")
    return {"task": task, "method": method_label(method, trained_on), "lambda": lam, "seed": seed, "run": key,
            "seeds": [test_seeds[0], test_seeds[-1]], **row_metrics(m, args.lambdas),
            "per_episode": {k: v.tolist() for k, v in per.items()}}


def _read_jsonl(path: Path) -> dict[str, dict[str, Any]]:
    rows: dict[str, dict[str, Any]] = {}
    if not path.exists():
        return rows
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            print(f"warning: {path}: a damaged line was skipped (its run is evaluated again)", file=sys.stderr)
            continue
        rows[row["run"]] = row
    return rows


def _write_jsonl(path: Path, rows: Mapping[str, Mapping[str, Any]]) -> None:
    from train.references import _json_default

    atomic_write_text(path, "".join(json.dumps(r, default=_json_default) + "\n" for r in rows.values()))


def check_same_numbers(out: Path, args: Args) -> None:
    """A rerun into ``out`` must have the same numbers (``suite_args.json``), else a
    :class:`~petic_env.errors.ConfigError` names the fields that differ."""
    path = out / "suite_args.json"
    now = args.numbers()
    if path.exists():
        before = json.loads(path.read_text())
        diff = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k))
        if diff:
            raise ConfigError("out", f"{out} holds a run with other numbers ({', '.join(diff)}); expected the same "
                                     f"values or another --out")
    else:
        atomic_write_text(path, json.dumps(now, indent=1))


# ---------------------------------------------------------------------- statistics
def reference_points(task: str, ref_rows: Mapping[Any, Mapping[str, Any]]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The analytic points of ``task`` by policy family: ``{policy: (messages per follower per s, error)}`` of
    its evaluated rows in :data:`FRONT_POLICIES` (means over the test episodes; the error is
    :func:`error_metric`); a row that sent nothing or has a non-finite mean is left out."""
    err = error_metric(task)
    pts: dict[str, tuple[list[float], list[float]]] = {}
    for row in ref_rows.values():
        if row.get("kind") != "eval" or row.get("task") != task or row.get("policy") not in FRONT_POLICIES:
            continue
        m, e = row["messages_per_follower_per_s"]["mean"], row[err]["mean"]
        if not (math.isfinite(m) and math.isfinite(e) and m > 0 and e > 0):
            continue
        pts.setdefault(row["policy"], ([], []))
        pts[row["policy"]][0].append(m)
        pts[row["policy"]][1].append(e)
    return {k: (np.asarray(v[0]), np.asarray(v[1])) for k, v in pts.items()}


def evaluated_tasks(args: Args) -> list[str]:
    """The tasks of the tables: ``--tasks``, then the test tasks of ``--transfer`` (in order, once each)."""
    return list(dict.fromkeys([*args.task_names, *(d for _, d in args.transfer_pairs)]))


def method_labels(learned: Mapping[str, Mapping[str, Any]], task: str) -> list[str]:
    """The learned methods evaluated on ``task``, in the order first seen."""
    return list(dict.fromkeys(r["method"] for r in learned.values() if r["task"] == task))


def summary_rows(args: Args, ref_rows: Mapping[Any, Mapping[str, Any]],
                 learned: Mapping[str, Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per (task, learned method, lambda): messages saved at matched error (mean over runs, 95 %
    bootstrap interval over runs, runs outside the front's range), the steady-state (or whole) error, messages,
    converged and diverged episodes; and per (task, method) a row ``kind == "area"``: the area between the
    method's front (its per-lambda means) and the reference front."""
    from train import fronts

    out: list[dict[str, Any]] = []
    for task in evaluated_tasks(args):
        err = error_metric(task)
        pts = reference_points(task, ref_rows)
        if not pts:
            continue
        front = fronts.reference_front(pts)
        for label in method_labels(learned, task):
            means_m, means_e = [], []
            for lam in args.lambdas:
                runs = [r for r in learned.values() if r["task"] == task and r["method"] == label
                        and r["lambda"] == lam]
                if not runs:
                    continue
                m = np.array([r["messages_per_follower_per_s"]["mean"] for r in runs])
                e = np.array([r[err]["mean"] for r in runs])
                ok = np.isfinite(m) & np.isfinite(e)  # a run whose every test episode diverged has no mean error
                if ok.any():
                    sv = fronts.messages_saved_at_matched_error(m[ok], e[ok], front, rng=fronts.BOOTSTRAP_SEED)
                    saved, low, high, outside = sv.mean, sv.low, sv.high, sv.n_outside
                else:
                    saved = low = high = math.nan
                    outside = 0
                if ok.any() and np.mean(m[ok]) > 0 and np.mean(e[ok]) > 0:
                    means_m.append(float(np.mean(m[ok])))
                    means_e.append(float(np.mean(e[ok])))
                out.append({"kind": "saving", "task": task, "method": label, "lambda": lam, "runs": len(runs),
                            "saved": saved, "saved_low": low, "saved_high": high, "outside": outside,
                            "per_run": [float(v) for v in sv.per_run] if ok.any() else [],
                            "no_error": int((~ok).sum()), "error_metric": err,
                            "error": float(np.mean(e[ok])) if ok.any() else math.nan,
                            "messages": float(np.mean(m[ok])) if ok.any() else math.nan,
                            "converged": int(sum(r["converged"] for r in runs)),
                            "diverged": int(sum(r["diverged"] for r in runs)),
                            "episodes": int(sum(r["episodes"] for r in runs))})
            if means_m:
                area = fronts.area_between_fronts(fronts.pareto_front(np.asarray(means_m), np.asarray(means_e)),
                                                  front)
                out.append({"kind": "area", "task": task, "method": label, "area": area.value,
                            "area_reason": area.reason, "area_range": [area.error_low, area.error_high]})
    return out


def _fmt(v: float | None, digits: int = 3) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.{digits}g}"


def write_summary(path: Path, args: Args, rows: Sequence[Mapping[str, Any]]) -> None:
    """``summary.md``: the table task x method x lambda (module docstring), then per task and method the area
    between the fronts (:func:`summary_lines`)."""
    atomic_write_text(path, "\n".join(summary_lines(rows)) + "\n")


def summary_lines(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """The lines of ``summary.md`` for the rows of :func:`summary_rows`."""
    lines = ["| task | method | lambda | runs | messages saved at matched error [95 % CI over runs] | runs outside "
             "the front's range | error (metric) | messages / follower / s | converged / diverged episodes |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["kind"] != "saving":
            continue
        ci = f"{_fmt(100 * r['saved'])} % [{_fmt(100 * r['saved_low'])}, {_fmt(100 * r['saved_high'])}]"
        lines.append(f"| {r['task']} | {r['method']} | {r['lambda']:g} | {r['runs']} | {ci} | {r['outside']} | "
                     f"{_fmt(r['error'])} ({r['error_metric']}) | {_fmt(r['messages'])} | "
                     f"{r['converged']} / {r['diverged']} of {r['episodes']} |")
    lines += ["", "Area between each method's front (its per-lambda means) and the reference front: the mean log10 "
              "ratio of messages at matched error over their common error range (< 0: the learned front sends "
              "fewer):", ""]
    for r in rows:
        if r["kind"] == "area":
            why = f" ({r['area_reason']})" if r["area_reason"] else ""
            lines.append(f"- {r['task']}, {r['method']}: {_fmt(r['area'])}{why}")
    return lines


def write_csv(path: Path, ref_rows: Mapping[Any, Mapping[str, Any]], learned: Mapping[str, Mapping[str, Any]],
              args: Args) -> None:
    """``suite.csv``: every evaluated point (analytic rows and learned runs) with its messages and errors."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["task", "method", "setting", "train_seed", "messages_per_follower_per_s", "sq_integral",
                "sq_integral_late", "converged", "diverged", "episodes"])
    tasks = evaluated_tasks(args)
    for row in ref_rows.values():
        if row.get("kind") == "eval" and row.get("task") in tasks:
            w.writerow([row["task"], row["policy"], row["setting"], "", row["messages_per_follower_per_s"]["mean"],
                        row["sq_integral"]["mean"], row["sq_integral_late"]["mean"], row["converged"],
                        row["diverged"], row["episodes"]])
    for r in learned.values():
        w.writerow([r["task"], r["method"], f"lambda={r['lambda']:g}", r["seed"],
                    r["messages_per_follower_per_s"]["mean"], r["sq_integral"]["mean"], r["sq_integral_late"]["mean"],
                    r["converged"], r["diverged"], r["episodes"]])
    atomic_write_text(path, buf.getvalue())


def plot_fronts(folder: Path, args: Args, ref_rows: Mapping[Any, Mapping[str, Any]],
                learned: Mapping[str, Mapping[str, Any]]) -> list[Path]:
    """``figures/front_<task>.png``: messages against error, log-log: the analytic points, the reference front,
    each learned run (a marker per method, a colour per lambda); the axes span the reference front and the learned
    runs, clipped at a decade beyond the front (the region that matters: no control and firing at every instant
    would stretch them over many decades)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from train import fronts

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    markers = "xP*^v<>"
    for task in evaluated_tasks(args):
        err = error_metric(task)
        pts = reference_points(task, ref_rows)
        if not pts:
            continue
        fig, ax = plt.subplots(figsize=(6, 4.2))
        xs: list[float] = []
        ys: list[float] = []
        for k, (name, (m, e)) in enumerate(pts.items()):  # past 10 references the colours repeat: a new marker
            ax.plot(e, m, "os^"[(k // 10) % 3], color=f"C{k % 10}", label=name, alpha=0.7, ms=5)
            xs += list(e)
            ys += list(m)
        front = fronts.reference_front(pts)
        fe, fm = np.asarray(front.error), np.asarray(front.messages)
        ax.plot(fe, fm, "k-", lw=1, label="reference front")
        for j, label in enumerate(method_labels(learned, task)):
            for k, lam in enumerate(args.lambdas):
                runs = [r for r in learned.values() if r["task"] == task and r["method"] == label
                        and r["lambda"] == lam]
                e = [r[err]["mean"] for r in runs]
                m = [r["messages_per_follower_per_s"]["mean"] for r in runs]
                good = [(a, b) for a, b in zip(e, m, strict=True) if math.isfinite(a) and math.isfinite(b)
                        and a > 0 and b > 0]
                if not good:
                    continue
                ax.plot([g[0] for g in good], [g[1] for g in good], markers[j % len(markers)], ms=7,
                        color=f"C{(k + 5) % 10}", label=f"{label}, lambda={lam:g}")
                xs += [g[0] for g in good]
                ys += [g[1] for g in good]
        ax.set_xscale("log")
        ax.set_yscale("log")
        lo_e, hi_e = max(min(xs), fe.min() / 10), min(max(xs), fe.max() * 10)
        lo_m, hi_m = max(min(ys), fm.min() / 10), min(max(ys), fm.max() * 10)
        ax.set_xlim(lo_e / 1.5, hi_e * 1.5)
        ax.set_ylim(lo_m / 1.5, hi_m * 1.5)
        ax.set_xlabel({"sq_integral_late": "steady-state cost (integral of |y|^2 over [T/2, T])",
                       "sq_integral": "integral of |y|^2 over [0, T]"}[err])
        ax.set_ylabel("messages / follower / s")
        ax.set_title(f"{task}: held-out episodes")
        ax.legend(fontsize=6, ncol=2)
        fig.tight_layout()
        p = folder / f"front_{task}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


def plot_learning_curves(folder: Path, args: Args, root: Path) -> tuple[list[Path], int, int]:
    """``figures/learning_<task>.png``: each run's episode returns against timesteps (``learning_curve.csv`` of
    :mod:`train.common`: one point per finished training episode), a panel per method, a colour per lambda;
    returns the figures, the runs with at least one finished episode and all runs. A task whose runs finished
    no episode still gets its figure, saying so (a budget below one episode per env is visible, not silent)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from train.common import read_learning_curve

    folder.mkdir(parents=True, exist_ok=True)
    paths, with_points, total = [], 0, 0
    for task in args.task_names:
        fig, axes = plt.subplots(1, len(args.methods), figsize=(4.5 * len(args.methods), 3.4), squeeze=False)
        for ax, mth in zip(axes[0], args.methods, strict=True):
            empty = 0
            for k, lam in enumerate(args.lambdas):
                for j, seed in enumerate(args.seeds):
                    total += 1
                    c = read_learning_curve(root / run_name(mth, task, lam, seed))
                    if len(c) == 0:
                        empty += 1
                        continue
                    with_points += 1
                    ax.plot(c[:, 0], c[:, 1], "-o", ms=2, lw=0.8, color=f"C{k}", alpha=0.7,
                            label=f"lambda={lam:g}" if j == 0 else None)
            ax.set_xlabel("timesteps")
            ax.set_ylabel("training episode return")
            note = f" ({empty} runs finished no episode)" if empty else ""
            ax.set_title(f"{task}: {mth}{note}", fontsize=8)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
        fig.tight_layout()
        p = folder / f"learning_{task}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)
    return paths, with_points, total


# ---------------------------------------------------------------------- the run
def run(args: Args) -> Path:
    """Run the protocol of ``args`` into ``args.out`` (module docstring); the output folder. Training and
    evaluation in this process use one torch (and numba) thread: a policy's forward pass over a few episodes'
    rows gains nothing from two, and on 2 cores two threads per job oversubscribe them (the threads are restored
    at the end)."""
    import torch

    threads = torch.get_num_threads()
    try:
        return _run(args)
    finally:
        torch.set_num_threads(threads)
        try:
            import numba

            numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        except (ImportError, ValueError):
            pass


def _run(args: Args) -> Path:
    from tqdm.auto import tqdm

    from train import references

    started = time.perf_counter()
    out = prepare_output_dir(args.out, "--out")
    lock_output_dir(out, "--out")
    check_same_numbers(out, args)
    # 1. the analytic references (resumable on their own)
    ref_args = reference_args(args)
    references.run(ref_args)
    ref_rows = references.read_rows(Path(ref_args.out) / "references.jsonl")
    from train.compare import _worker_init

    _worker_init(1)
    evaluated = list(args.task_names) + [d for _, d in args.transfer_pairs]
    test = {t: references.split_seeds(t, "test", args.eval_episodes) for t in evaluated}
    # 2. the learned runs (checkpointed; finished ones are skipped)
    runs = [(mth, t, lam, s) for mth in args.methods for t in args.task_names for lam in args.lambdas
            for s in args.seeds]
    root = out / "runs"
    from train.common import run_finished

    train_all(args, [training_job(args, *r) for r in runs if not run_finished(root / run_name(*r))])
    # 3. evaluated one by one on the held-out episodes (written as they go)
    jsonl = out / "learned.jsonl"
    learned = _read_jsonl(jsonl)
    evals = [(r, r[1], "") for r in runs] + [(r, dst, src) for r in runs for src, dst in args.transfer_pairs
                                               if r[1] == src]
    bar = tqdm(total=len(evals), desc="evaluate", unit="run", disable=not args.progress, file=sys.stderr)
    keep = set()
    for (mth, t, lam, s), task, src in evals:
        key = run_name(mth, t, lam, s) + (f"@{task}" if src else "")
        keep.add(key)
        if key not in learned:
            learned[key] = evaluate_run(args, mth, task, lam, s, root / run_name(mth, t, lam, s), test[task], src)
            _write_jsonl(jsonl, learned)
        bar.update(1)
    bar.close()
    learned = {k: v for k, v in learned.items() if k in keep}
    # 4. statistics, table, figures
    rows = summary_rows(args, ref_rows, learned)
    write_csv(out / "suite.csv", ref_rows, learned, args)
    write_summary(out / "summary.md", args, rows)
    figs = plot_fronts(out / "figures", args, ref_rows, learned)
    curves, with_points, total = plot_learning_curves(out / "figures", args, root)
    figs += curves
    with open(out / "summary.md", "a", encoding="utf-8") as fh:  # summary.md was just written whole
        fh.write(f"\nLearning curves (figures/learning_<task>.png): {with_points} of {total} runs finished at least "
                 "one training episode.\n")
    seconds = record_timing(out, started, args.jobs)
    print(f"wrote {out / 'summary.md'}, {out / 'suite.csv'} and {len(figs)} figures in {out / 'figures'} "
          f"({seconds:.0f} s)", flush=True)
    if args.docs:
        from train.results_page import write_results_page

        print(f"wrote {write_results_page([out], Path(args.docs))}", flush=True)
    return out


def record_timing(out: Path, started: float, jobs: int) -> float:
    """Add this invocation's wall time to ``OUT/timing.json`` (``invocations``: one entry per run of the command
    that reached its end; ``total_seconds``: their sum, what a resumed protocol cost in all); this one's seconds."""
    import os

    from train.report import _machine

    path = out / "timing.json"
    try:
        data = json.loads(path.read_text()) if path.exists() else {}
    except json.JSONDecodeError:
        data = {}
    seconds = time.perf_counter() - started
    inv = list(data.get("invocations", []))
    inv.append({"seconds": seconds, "ended": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "load_average": list(os.getloadavg()), "machine": _machine(), "jobs": jobs})
    atomic_write_text(path, json.dumps({"invocations": inv, "total_seconds": sum(i["seconds"] for i in inv)},
                                       indent=1))
    return seconds


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m train.suite`` / ``petic compare --suite``: the exit code (2: a usage error, 130: interrupted;
    run the same command again to resume)."""
    def go() -> int:
        run(parse(Args, argv))
        return 0

    return run_command(go, "petic compare --suite")


if __name__ == "__main__":
    raise SystemExit(main())
