"""skrl's multi-agent IPPO and MAPPO on the PETIC ParallelEnv (the suite's ``ippo-threshold`` and
``mappo-threshold``).

Each follower has its own Gaussian policy (one hidden layer) choosing its own action from its own
observation; its value net reads its own observation (IPPO) or the ParallelEnv's global ``state()`` (MAPPO:
a centralised critic per agent). The models are :func:`petic_env.integrations.skrl.build_agent`'s, the env
:func:`petic_env.integrations.skrl.make_parallel_env`'s learning view (as for the SB3 scripts, outside the env
itself): observations and state through ``symlog``, Box actions in :math:`[-1, 1]` mapped onto the env's box (a
Gaussian policy's initial mean is the box's middle), every follower getting the team's reward
(``--team-reward``) and values through skrl's ``RunningStandardScaler`` (the returns span decades). The skrl
PettingZoo wrapper steps one env, so ``--total-timesteps`` counts env steps (each moves every follower), as for
``train/ppo.py``'s central controller.

Run folder (``train/common.py``'s conventions): ``run.json`` (``kind: "skrl"``, ``algorithm``, the view, agents,
observation size, action box, hidden units, env arguments), ``learning_curve.csv``, ``checkpoints/agent_<n>_steps.pt``
(skrl's ``agent.save``: every agent's policy, value net, Adam optimizer state and value scaler) and, written last,
``agent.pt`` (the run is finished). Training runs in segments of ``--checkpoint-freq`` env steps (rounded up to
whole rollouts of ``--rollouts`` steps, so a segment ends with an update and an empty rollout memory); each segment
starts from a freshly reset env and from generators (torch, numpy, Python, the env's noise) seeded by
``segment_seed(seed, segment)``, and ends with a checkpoint. ``--resume`` loads the latest whole checkpoint
(skrl's ``agent.load``: the models, the optimizer state and the value scaler all come back, so nothing restarts
but skrl's rollout counter, which is 0 at a segment's end anyway) and goes on from its step count; a run whose
checkpoint already has ``--total-timesteps`` steps is not trained again. :func:`train.common.load_policy` turns
the folder into a policy whose deterministic action is each follower's Gaussian mean clipped to the action box
(the deployed thresholds).

    python -m train.skrl_marl --algorithm mappo --task paper --total-timesteps 50000 --seed 1
    python -m train.skrl_marl --algorithm ippo --task noisy --communication-weight 0.025 --resume
"""

from __future__ import annotations

import math
import random
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from petic_env.errors import ConfigError, check_choice, check_int
from petic_env.safeio import atomic_path, remove_stale_temporaries, run_command, with_output_session
from train.args import check_episode, check_horizon, check_run, check_weights, env_options, parse
from train.common import TrainingInterrupted, prepare_run_dir, segment_seed, write_learning_curve, write_run_info
from train.ppo import check_task, resolved_kwargs

ALGORITHMS = ("ippo", "mappo")
ACTION_MODES = ("threshold", "gain")
#: the finished run's agent (written last)
FINAL = "agent.pt"
_CKPT_RE = re.compile(r"^agent_(\d+)_steps\.pt$")


@dataclass
class Args:
    """skrl multi-agent IPPO / MAPPO on the PETIC ParallelEnv (one policy per follower)."""

    algorithm: str = field(default="mappo", metadata={"help": "ippo (each value net reads its agent's observation) | "
                                                              "mappo (centralised critics of the global state())"})
    task: str = field(default="paper", metadata={"help": "task of the suite (`petic tasks`): its scenario and "
                                                         "arguments, the options given here replacing them"})
    action_mode: str = field(default="threshold", metadata={"help": "threshold (each follower's psi_i) | gain"})
    controller: str = field(default="", metadata={"help": "reference preset (default: the task's)"})
    horizon: float = field(default=0.0, metadata={"help": "episode length in seconds (0: the task's)"})
    communication_weight: float = field(default=0.01, metadata={"help": "w_c, cost per message"})
    tracking_weight: float = field(default=1.0, metadata={"help": "w_y"})
    effort_weight: float = field(default=0.0, metadata={"help": "w_u"})
    team_reward: bool = field(default=True, metadata={"help": "every follower gets the team's reward"})
    total_timesteps: int = field(default=50_000, metadata={"help": "env steps (each moves every follower)"})
    rollouts: int = field(default=256, metadata={"help": "PPO rollout length (env steps per update)"})
    learning_epochs: int = field(default=8, metadata={"help": "PPO epochs per rollout"})
    mini_batches: int = field(default=4, metadata={"help": "mini-batches per epoch"})
    hidden: int = field(default=64, metadata={"help": "tanh units of the policies' and value nets' hidden layer"})
    learning_rate: float = field(default=3e-4, metadata={"help": "Adam step size"})
    gamma: float = field(default=0.99, metadata={"help": "discount factor"})
    seed: int = field(default=1, metadata={"help": "seed of torch, numpy, Python and the env"})
    run_dir: str = field(default="runs", metadata={"help": "parent folder of the run folder"})
    run_name: str = field(default="", metadata={"help": "run folder name (default: derived, seed included)"})
    checkpoint_freq: int = field(default=10_000, metadata={"help": "env steps between checkpoints (rounded up to "
                                                                   "whole rollouts)"})
    resume: bool = field(default=False, metadata={"help": "continue from the run's latest checkpoint"})
    progress: bool = field(default=True, metadata={"help": "show skrl's progress bar"})

    def __post_init__(self) -> None:
        check_choice(self.algorithm, "algorithm", ALGORITHMS)
        check_choice(self.action_mode, "action_mode", ACTION_MODES)
        if not self.task:
            raise ConfigError("task", "expected a task name (`petic tasks`), got ''")
        check_task(self.task, "uav_ugv")
        check_horizon(self.horizon)
        check_weights(self, "communication_weight", "tracking_weight", "effort_weight")
        for name in ("team_reward", "resume", "progress"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(name, f"expected a bool, got {getattr(self, name)!r}")
        check_int(self.total_timesteps, "total_timesteps", 1)
        check_int(self.rollouts, "rollouts", 2)
        check_int(self.learning_epochs, "learning_epochs", 1)
        check_int(self.mini_batches, "mini_batches", 1)
        if self.mini_batches > self.rollouts:
            raise ConfigError("mini_batches", f"expected at most --rollouts ({self.rollouts}), got {self.mini_batches}")
        check_int(self.hidden, "hidden", 1)
        check_run(self)


def env_kwargs(args: Args) -> dict[str, Any]:
    """The env arguments of the run (also written to ``run.json``): the task and the options of the run."""
    return {"task": args.task, "action_mode": args.action_mode, "communication_weight": args.communication_weight,
            "tracking_weight": args.tracking_weight, "effort_weight": args.effort_weight,
            "team_reward": args.team_reward, **env_options(args)}


def checkpoint_path(run_dir: Path, timesteps: int) -> Path:
    return run_dir / "checkpoints" / f"agent_{int(timesteps)}_steps.pt"


def latest_checkpoint(run_dir: Path) -> tuple[int, Path] | None:
    """``(timesteps, path)`` of the checkpoint with the most steps in ``run_dir/checkpoints`` that reads back
    (a damaged one is moved aside, ``.damaged``, with a message); ``None`` if there is none."""
    import torch

    found = []
    for p in (Path(run_dir) / "checkpoints").glob("agent_*_steps.pt"):
        m = _CKPT_RE.match(p.name)
        if m:
            found.append((int(m.group(1)), p))
    for n, p in sorted(found, reverse=True):
        try:
            data = torch.load(p, map_location="cpu", weights_only=False)
            if isinstance(data, dict) and data:
                return n, p
        except Exception:  # noqa: BLE001 - any unreadable file is a damaged checkpoint
            pass
        aside = p.with_name(p.name + ".damaged")
        p.replace(aside)
        print(f"checkpoint {p} is damaged or incomplete; moved it to {aside.name}")
    return None


def _save_agent(agent: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        agent.save(str(tmp))


def _seed_all(seed: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed % 2 ** 32)  # noqa: NPY002 - the global generator, as SB3's set_random_seed seeds it
    torch.manual_seed(seed)


@with_output_session
def train(args: Args) -> Path:
    """Train (or resume) and return the run folder."""
    # ---- seeding first
    import torch

    _seed_all(args.seed)
    run_name = args.run_name or f"{args.algorithm}_{args.action_mode}_{args.task}_s{args.seed}"
    run_dir = Path(args.run_dir) / run_name

    # ---- environment (it checks the task, controller and weights before the run folder exists)
    kw = env_kwargs(args)
    check_episode(resolved_kwargs(kw))
    try:
        from skrl.trainers.torch import SequentialTrainer
    except ImportError as exc:
        raise ConfigError("algorithm", f"{args.algorithm} needs skrl ({exc}); expected the [skrl] extra "
                          "(pip install -e '.[skrl]')") from None

    from petic_env.integrations.skrl import build_agent, make_parallel_env

    env = make_parallel_env(symlog=True, action_rescale=True, **kw)
    view = env._env  # the LearningView: episode returns, steps, the env's boxes
    agents = list(env.possible_agents)
    obs_dim = int(env.observation_spaces[agents[0]].shape[0])
    low = [float(v) for a in agents for v in view.boxes[a][0].ravel()]
    high = [float(v) for a in agents for v in view.boxes[a][1].ravel()]
    run_dir = prepare_run_dir(run_dir, "--run-dir")  # created and locked
    for folder in (run_dir, run_dir / "checkpoints"):  # what a kill -9 left half-written
        if folder.is_dir():
            remove_stale_temporaries(folder)
    write_run_info(run_dir, args, kind="skrl", algorithm=args.algorithm, view=args.action_mode,
                   num_agents=len(agents), obs_dim=obs_dim, agents=agents, hidden=args.hidden,
                   reference=view.env.core.controller.name, env_kwargs=kw,
                   action_rescale={"low": low, "high": high})

    # ---- agent
    dev = torch.device("cpu")
    env._device = dev  # the models and memories live where the run is loaded back: the CPU
    agent, _ = build_agent(args.algorithm, env, hidden=args.hidden, rollouts=args.rollouts,
                           learning_epochs=args.learning_epochs, mini_batches=args.mini_batches,
                           discount_factor=args.gamma, learning_rate=args.learning_rate, scale_values=True,
                           directory=str(run_dir / "skrl"))
    done = 0
    last = None
    ckpt = latest_checkpoint(run_dir) if args.resume else None
    if ckpt is not None:
        done, last = ckpt
        agent.load(str(last))
        print(f"resuming from {last} ({done} timesteps done)")
    segment = max(args.rollouts, math.ceil(args.checkpoint_freq / args.rollouts) * args.rollouts)
    t0 = time.perf_counter()
    if done >= args.total_timesteps:
        print(f"nothing to do: {done} >= {args.total_timesteps} timesteps")
    else:
        trainer = SequentialTrainer(env=env, agents=agent, cfg={"timesteps": segment, "headless": True,
                                                                "disable_progressbar": not args.progress,
                                                                "close_environment_at_exit": False})
        try:
            while done < args.total_timesteps:
                k = done // segment
                steps = min((k + 1) * segment, args.total_timesteps) - done
                s = segment_seed(args.seed, k)
                _seed_all(s)
                env._seed = s  # skrl's PettingZoo wrapper seeds its next reset with it (the segment's first)
                view.timesteps, view.episodes = done, []
                trainer.cfg.timesteps = steps
                trainer.train()
                write_learning_curve(run_dir, done, view.episodes)  # before the checkpoint, as train/common.py
                done += steps
                last = checkpoint_path(run_dir, done)
                _save_agent(agent, last)
        except KeyboardInterrupt:
            raise TrainingInterrupted(run_dir, done, last) from None
    _save_agent(agent, run_dir / FINAL)  # last: marks the run finished
    env.close()
    print(f"trained {run_name} in {time.perf_counter() - t0:.1f} s -> {run_dir / FINAL}")
    return run_dir


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m train.skrl_marl``: the exit code (2: a usage error, 130: interrupted, resume with --resume)."""
    def run() -> int:
        train(parse(Args, argv))
        return 0

    return run_command(run, "python -m train.skrl_marl")


if __name__ == "__main__":
    raise SystemExit(main())
