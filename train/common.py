"""Shared pieces of the training scripts: run folders, checkpoints and resume, loading policies.

A run folder ``runs/<run_name>/`` holds ``run.json`` (the arguments and what
the policy acts on), TensorBoard logs in ``tb/``, periodic checkpoints in
``checkpoints/`` and the final ``model.zip``. :func:`load_policy` turns a run
folder back into an object with ``compute_action(obs)``, like the analytic
policies in :mod:`agents`.

Every file of a run folder is written atomically (a temporary file renamed over
the target), so a ``kill -9`` at any moment leaves whole files only, and
``model.zip`` is written last: its presence means the run is finished (``train/skrl_marl.py``'s runs write
``agent.pt`` last instead, and :func:`load_policy` gives a :class:`SkrlPolicy` for them: :func:`run_finished`).
Training runs in *segments* of ``checkpoint_freq`` timesteps (rounded up to
whole rollouts); each segment starts from freshly reset environments and from
random generators seeded by ``(seed, segment)``, and ends with a checkpoint. A
resumed run therefore computes exactly what the uninterrupted run computes
(bit for bit on the same machine and thread count): Ctrl-C or a kill loses at
most the segment in progress.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from petic_env.errors import ConfigError, Interrupted
from petic_env.safeio import (
    atomic_path,
    atomic_write_text,
    lock_output_dir,
    prepare_output_dir,
    remove_stale_temporaries,
)

__all__ = ["EpisodeLog", "LearnedPolicy", "SkrlPolicy", "TrainingInterrupted", "run_finished", "read_learning_curve", "write_learning_curve", "latest_checkpoint", "learn_with_checkpoints", "load_policy",
           "prepare_run_dir", "run_env_kwargs", "run_info", "run_view", "segment_seed", "symlog", "write_run_info", "SAFE_KEYS"]

#: env arguments that change what a trained policy's actions do (the safe modes): a run is evaluated with its own
SAFE_KEYS = ("shield", "shield_threshold", "shield_decay_rate", "psi_bounds")


class TrainingInterrupted(Interrupted):
    """Ctrl-C during :func:`learn_with_checkpoints`: how far it got and the checkpoint a resume starts from."""

    def __init__(self, run_dir: Path, timesteps: int, checkpoint: Path | None) -> None:
        self.run_dir, self.timesteps, self.checkpoint = run_dir, timesteps, checkpoint
        kept = (f"the last checkpoint, {checkpoint.name}, is kept" if checkpoint is not None
                else "no checkpoint was reached yet")
        super().__init__(f"training of {run_dir} stopped at {timesteps} timesteps; {kept}; rerun the same "
                         "command with --resume to continue (the result equals an uninterrupted run)")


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

def rescale_actions_vec_env(venv: Any) -> Any:
    """SB3 ``VecEnvWrapper`` whose Box action space is :math:`[-1, 1]^d`: the policy's action :math:`a` reaches the
    env as :math:`\\ell + (\\mathrm{clip}(a, -1, 1) + 1)(h - \\ell)/2` for the env's box :math:`[\\ell, h]` (SB3's
    advice for Box actions: a Gaussian policy starts at mean 0, which for the threshold views' :math:`[1, 2]`
    would clip most early actions to the box's edge). :func:`action_box` gives the box to record, and
    :class:`LearnedPolicy` maps its actions back the same way.

    Raises
    ------
    ConfigError
        Naming ``action_rescale`` when the action space is not a bounded Box.
    """
    from gymnasium import spaces
    from stable_baselines3.common.vec_env import VecEnvWrapper

    box = venv.action_space
    if not isinstance(box, spaces.Box) or not (np.all(np.isfinite(box.low)) and np.all(np.isfinite(box.high))):
        raise ConfigError("action_rescale", f"expected a view with bounded Box actions (threshold, gain), got {box}")
    low, high = np.asarray(box.low, np.float64), np.asarray(box.high, np.float64)

    class RescaleActions(VecEnvWrapper):
        def __init__(self, v: Any) -> None:
            super().__init__(v, action_space=spaces.Box(-1.0, 1.0, box.shape, np.float32))

        def reset(self) -> np.ndarray:
            return self.venv.reset()

        def step_async(self, actions: np.ndarray) -> None:
            self.venv.step_async(to_box(actions, low, high).astype(box.dtype))

        def step_wait(self):  # noqa: ANN202
            return self.venv.step_wait()

    return RescaleActions(venv)


def to_box(actions: np.ndarray, low: Any, high: Any) -> np.ndarray:
    """:math:`[-1, 1] \\to [\\ell, h]`: :math:`\\ell + (\\mathrm{clip}(a, -1, 1) + 1)(h - \\ell)/2`
    (:func:`rescale_actions_vec_env`)."""
    lo, hi = np.asarray(low, np.float64), np.asarray(high, np.float64)
    a = np.clip(np.asarray(actions, np.float64), -1.0, 1.0)
    return np.clip(lo + (a + 1.0) * 0.5 * (hi - lo), lo, hi)


def action_box(venv: Any) -> dict[str, list[float]]:
    """The env's Box ``{"low": [...], "high": [...]}`` (as ``run.json`` records it for :class:`LearnedPolicy`)."""
    box = venv.action_space
    return {"low": np.asarray(box.low, float).ravel().tolist(), "high": np.asarray(box.high, float).ravel().tolist()}


ALGOS = {"ppo": "PPO", "sac": "SAC"}


def _algo_class(name: str) -> Any:
    import stable_baselines3 as sb3

    if name not in ALGOS:
        raise ConfigError("algo", f"expected one of {sorted(ALGOS)}, got {name!r}")
    return getattr(sb3, ALGOS[name])


def prepare_run_dir(run_dir: str | Path, field: str = "--run-dir") -> Path:
    """Create the run folder and take its lock (:func:`petic_env.safeio.lock_output_dir`) before anything is
    written: a second training run into the same folder is refused (``FIELD: DIR is in use by another petic run
    (pid N)``), and the temporaries a killed run left in it and in ``checkpoints/`` are removed.

    Parameters
    ----------
    run_dir
        The run folder.
    field
        The argument it came from, named in the errors.

    Returns
    -------
    pathlib.Path
        The run folder.
    """
    run_dir = prepare_output_dir(run_dir, field)
    return lock_output_dir(run_dir, field, subfolders=("checkpoints",))


def write_run_info(run_dir: Path, args: Any, **extra: Any) -> None:
    """``run_dir/run.json``: the arguments and what the policy acts on (written atomically)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    info = {"args": dataclasses.asdict(args), "obs_transform": "symlog", **extra}
    atomic_write_text(run_dir / "run.json", json.dumps(info, indent=1, default=str))


_CKPT_RE = re.compile(r"^model_(\d+)_steps\.zip$")


def _stats_path(ckpt: Path) -> Path:
    return ckpt.with_name(ckpt.name.replace("model_", "model_vecnormalize_").replace(".zip", ".pkl"))


def _buffer_path(ckpt: Path) -> Path:
    return ckpt.with_name(ckpt.name.replace("model_", "model_replay_buffer_").replace(".zip", ".pkl"))


def _zip_ok(path: Path) -> bool:
    try:
        with zipfile.ZipFile(path) as zf:
            return zf.testzip() is None
    except (OSError, zipfile.BadZipFile, EOFError, ValueError):
        return False


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The whole checkpoint with the most timesteps in ``run_dir/checkpoints`` (``None`` if there is none).

    A checkpoint is whole when its ``model_<n>_steps.zip`` reads as a zip file and its
    ``VecNormalize`` statistics are there; a damaged one is moved aside (``.damaged``) with a message.
    """
    found = []
    for p in (Path(run_dir) / "checkpoints").glob("model_*_steps.zip"):
        m = _CKPT_RE.match(p.name)
        if m:
            found.append((int(m.group(1)), p))
    for _, p in sorted(found, reverse=True):
        if _zip_ok(p) and _stats_path(p).exists():
            return p
        aside = p.with_name(p.name + ".damaged")
        p.replace(aside)
        print(f"checkpoint {p} is damaged or incomplete; moved it to {aside.name}")
    return None


def segment_seed(seed: int, segment: int) -> int:
    """The seed of training segment ``segment`` of a run seeded ``seed`` (``SeedSequence([seed, segment])``)."""
    return int(np.random.SeedSequence([int(seed), int(segment)]).generate_state(1)[0])


def _save_model(model: Any, path: Path) -> None:
    with atomic_path(path) as tmp:
        model.save(tmp)


def _save_checkpoint(model: Any, env: Any, run_dir: Path) -> Path:
    """``checkpoints/model_<n>_steps.zip`` with its ``VecNormalize`` statistics (and replay buffer), each
    written atomically, the zip last (it marks the checkpoint whole)."""
    folder = run_dir / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"model_{model.num_timesteps}_steps.zip"
    with atomic_path(_stats_path(path)) as tmp:
        env.save(str(tmp))
    if hasattr(model, "save_replay_buffer") and getattr(model, "replay_buffer", None) is not None:
        with atomic_path(_buffer_path(path)) as tmp:
            model.save_replay_buffer(tmp)
    _save_model(model, path)
    return path


def _load_model(cls: Any, path: Path, **kwargs: Any) -> Any:
    try:
        return cls.load(path, **kwargs)
    except (zipfile.BadZipFile, EOFError, KeyError, ValueError, RuntimeError, OSError) as exc:
        raise ConfigError("checkpoint", f"{path} is not a readable {cls.__name__} model "
                          f"({type(exc).__name__}: {exc})"[:300]) from None


def learn_with_checkpoints(make_model: Any, algo: str, env: Any, run_dir: Path, total_timesteps: int,
                           checkpoint_freq: int, resume: bool, progress: bool = True,
                           gamma: float = 0.99, reward_transform: str = "none", seed: int = 0,
                           seed_env: Callable[[int], None] | None = None) -> Any:
    """Train in checkpointed segments; resume from the latest checkpoint (module docstring).

    The environment is wrapped for learning, outside the env itself: observations
    through :func:`symlog`, rewards scaled by SB3's ``VecNormalize`` (running
    return statistics, saved with every checkpoint and restored on resume).

    Parameters
    ----------
    make_model
        ``(env) -> model`` for a fresh run.
    checkpoint_freq
        Environment timesteps between checkpoints (over all parallel envs), rounded
        up to whole rollouts (``n_steps * num_envs`` for PPO). Each segment
        between checkpoints starts from reset environments and generators seeded
        by :func:`segment_seed` ``(seed, segment)``.
    seed_env
        ``(seed) -> None`` seeding the environments' next reset (default
        ``env.seed(seed)``, the SB3 ``VecEnv`` convention).

    Raises
    ------
    TrainingInterrupted
        On Ctrl-C: the segment in progress is dropped (the last checkpoint stays
        the resume point, so a resumed run equals an uninterrupted one).
    """
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    cls = _algo_class(algo)
    base_env = env
    env = VecMonitor(env)  # episode returns and lengths in infos["episode"] (the learning curve)
    for folder in (run_dir, run_dir / "checkpoints"):  # what a kill -9 left half-written
        if folder.is_dir():
            remove_stale_temporaries(folder)
    ckpt = latest_checkpoint(run_dir) if resume else None
    env = _symlog_vec_env(env, reward_transform)
    if ckpt is not None:
        try:
            env = VecNormalize.load(str(_stats_path(ckpt)), env)
        except (OSError, EOFError, ValueError, AttributeError, ImportError, KeyError) as exc:
            raise ConfigError("checkpoint", f"{_stats_path(ckpt)} is not readable ({exc})") from None
    else:
        env = VecNormalize(env, norm_obs=False, norm_reward=True, gamma=gamma)
    if ckpt is not None:
        model = _load_model(cls, ckpt, env=env, tensorboard_log=str(run_dir / "tb"))
        if hasattr(model, "load_replay_buffer") and _buffer_path(ckpt).exists():
            model.load_replay_buffer(_buffer_path(ckpt))
        print(f"resuming from {ckpt} ({model.num_timesteps} timesteps done)")
    else:
        model = make_model(env)
    if model.num_timesteps >= total_timesteps:
        print(f"nothing to do: {model.num_timesteps} >= {total_timesteps} timesteps")
        with atomic_path(run_dir / "vecnormalize.pkl") as tmp:
            env.save(str(tmp))
        _save_model(model, run_dir / "model.zip")
        return model
    rollout = int(getattr(model, "n_steps", 1)) * env.num_envs
    segment = max(rollout, math.ceil(checkpoint_freq / rollout) * rollout)

    def reseed(k: int) -> None:
        s = segment_seed(seed, k)
        set_random_seed(s)
        model.action_space.seed(s)
        (seed_env or base_env.seed)(s)

    last = ckpt
    first = ckpt is None
    log = EpisodeLog()
    try:
        while model.num_timesteps < total_timesteps:
            k = model.num_timesteps // segment
            start = int(model.num_timesteps)
            steps = min((k + 1) * segment, total_timesteps) - model.num_timesteps
            reseed(k)
            model._last_obs = None  # the segment starts from reset environments (SB3 resets them)
            log.rows = []
            model.learn(total_timesteps=steps, reset_num_timesteps=first, progress_bar=progress,
                        tb_log_name="run", callback=log)
            first = False
            model.logger.close()
            write_learning_curve(run_dir, start, log.rows)  # before the checkpoint: a resume rewrites it alike
            last = _save_checkpoint(model, env, run_dir)
    except KeyboardInterrupt:
        model.logger.close()
        raise TrainingInterrupted(run_dir, int(model.num_timesteps), last) from None
    with atomic_path(run_dir / "vecnormalize.pkl") as tmp:
        env.save(str(tmp))
    _save_model(model, run_dir / "model.zip")  # last: marks the run finished
    return model


CURVE_FIELDS = ("timesteps", "episode_return", "episode_length")


class EpisodeLog:
    """SB3 callback collecting ``(timesteps, return, length)`` of every training episode that ends
    (from ``VecMonitor``'s ``infos["episode"]``: the env's own reward, before ``VecNormalize``)."""

    def __new__(cls) -> Any:  # an SB3 BaseCallback, imported only when training
        from stable_baselines3.common.callbacks import BaseCallback

        class _EpisodeLog(BaseCallback):
            def __init__(self) -> None:
                super().__init__()
                self.rows: list[tuple[int, float, int]] = []

            def _on_step(self) -> bool:
                for info in self.locals.get("infos", ()):
                    ep = info.get("episode")
                    if ep is not None:
                        self.rows.append((int(self.num_timesteps), float(ep["r"]), int(ep["l"])))
                return True

        return _EpisodeLog()


def read_learning_curve(run_dir: str | Path) -> np.ndarray:
    """``run_dir/learning_curve.csv`` as an ``(n, 3)`` array (timesteps, episode return, length); empty if none."""
    path = Path(run_dir) / "learning_curve.csv"
    if not path.is_file():
        return np.zeros((0, 3))
    lines = path.read_text(encoding="utf-8").splitlines()[1:]
    rows = []
    for ln in lines:
        parts = ln.split(",")
        try:
            rows.append((float(parts[0]), float(parts[1]), float(parts[2])))
        except (ValueError, IndexError):
            continue
    return np.asarray(rows, dtype=float).reshape(-1, 3)


def write_learning_curve(run_dir: Path, start: int, rows: list[tuple[int, float, int]]) -> None:
    """Append one segment's episodes to ``learning_curve.csv`` (atomically): rows of a killed segment beyond
    ``start`` (the checkpoint the segment resumed from) are dropped first, so a resumed run writes the file of an
    uninterrupted one."""
    old = read_learning_curve(run_dir)
    keep = old[old[:, 0] <= start] if old.size else old
    text = ",".join(CURVE_FIELDS) + "\n"
    text += "".join(f"{int(t)},{float(r)!r},{int(n)}\n" for t, r, n in keep)
    text += "".join(f"{int(t)},{float(r)!r},{int(n)}\n" for t, r, n in rows)
    atomic_write_text(Path(run_dir) / "learning_curve.csv", text)


class LearnedPolicy:
    """A trained SB3 policy behind the same ``compute_action(obs)`` as :mod:`agents`.

    ``kind="central"`` acts on a Gymnasium view's state (``(..., N*obs_dim + 1)``);
    ``kind="shared"`` acts per follower on ``(..., obs_dim)`` observations, and
    also takes a dict ``{agent: obs}`` or a centralised state (split into agents).
    """

    def __init__(self, model: Any, kind: str, view: str, num_agents: int, obs_dim: int,
                 name: str = "learned", obs_transform: str = "symlog", deterministic: bool = True,
                 action_rescale: Mapping[str, Any] | None = None) -> None:
        self.model, self.kind, self.view = model, kind, view
        self.num_agents, self.obs_dim, self.name = num_agents, obs_dim, name
        self.obs_transform = obs_transform
        self.deterministic = deterministic
        #: the env's Box when the run trained in [-1, 1] (:func:`rescale_actions_vec_env`), else ``None``
        self.action_rescale = None if not action_rescale else (np.asarray(action_rescale["low"], np.float64),
                                                               np.asarray(action_rescale["high"], np.float64))

    def _to_env(self, act: np.ndarray) -> np.ndarray:
        """The model's actions in the env's space (:func:`to_box` for a run trained in [-1, 1]; a shared policy's
        box is one follower's, the same for every row)."""
        if self.action_rescale is None:
            return act
        low, high = self.action_rescale
        a = np.asarray(act)
        if self.kind == "shared":
            return to_box(a, low.reshape(-1)[0], high.reshape(-1)[0]).astype(np.float32)
        return to_box(a, low.reshape(a.shape[-1:]), high.reshape(a.shape[-1:])).astype(np.float32)

    def seed(self, seed: int) -> None:
        """Seed the sampling of a stochastic policy (``deterministic=False``): a generator state of its own.

        SB3 samples from torch's default generator; :meth:`_predict` swaps this policy's state in for the call
        (``torch.random.fork_rng``), so torch's global state is left as it was and two policies do not share
        one stream."""
        import torch

        gen = torch.Generator().manual_seed(int(seed))
        self._rng_state = gen.get_state()

    def _predict(self, x: np.ndarray) -> np.ndarray:
        if self.obs_transform == "symlog":
            x = symlog(x)
        x = np.asarray(x, dtype=np.float32)
        state = getattr(self, "_rng_state", None)
        if self.deterministic or state is None:
            act, _ = self.model.predict(x, deterministic=self.deterministic)
            return self._to_env(act)
        import torch

        with torch.random.fork_rng(devices=[]):
            torch.set_rng_state(state)
            act, _ = self.model.predict(x, deterministic=False)
            self._rng_state = torch.get_rng_state()
        return self._to_env(act)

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


class SkrlPolicy:
    """A trained skrl IPPO / MAPPO run (``train/skrl_marl.py``) behind the same ``compute_action(obs)``: one
    Gaussian policy per follower, each acting on its own observation (through :func:`symlog`).

    The deterministic action of a follower is its Gaussian mean clipped to :math:`[-1, 1]` and mapped onto its
    action box (:func:`to_box`, the run trained in :math:`[-1, 1]`): the threshold the follower deploys; with
    ``deterministic=False`` the mean plus the policy's standard deviation times a normal draw (its own generator:
    :meth:`seed`). Takes a Gymnasium view's centralised state ``(..., N*obs_dim + 1)`` (returns ``(..., N)``)
    or a dict ``{agent: obs}`` (returns ``{agent: array of shape (1,)}``).
    """

    kind = "skrl"

    def __init__(self, policies: Mapping[str, Any], agents: list[str], view: str, obs_dim: int,
                 low: Any, high: Any, name: str = "skrl", obs_transform: str = "symlog",
                 deterministic: bool = True) -> None:
        self.policies, self.agents, self.view = dict(policies), list(agents), view
        self.num_agents, self.obs_dim, self.name = len(self.agents), int(obs_dim), name
        self.obs_transform, self.deterministic = obs_transform, deterministic
        self.low = np.asarray(low, np.float64).reshape(self.num_agents, -1)
        self.high = np.asarray(high, np.float64).reshape(self.num_agents, -1)
        self._gen: Any = None

    def seed(self, seed: int) -> None:
        """Seed the sampling of ``deterministic=False`` (a torch generator of this policy's own)."""
        import torch

        self._gen = torch.Generator().manual_seed(int(seed))

    def _act(self, k: int, x: np.ndarray) -> np.ndarray:
        """Agent ``k``'s actions in its env box for observations ``x`` ``(B, obs_dim)``: ``(B, width)``."""
        import torch

        if self.obs_transform == "symlog":
            x = symlog(x)
        pol = self.policies[self.agents[k]]
        with torch.no_grad():
            mean, out = pol.compute({"observations": torch.as_tensor(np.asarray(x, np.float32))}, role="policy")
            if not self.deterministic:
                if self._gen is None:
                    self.seed(0)
                std = torch.exp(out["log_std"]).expand_as(mean)
                mean = mean + std * torch.randn(mean.shape, generator=self._gen)
        return to_box(mean.numpy(), self.low[k], self.high[k])

    def compute_action(self, obs: Any) -> Any:
        N, d = self.num_agents, self.obs_dim
        if isinstance(obs, dict):
            out = {}
            for a, v in obs.items():
                k = self.agents.index(a)
                out[a] = self._act(k, np.asarray(v, np.float32).reshape(1, d))[0].astype(np.float32)
            return out
        x = np.asarray(obs, dtype=np.float32)
        if x.shape[-1] != N * d + 1:
            raise ConfigError("obs", f"expected a centralised state of {N * d + 1} entries (the {N} followers' "
                                     f"observations and t/T) or a dict by agent, got shape {x.shape}")
        rows = x[..., :N * d].reshape(-1, N, d)
        acts = np.stack([self._act(k, rows[:, k]) for k in range(N)], axis=1)  # (B, N, width)
        width = acts.shape[-1]
        acts = acts.reshape(rows.shape[0], N * width) if width > 1 else acts[..., 0]
        return acts.reshape(*x.shape[:-1], -1).astype(np.float32)


def load_skrl_policy(run_dir: str | Path, info: Mapping[str, Any], checkpoint: str | Path | None = None,
                     deterministic: bool = True) -> SkrlPolicy:
    """The :class:`SkrlPolicy` of a ``train/skrl_marl.py`` run (``agent.pt``, or ``checkpoint``): the policies of
    :func:`petic_env.integrations.skrl.policy_model` with the saved parameters, on the CPU."""
    import torch
    from gymnasium import spaces

    from petic_env.integrations.skrl import policy_model

    run_dir = Path(run_dir)
    path = Path(checkpoint) if checkpoint else run_dir / "agent.pt"
    if not path.exists():
        raise ConfigError("checkpoint", f"{path} does not exist (is the run finished? try --resume)")
    try:
        modules = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file
        raise ConfigError("checkpoint", f"{path} is not a readable skrl agent ({type(exc).__name__}: {exc})"[:300]) \
            from None
    agents, d = list(info["agents"]), int(info["obs_dim"])
    box = info["action_rescale"]
    width = len(box["low"]) // len(agents)
    policies = {}
    for a in agents:
        if not isinstance(modules, dict) or a not in modules or "policy" not in modules[a]:
            raise ConfigError("checkpoint", f"{path} has no policy of agent {a!r}")
        pol = policy_model(spaces.Box(-np.inf, np.inf, (d,), np.float32), spaces.Box(-1.0, 1.0, (width,), np.float32),
                           "cpu", int(info.get("hidden", 32)))
        pol.load_state_dict(modules[a]["policy"])
        pol.eval()
        policies[a] = pol
    return SkrlPolicy(policies, agents, info["view"], d, box["low"], box["high"], name=run_dir.name,
                      obs_transform=info.get("obs_transform", "none"), deterministic=deterministic)


def run_finished(run_dir: str | Path) -> bool:
    """Whether the training run in ``run_dir`` finished: its last file (``model.zip`` of the SB3 scripts,
    ``agent.pt`` of ``train/skrl_marl.py``) is there."""
    return (Path(run_dir) / "model.zip").exists() or (Path(run_dir) / "agent.pt").exists()


_RUN_KEYS = {"central": ("args", "view", "num_agents", "obs_dim"), "shared": ("args", "view", "num_agents", "obs_dim"),
             "rllib": ("view",),
             "skrl": ("args", "algorithm", "view", "num_agents", "obs_dim", "agents", "action_rescale")}


def run_info(run_dir: str | Path) -> dict[str, Any]:
    """The ``run.json`` of a training run folder (SB3, RLlib or skrl); a missing, damaged or incomplete one
    is a :class:`~petic_env.errors.ConfigError` naming the file."""
    info_path = Path(run_dir) / "run.json"
    if not info_path.is_file():
        raise ConfigError("run_dir", f"no run.json in {run_dir}: not a training run folder")
    try:
        info = json.loads(info_path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise ConfigError("run_dir", f"{info_path} is not a text file") from None
    except json.JSONDecodeError as exc:
        raise ConfigError("run_dir", f"{info_path}:{exc.lineno}:{exc.colno}: JSON syntax error: {exc.msg}") from None
    if not isinstance(info, dict) or info.get("kind") not in _RUN_KEYS:
        raise ConfigError("run_dir", f"{info_path}: expected a mapping with 'kind' one of {sorted(_RUN_KEYS)}")
    missing = [k for k in _RUN_KEYS[info["kind"]] if k not in info]
    if missing:
        raise ConfigError("run_dir", f"{info_path}: required key {missing[0]!r} is missing")
    if info["kind"] == "skrl":
        if info["algorithm"] not in ("ippo", "mappo") or not isinstance(info["agents"], list) \
                or len(info["agents"]) != info["num_agents"]:
            raise ConfigError("run_dir", f"{info_path}: expected algorithm ippo or mappo and num_agents agents")
    elif info["kind"] != "rllib" and (not isinstance(info["args"], dict) or "algo" not in info["args"]):
        raise ConfigError("run_dir", f"{info_path}: expected args.algo (the training algorithm)")
    return info


def run_env_kwargs(run_dir: str | Path) -> dict[str, Any]:
    """The env arguments a run was trained with, as a Gymnasium view takes them: ``run.json``'s ``env_kwargs``
    less ``action_mode`` and ``coordination`` (its view sets them); a run written before they were recorded
    gives its scenario and reference preset only."""
    info = run_info(run_dir)
    kw = info.get("env_kwargs")
    if not isinstance(kw, dict):
        args = info.get("args", {}) if isinstance(info.get("args"), dict) else {}
        kw = {"scenario": args.get("scenario", "uav_ugv")}
        ref = info.get("reference") or args.get("controller")
        if ref:
            kw["controller"] = ref
    return {k: v for k, v in kw.items() if k not in ("action_mode", "coordination")}


def run_view(run_dir: str | Path) -> str:
    """The Gymnasium view a trained policy is evaluated on (its centralised-state format)."""
    info = run_info(run_dir)
    if info.get("kind") == "central":
        return info["view"]
    if info.get("kind") in ("rllib", "skrl"):
        return info["view"]
    return "agent_trigger" if info["view"] == "trigger" else info["view"]


def load_policy(run_dir: str | Path, checkpoint: str | Path | None = None,
                deterministic: bool = True) -> LearnedPolicy:
    """Load a trained policy from its run folder (``model.zip``, or ``checkpoint``; a ``train/skrl_marl.py`` run:
    ``agent.pt``, a :class:`SkrlPolicy`).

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
    if info.get("kind") == "skrl":  # train/skrl_marl.py runs: one policy per follower
        return load_skrl_policy(run_dir, info, checkpoint, deterministic)  # type: ignore[return-value]
    path = Path(checkpoint) if checkpoint else run_dir / "model.zip"
    if not path.exists():
        raise ConfigError("checkpoint", f"{path} does not exist (is the run finished? try --resume)")
    model = _load_model(_algo_class(info["args"]["algo"]), path, device="cpu")
    return LearnedPolicy(model, info["kind"], info["view"], info["num_agents"], info["obs_dim"],
                         name=run_dir.name, obs_transform=info.get("obs_transform", "none"),
                         deterministic=deterministic, action_rescale=info.get("action_rescale"))
