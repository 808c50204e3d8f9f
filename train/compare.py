"""Learned against analytic triggers on the same held-out episodes (``petic compare``).

1. trains PPO on the centralised views in ``--learn-views`` (and shared-policy PPO
   with ``--shared``) for every seed in ``--seeds``;
2. evaluates every policy on the same held-out episode seeds
   (``--eval-seed`` ... ``--eval-seed + --eval-episodes - 1``): the learned ones,
   the analytic PETM with the reference (certified when the scenario has it)
   and the printed parameters over a sweep of :math:`\\psi_2`, fixed-period
   impulses over a sweep of periods, and no control;
3. writes, as it goes, ``episodes.csv`` (one row per policy and episode),
   ``summary.md`` (per policy: mean and 95 % confidence interval of every
   metric of :mod:`train.evaluation`) and ``pareto.png`` (updates against
   :math:`\\mathbb{E}|y(T)|^2`, every policy on it).

An interrupted comparison (Ctrl-C, ``kill -9``, a crash) resumes where it
stopped when the same command is run again: finished training runs
(``runs/<name>/model.zip``) and policies already in ``episodes.csv`` are not
redone; unfinished training continues from its last checkpoint, and gives the
same model as an uninterrupted run (:mod:`train.common`). Every output file is
written atomically (``episodes.csv`` is rewritten whole after each policy), so
a kill leaves whole files only; a damaged ``episodes.csv`` (edited, truncated,
empty) is moved aside to ``episodes.csv.damaged`` with a message, and its whole,
valid policy blocks are kept. The final table is the same as an
uninterrupted run's (``tests/test_kill_resume.py``).

    petic compare --quick --out results/compare_quick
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
    atomic_savefig,
    atomic_write_text,
    prepare_output_dir,
    remove_stale_temporaries,
    run_command,
)
from train.args import check_episode, check_horizon, check_weights, parse
from train.evaluation import METRICS, evaluate_policy, summarize

LEARN_VIEWS = ("agent_trigger", "threshold", "trigger", "gain", "none")


@dataclass
class Args:
    """Compare learned with analytic triggers on held-out episodes."""

    scenario: str = field(default="uav_ugv", metadata={"help": "built-in scenario or a scenario file"})
    controller: str = field(default="", metadata={"help": "reference preset of the envs (default: certified, else first)"})
    printed_preset: str = field(default="petic", metadata={"help": "preset evaluated as 'PETM printed' ('' to skip)"})
    learn_views: tuple[str, ...] = field(default=("agent_trigger", "threshold"),
                                         metadata={"help": "centralised views trained with PPO"})
    extra_runs: tuple[str, ...] = field(default=(), metadata={"help": "more trained run folders to evaluate "
                                                               "(SB3 or RLlib, e.g. from train/rllib_ppo.py)"})
    shared: bool = field(default=True, metadata={"help": "also train shared-policy PPO on the per-agent trigger env"})
    seeds: tuple[int, ...] = field(default=(1, 2, 3), metadata={"help": "training seeds"})
    total_timesteps: int = field(default=200_000, metadata={"help": "training budget per run"})
    num_envs: int = field(default=16, metadata={"help": "parallel envs in training"})
    eval_episodes: int = field(default=100, metadata={"help": "held-out episodes per policy"})
    eval_seed: int = field(default=10_000, metadata={"help": "first held-out episode seed"})
    psi2_sweep: tuple[float, ...] = field(default=(1.0, 1.001, 1.01, 1.1, 1.3, 1.6, 2.0, 3.0, 5.0, 10.0),
                                          metadata={"help": "psi_2 values of the analytic PETM"})
    period_sweep: tuple[int, ...] = field(default=(1, 2, 4, 8, 16),
                                          metadata={"help": "fixed-period impulses every k sampling instants"})
    horizon: float = field(default=0.0, metadata={"help": "episode length in seconds (0: the scenario's)"})
    communication_weight: float = field(default=0.01, metadata={"help": "w_c of the reward"})
    tracking_weight: float = field(default=1.0, metadata={"help": "w_y of the reward"})
    out: str = field(default="results/compare", metadata={"help": "output folder (resumed if it exists)"})
    deterministic: bool = field(default=False, metadata={"help": "act with the learned policies' modes instead of "
                                                         "sampling them (seeded) as in training"})
    ray: str = field(default="", metadata={"help": "fan training runs and evaluations out as Ray tasks: "
                                           "'local' (a local Ray; also a bare --ray) or a cluster ADDRESS"})
    quick: bool = field(default=False, metadata={"help": "small budgets: finishes in minutes on 2 cores"})
    progress: bool = field(default=True, metadata={"help": "progress bars"})

    def __post_init__(self) -> None:
        for v in self.learn_views:
            if v not in LEARN_VIEWS:
                raise ConfigError("learn_views", f"expected views among {', '.join(LEARN_VIEWS)}; got {v!r}")
        if not self.seeds:
            raise ConfigError("seeds", "expected at least one training seed")
        for s_ in self.seeds:
            check_seed(s_, "seeds", MAX_LEGACY_SEED)
        check_int(self.total_timesteps, "total_timesteps", 1)
        check_int(self.num_envs, "num_envs", 1)
        check_int(self.eval_episodes, "eval_episodes", 1)
        check_seed(self.eval_seed, "eval_seed")
        for psi in self.psi2_sweep:
            check_float(psi, "psi2_sweep", 1.0, what="a threshold psi_2 >= 1")
        for k in self.period_sweep:
            check_int(k, "period_sweep", 1)
        check_horizon(self.horizon)
        check_weights(self, "communication_weight", "tracking_weight")
        if not self.out:
            raise ConfigError("out", "expected an output folder, got an empty string")


def quick_args(args: Args) -> Args:
    """The ``--quick`` budget (README main job material: a readable table and figure in minutes)."""
    return replace(args, learn_views=("agent_trigger",), shared=False, seeds=args.seeds[:2],
                   total_timesteps=min(args.total_timesteps, 50_000), num_envs=8,
                   eval_episodes=min(args.eval_episodes, 48), psi2_sweep=(1.0, 1.1, 1.6, 3.0, 10.0),
                   period_sweep=(1, 4, 16))


def env_kwargs(args: Args, controller: str | None = None) -> dict[str, Any]:
    kw: dict[str, Any] = {"scenario": args.scenario, "communication_weight": args.communication_weight,
                          "tracking_weight": args.tracking_weight}
    ctrl = controller if controller is not None else args.controller
    if ctrl:
        kw["controller"] = ctrl
    if args.horizon > 0:
        kw["horizon"] = args.horizon
    return kw


# ---------------------------------------------------------------------- training
def _train_job(job: tuple[str, Any]) -> str:
    """One training run (a Ray task or a local call): ``(script, Args)`` -> run folder."""
    from train import ppo, ppo_shared

    script, a = job
    return str((ppo if script == "ppo" else ppo_shared).train(a))


def train_all(args: Args, out: Path) -> list[tuple[str, str, int, Path]]:
    """Train (or resume) every learned run; returns ``(family, view, seed, run_dir)``.

    Finished runs (``model.zip`` present) are skipped; with ``--ray`` the others
    run as Ray tasks (the workers must see ``--out``: one machine or a shared disk).
    """
    from train import ppo, ppo_shared

    runs, jobs = [], []
    views = [v for v in args.learn_views if v != "none"]
    for view in views:
        for seed in args.seeds:
            name = f"ppo_{view}_s{seed}"
            a = ppo.Args(view=view, scenario=args.scenario, controller=args.controller, horizon=args.horizon,
                         communication_weight=args.communication_weight, tracking_weight=args.tracking_weight,
                         total_timesteps=args.total_timesteps, num_envs=args.num_envs, seed=seed,
                         run_dir=str(out / "runs"), run_name=name, resume=True, progress=args.progress and not args.ray,
                         checkpoint_freq=max(args.total_timesteps // 5, 1))
            if not (out / "runs" / name / "model.zip").exists():
                jobs.append(("ppo", a))
            runs.append((f"PPO {view}", view, seed, out / "runs" / name))
    if args.shared:
        for seed in args.seeds:
            name = f"ppo_shared_trigger_s{seed}"
            a = ppo_shared.Args(action_mode="trigger", scenario=args.scenario, controller=args.controller,
                                horizon=args.horizon, communication_weight=args.communication_weight,
                                tracking_weight=args.tracking_weight, total_timesteps=args.total_timesteps,
                                num_envs=max(1, args.num_envs // 4), seed=seed, run_dir=str(out / "runs"),
                                run_name=name, resume=True, progress=args.progress and not args.ray,
                                checkpoint_freq=max(args.total_timesteps // 5, 1))
            if not (out / "runs" / name / "model.zip").exists():
                jobs.append(("ppo_shared", a))
            runs.append(("PPO shared", "agent_trigger", seed, out / "runs" / name))
    if jobs and args.ray:
        from petic_env.distributed import map_tasks

        map_tasks(_train_job, jobs, ray_address=None if args.ray == "local" else args.ray,
                  key=lambda job: f"train_{job[1].run_name}")
    else:
        for job in jobs:
            _train_job(job)
    return runs


# ---------------------------------------------------------------------- policies
@dataclass(frozen=True)
class LearnedRun:
    """A trained policy by its run folder, loaded where it is evaluated (picklable for Ray)."""

    run_dir: str
    deterministic: bool = False


def _eval_job(item: tuple[str, str, str, dict, Any, tuple[int, ...]]) -> dict[str, np.ndarray]:
    """Evaluate one policy on the held-out seeds (a Ray task or a local call)."""
    from train.common import load_policy

    _, _, view, kw, pol, seeds = item
    if isinstance(pol, LearnedRun):
        pol = load_policy(pol.run_dir, deterministic=pol.deterministic)
        if hasattr(pol, "seed"):
            pol.seed(seeds[0])  # stochastic policies sample reproducibly
    return evaluate_policy(pol, view, kw, list(seeds))

def policies(args: Args, runs: list[tuple[str, str, int, Path]]) -> Iterator[tuple[str, str, str, dict, Any]]:
    """Yield ``(name, family, view, env_kwargs, policy)`` for every policy of the comparison."""
    from agents import make_reference_policy
    from petic_env.envs import PeticGymEnv

    tag = " (mode)" if args.deterministic else ""
    for family, view, _seed, run_dir in runs:
        yield f"{run_dir.name}{tag}", family, view, env_kwargs(args), LearnedRun(str(run_dir), args.deterministic)
    from train.common import run_info, run_view

    for extra in args.extra_runs:
        kind = run_info(extra).get("kind", "?")
        family = "RLlib PPO" if kind == "rllib" else f"extra ({kind})"
        yield f"{Path(extra).name}{tag}", family, run_view(extra), env_kwargs(args), LearnedRun(extra, args.deterministic)
    ref_env = PeticGymEnv("agent_trigger", **env_kwargs(args))
    ref_name = ref_env.config.resolved.name
    presets = [(f"PETM {ref_name}", None)]
    if args.printed_preset and args.printed_preset != ref_name:
        presets.append((f"PETM {args.printed_preset} (printed)", args.printed_preset))
    for family, preset in presets:
        kw = env_kwargs(args, preset)
        env = PeticGymEnv("agent_trigger", **kw)
        for psi2 in args.psi2_sweep:
            pol = make_reference_policy("petm", env)
            pol.psi2 = float(psi2)
            yield f"{family} psi2={psi2:g}", family, "agent_trigger", kw, pol
    for period in args.period_sweep:
        yield f"fixed every {period}", "fixed period", "agent_trigger", env_kwargs(args), \
            make_reference_policy("fixed", ref_env, period=period)
    yield "no control", "no control", "agent_trigger", env_kwargs(args), make_reference_policy("never", ref_env)


# ---------------------------------------------------------------------- results
FIELDS = ["policy", "family", "view", "episode_seed", *METRICS]


def _check_row(row: list[str]) -> str | None:
    """Why a data row of ``episodes.csv`` is invalid (``None`` if it is valid)."""
    if len(row) != len(FIELDS):
        return f"{len(row)} fields instead of {len(FIELDS)}"
    if not row[0]:
        return "no policy name"
    try:
        int(row[3])
        for v in row[4:]:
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
        got = sorted(int(r[3]) for r in block)
        if name in bad or len({(r[1], r[2]) for r in block}) != 1:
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


def metric_rows(name: str, family: str, view: str, seeds: Sequence[int],
                metrics: dict[str, np.ndarray]) -> list[list[str]]:
    """The rows of one policy (``repr`` of each float, so reading them back is exact)."""
    return [[name, family, view, str(s), *(repr(float(metrics[m][e])) for m in METRICS)]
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


def append_rows(csv_path: Path, name: str, family: str, view: str, seeds: Sequence[int],
                metrics: dict[str, np.ndarray]) -> None:
    """Add (or replace) one policy's rows; the file is rewritten atomically."""
    blocks, _ = read_episodes(csv_path)
    blocks[name] = metric_rows(name, family, view, seeds, metrics)
    write_episodes(csv_path, blocks)


def read_table(csv_path: Path) -> dict[str, dict[str, Any]]:
    """Per policy: family and the metric columns as float arrays (from the CSV alone)."""
    table: dict[str, dict[str, Any]] = {}
    with csv_path.open() as fh:
        for row in csv.DictReader(fh):
            t = table.setdefault(row["policy"], {"family": row["family"], **{m: [] for m in METRICS}})
            for m in METRICS:
                t[m].append(float(row[m]))
    for t in table.values():
        for m in METRICS:
            t[m] = np.asarray(t[m])
    return table


SUMMARY_COLUMNS = (("final_sq", "E|y(T)|^2"), ("sq_integral", "∫E|y|^2 dt"), ("updates", "updates"),
                   ("messages", "messages"), ("energy", "energy used"), ("return", "return"))


def _fmt(mean: float, half: float) -> str:
    if not math.isfinite(mean):
        return "n/a"
    return f"{mean:.4g} ± {half:.2g}" if math.isfinite(half) else f"{mean:.4g}"


def write_summary(csv_path: Path, md_path: Path, header: str) -> dict[str, dict[str, tuple[float, float, int]]]:
    """Markdown table per policy (mean ± 95 % CI half-width), computed from the CSV."""
    table = read_table(csv_path)
    stats: dict[str, dict[str, tuple[float, float, int]]] = {}
    lines = [header, "", "| policy | family | " + " | ".join(c for _, c in SUMMARY_COLUMNS) + " | diverged |",
             "|---" * (len(SUMMARY_COLUMNS) + 3) + "|"]
    for name, t in table.items():
        stats[name] = {m: summarize(t[m]) for m in METRICS}
        cells = [_fmt(*stats[name][m][:2]) for m, _ in SUMMARY_COLUMNS]
        n_div = int(t["diverged"].sum())
        lines.append(f"| {name} | {t['family']} | " + " | ".join(cells) + f" | {n_div}/{t['diverged'].size} |")
    atomic_write_text(md_path, "\n".join(lines) + "\n")
    return stats


def _pareto_panel(ax: Any, table: dict[str, dict[str, Any]], xm: str, ym: str, families: list[str]) -> None:
    import matplotlib.pyplot as plt

    cmap = plt.get_cmap("tab10")
    pts, seen = [], set()
    for t in table.values():
        (ux, hx, _), (uy, hy, _) = summarize(t[xm]), summarize(t[ym])
        if not (math.isfinite(ux) and math.isfinite(uy)) or uy <= 0:
            continue
        hy = float(np.nan_to_num(hy))
        yerr = [[min(hy, 0.9 * uy)], [hy]]  # log axis: the lower whisker stops above 0
        fam = t["family"]
        ax.errorbar(ux, uy, xerr=np.nan_to_num(hx), yerr=yerr, fmt="o", ms=4, capsize=2,
                    color=cmap(families.index(fam) % 10), label=fam if fam not in seen else None)
        seen.add(fam)
        pts.append((ux, uy))
    pts.sort()
    front, best = [], math.inf
    for ux, uy in pts:
        if uy < best:
            front.append((ux, uy))
            best = uy
    if front:
        ax.step(*zip(*front, strict=True), where="post", color="k", lw=0.8, ls="--", label="Pareto front")
    ax.set_yscale("log")


def pareto_figure(csv_path: Path, png_path: Path) -> None:
    """Communication against error for every policy (95 % CIs), Pareto fronts dashed.

    Left: updates against :math:`\\mathbb{E}|y(T)|^2`; right: messages against
    :math:`\\int_0^T \\mathbb{E}|y|^2 dt`.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = read_table(csv_path)
    families = sorted({t["family"] for t in table.values()})
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.6), layout="constrained")
    _pareto_panel(a1, table, "updates", "final_sq", families)
    a1.set(xlabel="updates per episode (sampling instants with an impulse)", ylabel=r"$\mathbb{E}|y(T)|^2$",
           title="Updates against terminal error")
    _pareto_panel(a2, table, "messages", "sq_integral", families)
    a2.set(xlabel="messages per episode (sent + received)", ylabel=r"$\int_0^T\mathbb{E}|y|^2\,dt$",
           title="Messages against integrated error")
    a1.legend(fontsize=7)
    atomic_savefig(fig, png_path, dpi=110)
    plt.close(fig)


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
    for extra in args.extra_runs:
        try:
            run_info(extra)
        except ConfigError as exc:
            raise ConfigError("--extra-runs", str(exc).split(": ", 1)[1]) from None
    out = prepare_output_dir(args.out, "--out")
    prepare_output_dir(out / "runs", "--out")
    return out


def _warn_theory(args: Args) -> None:
    from petic_env.envs.core import EnvConfig
    from petic_env.theory import applicability_warnings

    cfg = EnvConfig(**env_kwargs(args))
    horizon = args.horizon if args.horizon > 0 else None
    for line in applicability_warnings(cfg.scenario, cfg.resolved, horizon=horizon, scenario_arg=args.scenario):
        print(f"warning: {line}", file=sys.stderr, flush=True)


def run(args: Args) -> Path:
    if args.quick:
        args = quick_args(args)
    out = preflight(args)
    remove_stale_temporaries(out)
    _warn_theory(args)
    atomic_write_text(out / "compare.json", json.dumps({k: getattr(args, k) for k in args.__dataclass_fields__},
                                                       indent=1, default=list))
    t0 = time.perf_counter()
    runs = train_all(args, out)
    print(f"training done in {time.perf_counter() - t0:.0f} s", flush=True)
    csv_path = out / "episodes.csv"
    seeds = list(range(args.eval_seed, args.eval_seed + args.eval_episodes))
    blocks = repair_episodes(csv_path, seeds)
    header = (f"# Comparison on {args.scenario}: {args.eval_episodes} held-out episodes (seeds {seeds[0]}..{seeds[-1]}), "
              f"training seeds {list(args.seeds)}, {args.total_timesteps} timesteps per run")
    every = list(policies(args, runs))
    order = [p[0] for p in every]
    todo = [(name, family, view, kw, pol, tuple(seeds)) for name, family, view, kw, pol in every
            if name not in blocks]
    from tqdm.auto import tqdm

    bar = tqdm(total=len(todo), desc="evaluate", disable=not args.progress)

    def record(index: int, metrics: dict[str, np.ndarray], _cached: bool) -> None:
        name, family, view = todo[index][:3]
        blocks[name] = metric_rows(name, family, view, seeds, metrics)
        write_episodes(csv_path, blocks, order)  # as each policy finishes, atomically
        write_summary(csv_path, out / "summary.md", header)
        bar.update(1)

    if args.ray and todo:
        from petic_env.distributed import map_tasks

        map_tasks(_eval_job, todo, ray_address=None if args.ray == "local" else args.ray,
                  key=lambda item: "eval_" + "".join(c if c.isalnum() else "_" for c in item[0]), on_result=record)
    else:
        for k, item in enumerate(todo):
            record(k, _eval_job(item), False)
    bar.close()
    write_episodes(csv_path, blocks, order)
    write_summary(csv_path, out / "summary.md", header)
    pareto_figure(csv_path, out / "pareto.png")
    print(f"wrote {csv_path}, {out / 'summary.md'}, {out / 'pareto.png'} ({time.perf_counter() - t0:.0f} s)")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """``petic compare``: the exit code (2: a usage error, 130: interrupted; rerun the same command)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    for k, a in enumerate(argv):  # a bare --ray means a local Ray
        if a == "--ray" and (k + 1 == len(argv) or argv[k + 1].startswith("--")):
            argv.insert(k + 1, "local")

    def go() -> int:
        args = parse(Args, argv)
        try:
            run(args)
        except KeyboardInterrupt:
            raise Interrupted(f"finished training runs, checkpoints and evaluated policies are kept in {args.out}; "
                              "rerun the same command to resume (a resumed comparison gives the same table as an "
                              "uninterrupted one)") from None
        return 0

    return run_command(go, "petic compare")


if __name__ == "__main__":
    raise SystemExit(main())
