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

An interrupted comparison resumes where it stopped: finished training runs
(``runs/<name>/model.zip``) and policies already in ``episodes.csv`` are not
redone; unfinished training continues from its last checkpoint.

    petic compare --quick --out results/compare_quick
    python -m train.compare --seeds 1 2 3 --total-timesteps 300000 --out results/compare
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from train.args import parse
from train.evaluation import METRICS, evaluate_policy, summarize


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


def done_policies(csv_path: Path) -> set[str]:
    if not csv_path.exists():
        return set()
    with csv_path.open() as fh:
        return {row["policy"] for row in csv.DictReader(fh)}


def append_rows(csv_path: Path, name: str, family: str, view: str, seeds: Sequence[int],
                metrics: dict[str, np.ndarray]) -> None:
    new = not csv_path.exists()
    with csv_path.open("a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS)
        if new:
            w.writeheader()
        for e, s in enumerate(seeds):
            w.writerow({"policy": name, "family": family, "view": view, "episode_seed": s,
                        **{m: repr(float(metrics[m][e])) for m in METRICS}})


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
    md_path.write_text("\n".join(lines) + "\n")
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
    fig.savefig(png_path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------- main
def run(args: Args) -> Path:
    if args.quick:
        args = quick_args(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "compare.json").write_text(json.dumps({k: getattr(args, k) for k in args.__dataclass_fields__},
                                                 indent=1, default=list))
    t0 = time.perf_counter()
    runs = train_all(args, out)
    print(f"training done in {time.perf_counter() - t0:.0f} s", flush=True)
    csv_path = out / "episodes.csv"
    finished = done_policies(csv_path)
    seeds = list(range(args.eval_seed, args.eval_seed + args.eval_episodes))
    header = (f"# Comparison on {args.scenario}: {args.eval_episodes} held-out episodes (seeds {seeds[0]}..{seeds[-1]}), "
              f"training seeds {list(args.seeds)}, {args.total_timesteps} timesteps per run")
    todo = [(name, family, view, kw, pol, tuple(seeds)) for name, family, view, kw, pol in policies(args, runs)
            if name not in finished]
    from tqdm.auto import tqdm

    bar = tqdm(total=len(todo), desc="evaluate", disable=not args.progress)

    def record(index: int, metrics: dict[str, np.ndarray], _cached: bool) -> None:
        name, family, view = todo[index][:3]
        append_rows(csv_path, name, family, view, seeds, metrics)  # as each policy finishes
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
    write_summary(csv_path, out / "summary.md", header)
    pareto_figure(csv_path, out / "pareto.png")
    print(f"wrote {csv_path}, {out / 'summary.md'}, {out / 'pareto.png'} ({time.perf_counter() - t0:.0f} s)")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    import sys

    argv = list(sys.argv[1:] if argv is None else argv)
    for k, a in enumerate(argv):  # a bare --ray means a local Ray
        if a == "--ray" and (k + 1 == len(argv) or argv[k + 1].startswith("--")):
            argv.insert(k + 1, "local")
    run(parse(Args, argv))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
