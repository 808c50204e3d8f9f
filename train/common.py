"""Shared pieces of the training scripts: run folders, checkpoints and resume, loading policies.

A run folder ``runs/<run_name>/`` holds ``run.json`` (the arguments and what
the policy acts on), TensorBoard logs in ``tb/``, periodic checkpoints in
``checkpoints/`` and the final ``model.zip``. :func:`load_policy` turns a run
folder back into an object with ``compute_action(obs)``, like the analytic
policies in :mod:`agents`.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from petic_env.errors import ConfigError

__all__ = ["LearnedPolicy", "latest_checkpoint", "learn_with_checkpoints", "load_policy", "run_info", "run_view",
           "symlog", "write_run_info"]


def symlog(x: np.ndarray) -> np.ndarray:
    """:math:`\\mathrm{sign}(x)\\log(1 + |x|)`: squashes the observations' heavy tails
    (:math:`W` ratios and states of badly controlled paths span many decades)."""
    return np.sign(x) * np.log1p(np.abs(x))


def _symlog_vec_env(venv: Any, reward_transform: str = "none") -> Any:
    """SB3 ``VecEnvWrapper`` applying :func:`symlog` to observations (and terminal observations),
    and to rewards when ``reward_transform == "symlog"`` (a learning signal only: the env's
    reward, which evaluations report, is unchanged)."""
    from stable_baselines3.common.vec_env import VecEnvWrapper

    if reward_transform not in ("none", "symlog"):
        raise ConfigError("reward_transform", f"expected 'none' or 'symlog', got {reward_transform!r}")

    class SymlogObs(VecEnvWrapper):
        def reset(self) -> np.ndarray:
            return symlog(self.venv.reset()).astype(np.float32)

        def step_wait(self):  # noqa: ANN202
            obs, rew, done, infos = self.venv.step_wait()
            for info in infos:
                if "terminal_observation" in info:
                    info["terminal_observation"] = symlog(info["terminal_observation"]).astype(np.float32)
            if reward_transform == "symlog":
                rew = symlog(rew).astype(np.float32)
            return symlog(obs).astype(np.float32), rew, done, infos

    return SymlogObs(venv)

ALGOS = {"ppo": "PPO", "sac": "SAC"}


def _algo_class(name: str) -> Any:
    import stable_baselines3 as sb3

    if name not in ALGOS:
        raise ConfigError("algo", f"expected one of {sorted(ALGOS)}, got {name!r}")
    return getattr(sb3, ALGOS[name])


def write_run_info(run_dir: Path, args: Any, **extra: Any) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    info = {"args": dataclasses.asdict(args), "obs_transform": "symlog", **extra}
    (run_dir / "run.json").write_text(json.dumps(info, indent=1, default=str))


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The checkpoint with the most timesteps in ``run_dir/checkpoints`` (``None`` if there is none)."""
    ckpts = list((run_dir / "checkpoints").glob("*_steps.zip"))
    if not ckpts:
        return None
    return max(ckpts, key=lambda p: int(re.findall(r"(\d+)_steps", p.name)[-1]))


def learn_with_checkpoints(make_model: Any, algo: str, env: Any, run_dir: Path, total_timesteps: int,
                           checkpoint_freq: int, resume: bool, progress: bool = True,
                           gamma: float = 0.99, reward_transform: str = "none") -> Any:
    """Train with periodic checkpoints; resume from the latest; Ctrl-C saves one and re-raises.

    The environment is wrapped for learning, outside the env itself: observations
    through :func:`symlog`, rewards scaled by SB3's ``VecNormalize`` (running
    return statistics, saved with every checkpoint and restored on resume).

    Parameters
    ----------
    make_model
        ``(env) -> model`` for a fresh run.
    checkpoint_freq
        Environment timesteps between checkpoints (over all parallel envs).
    """
    from stable_baselines3.common.callbacks import CheckpointCallback
    from stable_baselines3.common.vec_env import VecNormalize

    cls = _algo_class(algo)
    ckpt = latest_checkpoint(run_dir) if resume else None
    env = _symlog_vec_env(env, reward_transform)
    stats = None if ckpt is None else ckpt.with_name(ckpt.name.replace("model_", "model_vecnormalize_")
                                                      .replace(".zip", ".pkl"))
    if stats is not None and stats.exists():
        env = VecNormalize.load(str(stats), env)
    else:
        env = VecNormalize(env, norm_obs=False, norm_reward=True, gamma=gamma)
    if ckpt is not None:
        model = cls.load(ckpt, env=env, tensorboard_log=str(run_dir / "tb"))
        print(f"resuming from {ckpt} ({model.num_timesteps} timesteps done)")
    else:
        model = make_model(env)
    remaining = total_timesteps - model.num_timesteps
    if remaining <= 0:
        print(f"nothing to do: {model.num_timesteps} >= {total_timesteps} timesteps")
        model.save(run_dir / "model.zip")
        return model
    callback = CheckpointCallback(save_freq=max(1, checkpoint_freq // env.num_envs),
                                  save_path=str(run_dir / "checkpoints"), name_prefix="model",
                                  save_vecnormalize=True)
    try:
        model.learn(total_timesteps=remaining, callback=callback, reset_num_timesteps=ckpt is None,
                    progress_bar=progress, tb_log_name="run")
    except KeyboardInterrupt:
        path = run_dir / "checkpoints" / f"model_{model.num_timesteps}_steps.zip"
        model.save(path)
        env.save(str(run_dir / "checkpoints" / f"model_vecnormalize_{model.num_timesteps}_steps.pkl"))
        print(f"\ninterrupted: saved {path}; rerun with --resume to continue")
        raise
    model.save(run_dir / "model.zip")
    env.save(str(run_dir / "vecnormalize.pkl"))
    return model


class LearnedPolicy:
    """A trained SB3 policy behind the same ``compute_action(obs)`` as :mod:`agents`.

    ``kind="central"`` acts on a Gymnasium view's state (``(..., N*obs_dim + 1)``);
    ``kind="shared"`` acts per follower on ``(..., obs_dim)`` observations, and
    also takes a dict ``{agent: obs}`` or a centralised state (split into agents).
    """

    def __init__(self, model: Any, kind: str, view: str, num_agents: int, obs_dim: int,
                 name: str = "learned", obs_transform: str = "symlog", deterministic: bool = True) -> None:
        self.model, self.kind, self.view = model, kind, view
        self.num_agents, self.obs_dim, self.name = num_agents, obs_dim, name
        self.obs_transform = obs_transform
        self.deterministic = deterministic

    def seed(self, seed: int) -> None:
        """Seed the sampling of a stochastic policy (``deterministic=False``): torch's generator."""
        import torch

        torch.manual_seed(int(seed))

    def _predict(self, x: np.ndarray) -> np.ndarray:
        if self.obs_transform == "symlog":
            x = symlog(x)
        act, _ = self.model.predict(np.asarray(x, dtype=np.float32), deterministic=self.deterministic)
        return act

    def compute_action(self, obs: Any) -> Any:
        N, d = self.num_agents, self.obs_dim
        if isinstance(obs, dict):
            if self.kind != "shared":
                raise ConfigError("obs", "a centralised policy acts on the view's state, not per-agent dicts")
            names = list(obs)
            acts = self._predict(np.stack([obs[a] for a in names]))
            box = self.view in ("threshold", "gain")
            return {a: (np.asarray(acts[k], np.float32).reshape(1) if box else int(acts[k]))
                    for k, a in enumerate(names)}
        x = np.asarray(obs, dtype=np.float32)
        if self.kind == "central":
            return self._predict(x)
        if x.shape[-1] == N * d + 1:  # centralised state -> rows -> per-agent actions
            rows = x[..., :N * d].reshape(-1, d)
            acts = self._predict(rows)
            acts = np.asarray(acts).reshape(*x.shape[:-1], N)
            return acts.astype(np.int8) if self.view in ("trigger", "agent_trigger") else acts.astype(np.float32)
        return self._predict(x)


def run_info(run_dir: str | Path) -> dict[str, Any]:
    """The ``run.json`` of a training run folder (SB3 or RLlib)."""
    info_path = Path(run_dir) / "run.json"
    if not info_path.exists():
        raise ConfigError("run_dir", f"no run.json in {run_dir}: not a training run folder")
    return json.loads(info_path.read_text())


def run_view(run_dir: str | Path) -> str:
    """The Gymnasium view a trained policy is evaluated on (its centralised-state format)."""
    info = run_info(run_dir)
    if info.get("kind") == "central":
        return info["view"]
    if info.get("kind") == "rllib":
        return info["view"]
    return "agent_trigger" if info["view"] == "trigger" else info["view"]


def load_policy(run_dir: str | Path, checkpoint: str | Path | None = None,
                deterministic: bool = True) -> LearnedPolicy:
    """Load a trained policy from its run folder (``model.zip``, or ``checkpoint``).

    ``deterministic=False`` samples actions from the policy's distribution (as in
    training); call :meth:`LearnedPolicy.seed` for reproducible samples. For
    Bernoulli triggers the deterministic mode (fire iff :math:`p > 1/2`) can be a
    very different controller from the trained stochastic one.
    """
    run_dir = Path(run_dir)
    info = run_info(run_dir)
    if info.get("kind") == "rllib":  # train/rllib_ppo.py runs: RLlib's own checkpoints
        from train.rllib_policy import load_rllib_policy

        return load_rllib_policy(checkpoint or run_dir)  # type: ignore[return-value]
    path = Path(checkpoint) if checkpoint else run_dir / "model.zip"
    if not path.exists():
        raise ConfigError("checkpoint", f"{path} does not exist (is the run finished? try --resume)")
    model = _algo_class(info["args"]["algo"]).load(path, device="cpu")
    return LearnedPolicy(model, info["kind"], info["view"], info["num_agents"], info["obs_dim"],
                         name=run_dir.name, obs_transform=info.get("obs_transform", "none"),
                         deterministic=deterministic)
