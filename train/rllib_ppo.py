"""RLlib multi-agent PPO on the PETIC ParallelEnv, through RLlib's own PettingZoo wrapper.

The environment is :class:`petic_env.envs.parallel.PeticParallelEnv` wrapped in
``ray.rllib.env.wrappers.pettingzoo_env.ParallelPettingZooEnv``. Followers are
mapped to RLlib modules by ``--policies``:

* ``per-kind``: one policy per agent kind of the scenario (``uav``, ``ugv``),
  shared by the followers of that kind;
* ``shared``: one policy for every follower (parameter sharing; possible
  because all followers observe in the common virtual space).

Every iteration prints and logs (``progress.jsonl`` in the run folder) RLlib's
episode return and the episode metrics of ``petic compare``
(:data:`train.evaluation.METRICS`: :math:`|y(T)|^2`, :math:`\\int|y|^2dt`,
updates, messages, energy, return, ...), averaged over the episodes that
ended in the iteration. Checkpoints are RLlib's own
(``Algorithm.save_to_path``) in ``runs/<run_name>/checkpoints/iter_<i>``,
every ``--checkpoint-every`` iterations and at the end; ``--resume``
restores the latest (``Algorithm.restore_from_path``) and trains on to
``--iterations``. A checkpoint also holds ``petic_policy.json``, so that
:func:`train.rllib_policy.load_rllib_policy` makes it a policy that
:func:`train.evaluation.evaluate_policy` evaluates alongside SB3 and
analytic ones.

    python -m train.rllib_ppo --action-mode trigger --policies per-kind --iterations 50 --seed 1
    python -m train.rllib_ppo --iterations 80 --resume                 # on from the latest checkpoint
    python -m train.rllib_ppo --num-env-runners 8 --ray-address auto   # on a running Ray cluster

Needs the ``ray`` extra (``pip install -e ".[ray]" torch==2.13.0``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import re
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from petic_env.envs.parallel import PeticParallelEnv
from petic_env.errors import MAX_LEGACY_SEED, ConfigError, check_choice, check_float, check_int, check_seed
from petic_env.safeio import atomic_write_text, run_command, with_output_session
from train.args import check_episode, check_horizon, check_weights, parse

__all__ = ["Args", "PeticMetricsParallelEnv", "build_config", "env_kwargs", "latest_rllib_checkpoint", "main",
           "make_env", "policy_spec", "train"]

POLICY_MODES = ("per-kind", "shared")
SHARED_POLICY = "shared"
EPISODE_METRICS_KEY = "petic_episode"
CHECKPOINT_RE = re.compile(r"^iter_(\d+)$")


@dataclass
class Args:
    """RLlib multi-agent PPO on the PETIC ParallelEnv (policy per agent kind, or shared)."""

    action_mode: str = field(default="trigger", metadata={"help": "trigger | threshold | gain"})
    coordination: str = field(default="independent", metadata={"help": "independent | synchronous"})
    policies: str = field(default="per-kind", metadata={"help": "per-kind (one policy per agent kind: uav, ugv) "
                                                                 "| shared (one policy for all followers)"})
    scenario: str = field(default="uav_ugv", metadata={"help": "built-in scenario or a scenario file"})
    controller: str = field(default="", metadata={"help": "reference preset (default: certified, else the first)"})
    horizon: float = field(default=0.0, metadata={"help": "episode length in seconds (0: the scenario's)"})
    communication_weight: float = field(default=0.01, metadata={"help": "w_c, cost per message"})
    tracking_weight: float = field(default=1.0, metadata={"help": "w_y"})
    effort_weight: float = field(default=0.0, metadata={"help": "w_u"})
    team_reward: bool = field(default=True, metadata={"help": "every follower gets the team's reward"})
    iterations: int = field(default=50, metadata={"help": "training iterations in all (a resumed run trains "
                                                          "on to this number)"})
    train_batch_size: int = field(default=2000, metadata={"help": "env steps sampled per iteration"})
    minibatch_size: int = field(default=256, metadata={"help": "PPO minibatch size (agent steps)"})
    num_epochs: int = field(default=5, metadata={"help": "PPO epochs over each train batch"})
    learning_rate: float = field(default=3e-4, metadata={"help": "optimizer step size"})
    gamma: float = field(default=0.99, metadata={"help": "discount factor"})
    hidden: tuple[int, ...] = field(default=(64, 64), metadata={"help": "hidden layer sizes of each policy"})
    num_env_runners: int = field(default=1, metadata={"help": "sampling workers (Ray actors, 1 CPU each); "
                                                              "0 samples in this process"})
    num_envs_per_env_runner: int = field(default=1, metadata={"help": "environments per sampling worker"})
    ray_address: str = field(default="", metadata={"help": "Ray cluster to join (HOST:6379, auto); "
                                                           "empty: a local Ray with --num-cpus CPUs"})
    num_cpus: int = field(default=2, metadata={"help": "CPUs of the local Ray"})
    seed: int = field(default=1, metadata={"help": "seed of python, numpy, torch, RLlib and the envs"})
    run_dir: str = field(default="runs", metadata={"help": "parent folder of the run folder"})
    run_name: str = field(default="", metadata={"help": "run folder name (default: derived, seed included)"})
    checkpoint_every: int = field(default=5, metadata={"help": "iterations between checkpoints (and one at the end)"})
    keep_checkpoints: int = field(default=3, metadata={"help": "newest checkpoints kept (0: all)"})
    resume: bool = field(default=False, metadata={"help": "continue from the run's latest checkpoint"})
    eval_episodes: int = field(default=0, metadata={"help": "at the end, evaluate the policy on this many "
                                                            "held-out seeds with train.evaluation"})

    def __post_init__(self) -> None:
        check_choice(self.action_mode, "action_mode", ("trigger", "threshold", "gain"))
        check_choice(self.coordination, "coordination", ("independent", "synchronous"))
        check_choice(self.policies, "policies", POLICY_MODES)
        check_horizon(self.horizon)
        check_weights(self, "communication_weight", "tracking_weight", "effort_weight")
        for name in ("iterations", "train_batch_size", "minibatch_size", "num_epochs", "checkpoint_every",
                     "num_envs_per_env_runner", "num_cpus"):
            check_int(getattr(self, name), name, 1)
        for name in ("num_env_runners", "keep_checkpoints", "eval_episodes"):
            check_int(getattr(self, name), name, 0)
        check_float(self.learning_rate, "learning_rate", 0.0, min_open=True, what="a step size > 0")
        check_float(self.gamma, "gamma", 0.0, 1.0, min_open=True, what="a discount factor in (0, 1]")
        check_seed(self.seed, "seed", MAX_LEGACY_SEED)
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ConfigError("hidden", f"expected positive layer sizes, got {list(self.hidden)}")


# ---------------------------------------------------------------------- environment
class PeticMetricsParallelEnv(PeticParallelEnv):
    """:class:`PeticParallelEnv` that adds the ``petic compare`` episode metrics to the last step's infos.

    At the step that ends an episode, every agent's info holds
    ``info["petic_episode"]``: a dict of :data:`train.evaluation.METRICS`
    computed exactly as :func:`train.evaluation.evaluate_policy` does
    (``return`` is the team reward counted once with ``team_reward``, else
    the sum over followers). Everything else is the parent env.
    """

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        out = super().reset(seed=seed, options=options)
        self._ep_return = 0.0
        self._ep_fired: list[bool] = []     # at least one follower fired, per sampling instant
        self._ep_shield: list[bool] = []    # the safe mode's PETM fired unasked, per sampling instant
        self._ep_t: list[float] = []
        self._ep_sq: list[float] = []
        return out

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        obs, rewards, terms, truncs, infos = super().step(actions)
        vals = [rewards[a] for a in self.possible_agents]
        self._ep_return += vals[0] if self.config.team_reward else float(sum(vals))
        self._ep_fired.append(any(infos[a]["fired"] for a in self.possible_agents))
        self._ep_shield.append(any(infos[a].get("shield_fired", False) for a in self.possible_agents))
        y = self.core.loop.y[0]
        self._ep_t.append(float(self.core.loop.t[0]))
        self._ep_sq.append(float(np.einsum("im,im->", y, y)))
        if not self.agents:  # the episode ended at this step
            metrics = self.episode_metrics()
            for a in infos:
                infos[a][EPISODE_METRICS_KEY] = metrics
        return obs, rewards, terms, truncs, infos

    def episode_metrics(self) -> dict[str, float]:
        """The :data:`train.evaluation.METRICS` of the episode so far (:func:`train.evaluation.episode_metrics`;
        the bound is the one a learned policy gets, :func:`train.evaluation.policy_bound` without a policy)."""
        from train.evaluation import episode_metrics, policy_bound

        row = np.asarray
        got = episode_metrics(self.core, self.config, row([self._ep_t]), row([self._ep_sq]),
                              row([self._ep_fired], dtype=bool), row([self._ep_shield], dtype=bool),
                              row([self._ep_return]), policy_bound(self.config, None, "learned"))
        return {k: float(v[0]) for k, v in got.items()}


def make_env(env_config: dict[str, Any]) -> Any:
    """RLlib env creator: the metrics ParallelEnv in RLlib's ``ParallelPettingZooEnv``."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    return ParallelPettingZooEnv(PeticMetricsParallelEnv(**dict(env_config)))


def env_kwargs(args: Args) -> dict[str, Any]:
    """The :class:`~petic_env.envs.core.EnvConfig` arguments of the ParallelEnv."""
    kw: dict[str, Any] = {"scenario": args.scenario, "action_mode": args.action_mode,
                          "coordination": args.coordination, "communication_weight": args.communication_weight,
                          "tracking_weight": args.tracking_weight, "effort_weight": args.effort_weight,
                          "team_reward": args.team_reward}
    if args.controller:
        kw["controller"] = args.controller
    if args.horizon > 0:
        kw["horizon"] = args.horizon
    return kw


def eval_view(action_mode: str, coordination: str) -> str:
    """The centralised Gymnasium view on which a ParallelEnv policy is evaluated."""
    if action_mode == "trigger":
        return "trigger" if coordination == "synchronous" else "agent_trigger"
    return action_mode


def policy_spec(args: Args, env: PeticParallelEnv) -> dict[str, Any]:
    """What :func:`train.rllib_policy.load_rllib_policy` needs besides the modules (``petic_policy.json``)."""
    if args.policies not in POLICY_MODES:
        raise ConfigError("policies", f"expected one of {POLICY_MODES}, got {args.policies!r}")
    kinds = [f.kind for f in env.config.scenario.followers]
    agents = list(env.possible_agents)
    mapping = {a: (k if args.policies == "per-kind" else SHARED_POLICY) for a, k in zip(agents, kinds, strict=True)}
    act = env.action_space(agents[0])
    spec: dict[str, Any] = {
        "format": 1, "algo": "rllib-ppo", "action_mode": args.action_mode, "coordination": args.coordination,
        "view": eval_view(args.action_mode, args.coordination), "agents": agents, "agent_kinds": kinds,
        "policy_of_agent": mapping, "policy_ids": sorted(set(mapping.values())), "num_agents": len(agents),
        "obs_dim": int(env.core.obs_dim), "normalize_actions": True, "clip_actions": False,
        "env_kwargs": {k: v for k, v in env_kwargs(args).items()}, "seed": args.seed,
    }
    if hasattr(act, "low"):
        spec["action_low"] = float(np.asarray(act.low).reshape(-1)[0])
        spec["action_high"] = float(np.asarray(act.high).reshape(-1)[0])
    return spec


# ---------------------------------------------------------------------- RLlib
def _callbacks_class() -> type:
    from ray.rllib.callbacks.callbacks import RLlibCallback

    class PeticMetricsCallback(RLlibCallback):
        """Logs the ``petic compare`` metrics of each finished episode (mean over the iteration)."""

        def on_episode_end(self, *, episode: Any, metrics_logger: Any = None, **kwargs: Any) -> None:
            if metrics_logger is None:
                return
            infos = episode.get_infos(-1)
            metrics = next((i[EPISODE_METRICS_KEY] for i in infos.values()
                            if isinstance(i, dict) and EPISODE_METRICS_KEY in i), None)
            if metrics is None:
                return
            for name, value in metrics.items():
                if math.isfinite(value):
                    metrics_logger.log_value(f"petic/{name}", value, reduce="mean")
            metrics_logger.log_value("petic/episodes", 1, reduce="sum")

    return PeticMetricsCallback


def build_config(args: Args, spec: dict[str, Any]) -> Any:
    """The ``PPOConfig`` of a run."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from ray.tune.registry import register_env

    register_env("petic_parallel", make_env)
    mapping = dict(spec["policy_of_agent"])

    def policy_mapping_fn(agent_id: str, episode: Any = None, **kwargs: Any) -> str:
        return mapping[agent_id]

    ids = spec["policy_ids"]
    return (
        PPOConfig()
        .environment("petic_parallel", env_config=env_kwargs(args), normalize_actions=spec["normalize_actions"],
                     clip_actions=spec["clip_actions"])
        .env_runners(num_env_runners=args.num_env_runners, num_envs_per_env_runner=args.num_envs_per_env_runner,
                     num_cpus_per_env_runner=1)
        .multi_agent(policies=set(ids), policy_mapping_fn=policy_mapping_fn)
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={p: RLModuleSpec() for p in ids}),
                   model_config=DefaultModelConfig(fcnet_hiddens=list(args.hidden), fcnet_activation="tanh",
                                                   vf_share_layers=False))
        .training(train_batch_size_per_learner=args.train_batch_size, minibatch_size=args.minibatch_size,
                  num_epochs=args.num_epochs, lr=args.learning_rate, gamma=args.gamma)
        .callbacks(_callbacks_class())
        .debugging(seed=args.seed, log_level="ERROR")
        .reporting(metrics_num_episodes_for_smoothing=1_000_000)
    )


def latest_rllib_checkpoint(run_dir: str | Path) -> Path | None:
    """The checkpoint of the highest iteration in ``run_dir/checkpoints`` (``None`` if there is none)."""
    ckdir = Path(run_dir) / "checkpoints"
    best: tuple[int, Path] | None = None
    if ckdir.is_dir():
        for p in ckdir.iterdir():
            m = CHECKPOINT_RE.match(p.name)
            if m and (p / "rllib_checkpoint.json").exists() and (p / "petic_policy.json").exists():
                if best is None or int(m.group(1)) > best[0]:
                    best = (int(m.group(1)), p)
    return None if best is None else best[1]


def save_checkpoint(algo: Any, run_dir: Path, spec: dict[str, Any], keep: int) -> Path:
    """RLlib checkpoint of the current iteration, written to a temporary folder and renamed when whole."""
    ckdir = run_dir / "checkpoints"
    ckdir.mkdir(parents=True, exist_ok=True)
    final = ckdir / f"iter_{algo.iteration:06d}"
    tmp = ckdir / f".tmp_iter_{algo.iteration:06d}"
    shutil.rmtree(tmp, ignore_errors=True)
    algo.save_to_path(str(tmp.resolve()))
    atomic_write_text(tmp / "petic_policy.json", json.dumps({**spec, "iteration": int(algo.iteration)}, indent=1))
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    if keep > 0:
        olds = sorted((p for p in ckdir.iterdir() if CHECKPOINT_RE.match(p.name)),
                      key=lambda p: int(CHECKPOINT_RE.match(p.name).group(1)))  # type: ignore[union-attr]
        for p in olds[:-keep]:
            shutil.rmtree(p, ignore_errors=True)
    return final


def _summary(result: dict[str, Any]) -> dict[str, Any]:
    """The per-iteration record of ``progress.jsonl``."""
    er = result.get("env_runners", {})
    rec: dict[str, Any] = {
        "iteration": int(result.get("training_iteration", 0)),
        "env_steps": int(er.get("num_env_steps_sampled_lifetime", 0)),
        "env_steps_iter": int(er.get("num_env_steps_sampled", 0)),
        "episode_return_mean": er.get("episode_return_mean"),
        "episode_len_mean": er.get("episode_len_mean"),
        "time_s": float(result.get("time_this_iter_s", math.nan)),
        "sample_s": float(result.get("timers", {}).get("env_runner_sampling_timer", math.nan)),
        "learn_s": float(result.get("timers", {}).get("learner_update_timer", math.nan)),
    }
    for k, v in er.items():
        if k.startswith("petic/"):
            rec[k.split("/", 1)[1]] = float(v)
    for k, v in er.get("module_episode_returns_mean", {}).items():
        rec[f"return_{k}"] = float(v)
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in rec.items()}


def _fmt(v: Any) -> str:
    return "nan" if v is None else f"{v:.4g}"


@with_output_session
def train(args: Args) -> Path:
    """Train (or resume) and return the run folder."""
    # ---- seeding first
    random.seed(args.seed)
    np.random.seed(args.seed)  # noqa: NPY002 - the legacy global state, for libraries that still use it
    import torch

    torch.manual_seed(args.seed)
    if args.policies not in POLICY_MODES:
        raise ConfigError("policies", f"expected one of {POLICY_MODES}, got {args.policies!r}")
    for name in ("iterations", "train_batch_size", "minibatch_size", "num_epochs", "checkpoint_every",
                 "num_envs_per_env_runner"):
        if getattr(args, name) < 1:
            raise ConfigError(name, f"expected a positive integer, got {getattr(args, name)}")
    if args.num_env_runners < 0:
        raise ConfigError("num_env_runners", f"expected an integer >= 0, got {args.num_env_runners}")
    run_name = args.run_name or f"rllib_ppo_{args.action_mode}_{args.policies}_{args.scenario}_s{args.seed}"
    run_dir = Path(args.run_dir) / run_name

    # ---- environment (probe: spaces, agents, kinds)
    check_episode({k: v for k, v in env_kwargs(args).items()})
    probe = PeticMetricsParallelEnv(**env_kwargs(args))
    spec = policy_spec(args, probe)
    from train.common import prepare_run_dir

    run_dir = prepare_run_dir(run_dir, "--run-dir")  # created and locked
    info_path = run_dir / "run.json"
    ckpt = latest_rllib_checkpoint(run_dir) if args.resume else None
    if ckpt is not None and info_path.exists():
        from train.common import run_info

        old = run_info(run_dir).get("args", {})
        changed = sorted(k for k, v in dataclasses.asdict(args).items()
                         if k not in ("iterations", "resume", "eval_episodes", "num_env_runners", "ray_address",
                                      "num_cpus", "checkpoint_every", "keep_checkpoints")
                         and k in old and json.dumps(old[k]) != json.dumps(v))
        if changed:
            raise ConfigError(changed[0], f"differs from the run being resumed ({run_dir / 'run.json'}); "
                              "resume with the same arguments or choose another --run-name")
    atomic_write_text(info_path, json.dumps({"args": dataclasses.asdict(args), "kind": "rllib", **spec},
                                            indent=1, default=str))

    # ---- Ray and the algorithm
    from petic_env.distributed import init_ray

    init_ray(args.ray_address or None, args.num_cpus)
    algo = build_config(args, spec).build_algo()
    if ckpt is not None:
        algo.restore_from_path(str(ckpt.resolve()))
        print(f"resuming from {ckpt} (iteration {algo.iteration} done)")
    elif args.resume:
        print(f"no checkpoint in {run_dir / 'checkpoints'}: starting afresh")

    # ---- training loop
    log_path = run_dir / "progress.jsonl"
    t0 = time.perf_counter()
    last_saved = algo.iteration if ckpt is not None else -1
    try:
        while algo.iteration < args.iterations:
            result = algo.train()
            rec = _summary(result)
            with open(log_path, "a") as fh:
                fh.write(json.dumps(rec) + "\n")
            print(f"iter {rec['iteration']:4d} | steps {rec['env_steps']:8d} | return {_fmt(rec['episode_return_mean'])}"
                  f" | |y(T)|^2 {_fmt(rec.get('final_sq'))} | int|y|^2 {_fmt(rec.get('sq_integral'))}"
                  f" | updates {_fmt(rec.get('updates'))} | messages {_fmt(rec.get('messages'))}"
                  f" | energy {_fmt(rec.get('energy'))} | {rec['time_s']:.1f} s", flush=True)
            if algo.iteration % args.checkpoint_every == 0:
                save_checkpoint(algo, run_dir, spec, args.keep_checkpoints)
                last_saved = algo.iteration
    except KeyboardInterrupt:
        path = save_checkpoint(algo, run_dir, spec, args.keep_checkpoints)
        algo.stop()
        from petic_env.errors import Interrupted

        raise Interrupted(f"saved {path}; rerun the same command with --resume to continue from it") from None
    if last_saved != algo.iteration:
        save_checkpoint(algo, run_dir, spec, args.keep_checkpoints)
    final = latest_rllib_checkpoint(run_dir)
    print(f"trained {run_name} to iteration {algo.iteration} in {time.perf_counter() - t0:.1f} s -> {final}")

    if args.eval_episodes > 0:
        from train.evaluation import METRICS, evaluate_policy, summarize
        from train.rllib_policy import RLlibPolicy

        policy = RLlibPolicy({p: algo.get_module(p) for p in spec["policy_ids"]}, spec, name=run_name)
        seeds = list(range(1_000_000, 1_000_000 + args.eval_episodes))
        ev_kwargs = {k: v for k, v in spec["env_kwargs"].items() if k not in ("action_mode", "coordination")}
        res = evaluate_policy(policy, spec["view"], ev_kwargs, seeds)
        print(f"evaluation on {len(seeds)} held-out seeds ({spec['view']} view):")
        for m in METRICS:
            mean, half, n = summarize(res[m])
            print(f"  {m:14s} {mean:.4g} ± {half:.2g} (n = {n})")
    algo.stop()
    return run_dir


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m train.rllib_ppo``: the exit code (2: a usage error, 130: interrupted)."""
    def run() -> int:
        train(parse(Args, argv))
        return 0

    return run_command(run, "python -m train.rllib_ppo")


if __name__ == "__main__":
    raise SystemExit(main())
