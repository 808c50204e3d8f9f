"""PPO (or SAC) on a centralised Gymnasium view of the PETIC system.

One controller sees the global state and acts for every follower: fire now
(``trigger``, ``agent_trigger``), thresholds (``threshold``), gains (``gain``) or
fire-and-gain together (``impulse``); ``--shield``/``--psi-bounds certified`` train
in a safe mode, ``--reward log``/``--terminal-weight`` with the rewards that ask
for convergence (``docs/environments.md``).
SAC needs a continuous view. Environments are the batched vector env by
default (``--vec batched``) or SB3's ``DummyVecEnv`` of single views.

    python -m train.ppo --view agent_trigger --total-timesteps 200000 --seed 1
    python -m train.ppo --task fleet-32 --view agent_trigger --total-timesteps 200000
    python -m train.ppo --view threshold --algo sac --resume
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from petic_env.errors import ConfigError, check_choice
from petic_env.safeio import run_command, with_output_session
from train.args import check_episode, check_training, env_options, parse
from train.common import (
    action_box,
    learn_with_checkpoints,
    prepare_run_dir,
    rescale_actions_vec_env,
    write_run_info,
)

VIEWS = ("trigger", "agent_trigger", "threshold", "gain", "impulse")
REWARDS = ("integrated", "log")
SHIELDS = ("", "petm", "certified-gains", "petm+certified-gains")
PSI_BOUNDS = ("", "certified")
ALGOS = ("ppo", "sac")
VECS = ("batched", "dummy")
REWARD_TRANSFORMS = ("none", "symlog")


@dataclass
class Args:
    """PPO/SAC on a centralised PETIC view."""

    view: str = field(default="agent_trigger", metadata={"help": "trigger | agent_trigger | threshold | gain | impulse"})
    algo: str = field(default="ppo", metadata={"help": "ppo | sac (sac only for threshold and gain)"})
    scenario: str = field(default="uav_ugv", metadata={"help": "built-in scenario or a scenario file"})
    task: str = field(default="", metadata={"help": "task of the suite (`petic tasks`, e.g. fleet-32): its scenario "
                                            "and arguments, the options given here replacing them; '' : --scenario"})
    controller: str = field(default="", metadata={"help": "reference preset (default: certified, else the first)"})
    horizon: float = field(default=0.0, metadata={"help": "episode length in seconds (0: the scenario's)"})
    communication_weight: float = field(default=0.01, metadata={"help": "w_c, cost per message"})
    tracking_weight: float = field(default=1.0, metadata={"help": "w_y, weight of the integral of y_i^T P y_i"})
    effort_weight: float = field(default=0.0, metadata={"help": "w_u, weight of |dz_i|^2"})
    reward: str = field(default="integrated", metadata={"help": "tracking cost of the env's reward: integrated | log "
                                                    "(the decades of decay, docs/environments.md)"})
    terminal_weight: float = field(default=0.0, metadata={"help": "w_T, the last step's ln-decay term"})
    shield: str = field(default="", metadata={"help": "safe mode: '' (none) | petm | certified-gains | "
                                              "petm+certified-gains (docs/environments.md)"})
    psi_bounds: str = field(default="", metadata={"help": "threshold view: '' (the env's default box) | certified"})
    shield_threshold: float = field(default=0.0, metadata={"help": "psi-bar of the safe modes' PETM (0: the env's "
                                                          "default, the margin shared equally)"})
    shield_decay_rate: float = field(default=0.0, metadata={"help": "gamma_s of the safe modes' PETM (0: the "
                                                           "env's default)"})
    ent_coef: float = field(default=0.0, metadata={"help": "PPO entropy bonus"})
    action_rescale: bool = field(default=False, metadata={"help": "Box views: the policy acts in [-1, 1], mapped "
                                                         "onto the env's box (SB3's advice; the evaluated "
                                                         "policy maps back, run.json records the box)"})
    reward_transform: str = field(default="none", metadata={"help": "learning signal: none (the env's reward) | symlog (squash the heavy-tailed "
                                                             "tracking cost)"})
    total_timesteps: int = field(default=200_000, metadata={"help": "environment steps over all envs"})
    num_envs: int = field(default=16, metadata={"help": "parallel environments"})
    vec: str = field(default="batched", metadata={"help": "batched (one simulation) | dummy (SB3 DummyVecEnv)"})
    n_steps: int = field(default=256, metadata={"help": "PPO rollout length per env"})
    net_arch: tuple[int, ...] = field(default=(), metadata={
        "help": "hidden layer sizes of the policy and value (PPO) or Q (SAC) networks; empty: SB3's default "
                "(64, 64 for PPO; 256, 256 for SAC)"})
    gradient_steps: int = field(default=-1, metadata={"help": "SAC gradient steps after each step of the vector env "
                                                     "(-1: as many as transitions collected, i.e. one update per "
                                                     "env step of every env, SAC's usual update-to-data ratio 1)"})
    learning_rate: float = field(default=3e-4, metadata={"help": "optimizer step size"})
    gamma: float = field(default=0.99, metadata={"help": "discount factor"})
    seed: int = field(default=1, metadata={"help": "seed of torch, numpy and the envs"})
    run_dir: str = field(default="runs", metadata={"help": "parent folder of the run folder"})
    run_name: str = field(default="", metadata={"help": "run folder name (default: derived, seed included)"})
    checkpoint_freq: int = field(default=50_000, metadata={"help": "timesteps between checkpoints"})
    resume: bool = field(default=False, metadata={"help": "continue from the run's latest checkpoint"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})

    def __post_init__(self) -> None:
        check_choice(self.view, "view", VIEWS)
        check_choice(self.algo, "algo", ALGOS)
        if self.algo == "sac" and self.view not in ("threshold", "gain"):
            raise ConfigError("algo", f"sac needs a continuous view (threshold, gain), got --view {self.view}")
        check_choice(self.vec, "vec", VECS)
        check_choice(self.reward_transform, "reward_transform", REWARD_TRANSFORMS)
        check_choice(self.reward, "reward", REWARDS)
        check_choice(self.shield, "shield", SHIELDS)
        check_choice(self.psi_bounds, "psi_bounds", PSI_BOUNDS)
        check_task(self.task, self.scenario)
        check_training(self)
        if not isinstance(self.action_rescale, bool):
            raise ConfigError("action_rescale", f"expected a bool, got {self.action_rescale!r}")
        if self.action_rescale and self.view not in ("threshold", "gain"):
            raise ConfigError("action_rescale", f"expected a Box view (threshold, gain), got --view {self.view}")
        if self.algo == "ppo" and self.n_steps * self.num_envs < 2:
            raise ConfigError("n_steps", "PPO needs a rollout of at least 2 steps (n_steps * num_envs >= 2)")
        if isinstance(self.gradient_steps, bool) or not isinstance(self.gradient_steps, int) or (
                self.gradient_steps < 1 and self.gradient_steps != -1):
            raise ConfigError("gradient_steps", f"expected an integer >= 1 or -1, got {self.gradient_steps!r}")
        if isinstance(self.net_arch, str | bytes) or not isinstance(self.net_arch, tuple | list) or any(
                isinstance(w, bool) or not isinstance(w, int) or w < 1 for w in self.net_arch):
            raise ConfigError("net_arch", f"expected a list of layer sizes >= 1, got {self.net_arch!r}")
        self.net_arch = tuple(self.net_arch)


#: ``Args.scenario``'s default: with ``--task`` the scenario is the task's, so only the default is accepted beside it
DEFAULT_SCENARIO = "uav_ugv"


def check_task(task: str, scenario: str) -> None:
    """``--task``: ``""`` (the run's env is ``--scenario``'s) or a task of :data:`petic_env.tasks.TASKS`, then with
    ``--scenario`` left at its default (the task is its own scenario).

    Raises
    ------
    ConfigError
        Naming ``task`` (an unknown task, with the valid names) or ``scenario`` (both given).
    """
    if not isinstance(task, str):
        raise ConfigError("task", f"expected a task name or '', got {task!r}")
    if not task:
        return
    from petic_env.tasks import check_task as check_task_name

    check_task_name(task, "task")
    if scenario != DEFAULT_SCENARIO:
        raise ConfigError("scenario", f"--task {task} is its own scenario; pass either --task or --scenario, "
                                      f"got --scenario {scenario}")


def run_label(args: Any) -> str:
    """What the default run name says about the env: the task's name, else the scenario file's stem."""
    return args.task if getattr(args, "task", "") else Path(args.scenario).stem


def resolved_kwargs(kwargs: dict[str, Any]) -> dict[str, Any]:
    """``kwargs`` with a ``task`` replaced by the task's scenario and arguments (the others winning), as
    ``EnvConfig(**...)`` takes them (:func:`petic_env.tasks.task_config`)."""
    if "task" not in kwargs:
        return dict(kwargs)
    from petic_env.tasks import task_config

    return task_config(kwargs["task"], {k: v for k, v in kwargs.items() if k != "task"})


def env_kwargs(args: Args) -> dict[str, Any]:
    """The env arguments of the run (also written to ``run.json``): ``task`` (``--task``) or ``scenario``, and the
    options of the run (they replace a task's own values)."""
    where = {"task": args.task} if args.task else {"scenario": args.scenario}
    return {**where, "communication_weight": args.communication_weight,
            "tracking_weight": args.tracking_weight, "effort_weight": args.effort_weight, **env_options(args)}


def make_vec_env(args: Args) -> Any:
    from stable_baselines3.common.vec_env import DummyVecEnv

    from petic_env.envs import PeticGymEnv, make_sb3_vec_env

    if args.vec == "batched":
        return make_sb3_vec_env(args.num_envs, args.view, **env_kwargs(args))
    if args.vec == "dummy":
        return DummyVecEnv([lambda: PeticGymEnv(args.view, **env_kwargs(args)) for _ in range(args.num_envs)])
    raise ConfigError("vec", f"expected one of {', '.join(VECS)}, got {args.vec!r}")


@with_output_session
def train(args: Args) -> Path:
    """Train and return the run folder (``model.zip`` inside)."""
    # ---- seeding first
    from stable_baselines3.common.utils import set_random_seed

    set_random_seed(args.seed)
    run_name = args.run_name or f"{args.algo}_{args.view}_{run_label(args)}_s{args.seed}"
    run_dir = Path(args.run_dir) / run_name

    # ---- environments (they check scenario, controller and weights before the run folder exists)
    from petic_env.envs.gym_view import view_config

    cfg = view_config(args.view, env_kwargs(args))  # the view sets the mode (and synchronous for the safe modes)
    check_episode(resolved_kwargs({**env_kwargs(args), "action_mode": cfg.action_mode,
                                   "coordination": cfg.coordination}))
    env = make_vec_env(args)
    env.seed(args.seed)
    core_cfg = env.get_attr("config")[0] if args.vec == "batched" else env.envs[0].config
    from petic_env.envs.core import PeticCore

    probe = PeticCore(core_cfg, 1)
    rescale = {}
    if args.action_rescale:
        rescale = {"action_rescale": action_box(env)}
        env = rescale_actions_vec_env(env)
    run_dir = prepare_run_dir(run_dir, "--run-dir")  # created and locked
    write_run_info(run_dir, args, kind="central", view=args.view, num_agents=probe.N, obs_dim=probe.obs_dim,
                   reference=core_cfg.resolved.name, env_kwargs=env_kwargs(args), **rescale)

    # ---- model
    import stable_baselines3 as sb3

    def make_model(env: Any) -> Any:
        common = {"seed": args.seed, "device": "cpu", "tensorboard_log": str(run_dir / "tb"),
                  "learning_rate": args.learning_rate, "gamma": args.gamma, "verbose": 0}
        if args.net_arch:
            common["policy_kwargs"] = {"net_arch": list(args.net_arch)}
        if args.algo == "ppo":
            return sb3.PPO("MlpPolicy", env, n_steps=args.n_steps, batch_size=min(256, args.n_steps * args.num_envs),
                           ent_coef=args.ent_coef, **common)
        # the replay buffer holds the whole run (SB3 preallocates it: its default of 1e6 transitions would write
        # ~0.5 GB per checkpoint for nothing, and no transition is ever overwritten in either case)
        return sb3.SAC("MlpPolicy", env, learning_starts=min(1000, args.total_timesteps // 10),
                       buffer_size=min(1_000_000, args.total_timesteps + args.num_envs),
                       gradient_steps=args.gradient_steps, **common)

    # ---- training with checkpoints, resume and Ctrl-C safety
    t0 = time.perf_counter()
    try:
        learn_with_checkpoints(make_model, args.algo, env, run_dir, args.total_timesteps, args.checkpoint_freq,
                               args.resume, progress=args.progress, gamma=args.gamma,
                               reward_transform=args.reward_transform, seed=args.seed)
    finally:
        env.close()
    print(f"trained {run_name} in {time.perf_counter() - t0:.1f} s -> {run_dir / 'model.zip'}")
    return run_dir


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m train.ppo``: the exit code (2: a usage error, 130: interrupted, resume with --resume)."""
    def run() -> int:
        train(parse(Args, argv))  # Ctrl-C: TrainingInterrupted says how to resume
        return 0

    return run_command(run, "python -m train.ppo")


if __name__ == "__main__":
    raise SystemExit(main())

