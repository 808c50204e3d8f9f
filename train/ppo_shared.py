"""PPO with one policy shared by all followers of the PettingZoo env (parameter sharing).

Possible because every follower observes in the same virtual space. Two
backends, same learning problem: ``batched`` (every follower of every env is
a slot of one batched simulation, :func:`petic_env.envs.agent_vector.make_sb3_agent_vec_env`)
and ``supersuit`` (SuperSuit's ``pettingzoo_env_to_vec_env_v1`` +
``concat_vec_envs_v1`` on the ParallelEnv). ``docs/training.md`` gives their
measured speed.

    python -m train.ppo_shared --action-mode trigger --total-timesteps 200000 --seed 1
    python -m train.ppo_shared --task fleet-128 --num-envs 2 --total-timesteps 200000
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
from train.common import learn_with_checkpoints, prepare_run_dir, write_run_info
from train.ppo import check_task, resolved_kwargs, run_label

ACTION_MODES = ("trigger", "threshold", "gain")
REWARDS = ("integrated", "log")
SHIELDS = ("", "petm", "certified-gains")
COORDINATIONS = ("independent", "synchronous")
BACKENDS = ("batched", "supersuit")
REWARD_TRANSFORMS = ("none", "symlog")


@dataclass
class Args:
    """Shared-policy PPO on the PETIC ParallelEnv."""

    action_mode: str = field(default="trigger", metadata={"help": "trigger | threshold | gain"})
    algo: str = field(default="ppo", metadata={"help": "ppo (the only algorithm of this script)"})
    coordination: str = field(default="independent", metadata={"help": "independent | synchronous"})
    scenario: str = field(default="uav_ugv", metadata={"help": "built-in scenario or a scenario file"})
    task: str = field(default="", metadata={"help": "task of the suite (`petic tasks`, e.g. fleet-128): its scenario "
                                            "and arguments, the options given here replacing them; '' : --scenario"})
    controller: str = field(default="", metadata={"help": "reference preset (default: certified, else the first)"})
    horizon: float = field(default=0.0, metadata={"help": "episode length in seconds (0: the scenario's)"})
    communication_weight: float = field(default=0.01, metadata={"help": "w_c, cost per message"})
    tracking_weight: float = field(default=1.0, metadata={"help": "w_y"})
    effort_weight: float = field(default=0.0, metadata={"help": "w_u"})
    team_reward: bool = field(default=True, metadata={"help": "every follower gets the team's reward"})
    reward: str = field(default="integrated", metadata={"help": "tracking cost of the env's reward: integrated | log"})
    terminal_weight: float = field(default=0.0, metadata={"help": "w_T, the last step's ln-decay term"})
    shield: str = field(default="", metadata={"help": "safe mode: '' (none) | petm (trigger) | certified-gains (gain); "
                                              "needs --coordination synchronous"})
    ent_coef: float = field(default=0.0, metadata={"help": "PPO entropy bonus"})
    shield_threshold: float = field(default=0.0, metadata={"help": "psi-bar of the safe modes' PETM (0: the env's "
                                                          "default, the margin shared equally)"})
    shield_decay_rate: float = field(default=0.0, metadata={"help": "gamma_s of the safe modes' PETM (0: the "
                                                           "env's default)"})
    action_rescale: bool = field(default=False, metadata={"help": "threshold and gain modes: the policy acts in "
                                                         "[-1, 1], mapped onto the env's box (SB3's advice)"})
    reward_transform: str = field(default="none", metadata={"help": "learning signal: none (the env's reward) | symlog (squash the heavy-tailed "
                                                             "tracking cost)"})
    total_timesteps: int = field(default=200_000, metadata={"help": "agent-steps over all slots"})
    num_envs: int = field(default=8, metadata={"help": "parallel environments (x N follower slots)"})
    backend: str = field(default="batched", metadata={"help": "batched | supersuit"})
    n_steps: int = field(default=128, metadata={"help": "PPO rollout length per slot"})
    learning_rate: float = field(default=3e-4, metadata={"help": "optimizer step size"})
    gamma: float = field(default=0.99, metadata={"help": "discount factor"})
    seed: int = field(default=1, metadata={"help": "seed of torch, numpy and the envs"})
    run_dir: str = field(default="runs", metadata={"help": "parent folder of the run folder"})
    run_name: str = field(default="", metadata={"help": "run folder name (default: derived, seed included)"})
    checkpoint_freq: int = field(default=50_000, metadata={"help": "timesteps between checkpoints"})
    resume: bool = field(default=False, metadata={"help": "continue from the run's latest checkpoint"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})

    def __post_init__(self) -> None:
        check_choice(self.action_mode, "action_mode", ACTION_MODES)
        check_choice(self.algo, "algo", ("ppo",))
        check_choice(self.coordination, "coordination", COORDINATIONS)
        check_choice(self.backend, "backend", BACKENDS)
        check_choice(self.reward_transform, "reward_transform", REWARD_TRANSFORMS)
        check_choice(self.reward, "reward", REWARDS)
        check_choice(self.shield, "shield", SHIELDS)
        if self.shield and self.coordination != "synchronous":
            raise ConfigError("shield", "the safe modes need --coordination synchronous (full jumps only)")
        check_task(self.task, self.scenario)
        check_training(self)
        if not isinstance(self.action_rescale, bool):
            raise ConfigError("action_rescale", f"expected a bool, got {self.action_rescale!r}")
        if self.action_rescale and self.action_mode not in ("threshold", "gain"):
            raise ConfigError("action_rescale", f"expected --action-mode threshold or gain, got {self.action_mode}")


def env_kwargs(args: Args) -> dict[str, Any]:
    """The env arguments of the run (also written to ``run.json``): ``task`` (``--task``) or ``scenario``, and the
    options of the run (they replace a task's own values)."""
    where = {"task": args.task} if args.task else {"scenario": args.scenario}
    return {**where, "action_mode": args.action_mode, "coordination": args.coordination,
            "communication_weight": args.communication_weight, "tracking_weight": args.tracking_weight,
            "effort_weight": args.effort_weight, "team_reward": args.team_reward, **env_options(args)}


def make_vec_env(args: Args) -> Any:
    if args.backend == "batched":
        from petic_env.envs.agent_vector import make_sb3_agent_vec_env

        return make_sb3_agent_vec_env(args.num_envs, **env_kwargs(args))
    if args.backend == "supersuit":
        import supersuit as ss

        from petic_env.envs import parallel_env

        venv = ss.pettingzoo_env_to_vec_env_v1(parallel_env(**env_kwargs(args)))
        return ss.concat_vec_envs_v1(venv, args.num_envs, num_cpus=0, base_class="stable_baselines3")
    raise ConfigError("backend", f"expected one of {', '.join(BACKENDS)}, got {args.backend!r}")


@with_output_session
def train(args: Args) -> Path:
    """Train and return the run folder."""
    # ---- seeding first
    from stable_baselines3.common.utils import set_random_seed

    set_random_seed(args.seed)
    run_name = args.run_name or f"ppo_shared_{args.action_mode}_{run_label(args)}_s{args.seed}"
    run_dir = Path(args.run_dir) / run_name

    # ---- environments (they check scenario, controller and weights before the run folder exists)
    check_episode(resolved_kwargs(env_kwargs(args)))
    env = base_env = make_vec_env(args)

    def seed_env(seed: int) -> None:  # the env itself, under any wrapper added below
        if args.backend == "supersuit":
            base_env.venv.reset(seed=seed)  # SuperSuit seeds at reset; later resets continue each env's stream
        else:
            base_env.seed(seed)

    seed_env(args.seed)
    from petic_env.envs.core import EnvConfig, PeticCore

    probe = PeticCore(EnvConfig.from_kwargs(env_kwargs(args)), 1)
    rescale = {}
    if args.action_rescale:
        from train.common import action_box, rescale_actions_vec_env

        rescale = {"action_rescale": action_box(env)}
        env = rescale_actions_vec_env(env)
    run_dir = prepare_run_dir(run_dir, "--run-dir")  # created and locked
    write_run_info(run_dir, args, kind="shared", view=args.action_mode,
                   num_agents=probe.N, obs_dim=probe.obs_dim, reference=probe.controller.name, env_kwargs=env_kwargs(args),
                   **rescale)

    # ---- model
    import stable_baselines3 as sb3

    def make_model(env: Any) -> Any:
        return sb3.PPO("MlpPolicy", env, n_steps=args.n_steps, batch_size=min(512, args.n_steps * env.num_envs),
                       learning_rate=args.learning_rate, ent_coef=args.ent_coef, gamma=args.gamma, device="cpu",
                       # SuperSuit's VecEnv has no seed(); torch/numpy were seeded at the top
                       seed=None if args.backend == "supersuit" else args.seed,
                       tensorboard_log=str(run_dir / "tb"), verbose=0)

    t0 = time.perf_counter()
    try:
        learn_with_checkpoints(make_model, "ppo", env, run_dir, args.total_timesteps, args.checkpoint_freq,
                               args.resume, progress=args.progress, gamma=args.gamma,
                               reward_transform=args.reward_transform,
                               seed=args.seed, seed_env=seed_env)
    finally:
        env.close()
    print(f"trained {run_name} in {time.perf_counter() - t0:.1f} s -> {run_dir / 'model.zip'}")
    return run_dir


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m train.ppo_shared``: the exit code (2: a usage error, 130: interrupted, resume with --resume)."""
    def run() -> int:
        train(parse(Args, argv))
        return 0

    return run_command(run, "python -m train.ppo_shared")


if __name__ == "__main__":
    raise SystemExit(main())
