"""Trained RLlib policies behind the ``compute_action(obs)`` of :mod:`agents` and :class:`train.common.LearnedPolicy`.

:func:`load_rllib_policy` reads an RLlib checkpoint written by
:mod:`train.rllib_ppo` (its RLModules and ``petic_policy.json``) and returns
an :class:`RLlibPolicy`, which :func:`train.evaluation.evaluate_policy`
evaluates like any other policy::

    from train.rllib_policy import load_rllib_policy
    from train.evaluation import evaluate_policy

    policy = load_rllib_policy("runs/rllib_ppo_trigger_per-kind_uav_ugv_s1")   # run folder: latest checkpoint
    metrics = evaluate_policy(policy, policy.view, {"scenario": "uav_ugv"}, seeds=range(100))

Actions are deterministic: the most likely action of a discrete policy, the
mean of a Gaussian one (mapped from RLlib's normalised ``[-1, 1]`` to the
action bounds, as RLlib's env runners do with ``normalize_actions``).
Needs Ray and torch (the ``ray`` extra) only to load the modules, not a
running Ray.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from petic_env.errors import ConfigError

__all__ = ["RLlibPolicy", "load_rllib_policy"]

RL_MODULE_DIR = Path("learner_group") / "learner" / "rl_module"


class RLlibPolicy:
    """Per-agent RLlib modules acting on the PETIC env formats.

    Parameters
    ----------
    modules
        ``{policy_id: RLModule}`` (torch RLModules of the new API stack).
    spec
        The ``petic_policy.json`` of the checkpoint: ``agents``,
        ``policy_of_agent``, ``obs_dim``, ``view``, action bounds, ...
    name
        Label in reports.

    Notes
    -----
    ``compute_action`` accepts

    * the centralised state ``(E, N*obs_dim + 1)`` of a Gymnasium view (the
      format of :func:`train.evaluation.evaluate_policy`): the state is split
      into per-agent rows ``state[..., :N*d].reshape(..., N, d)``, each agent
      acts with the policy of its kind, and the result is ``(E, N)`` int8 for
      ``agent_trigger``, float32 ``(E, N)`` for ``threshold``/``gain``, and
      ``(E,)`` int64 (fire if any agent fires) for the synchronous ``trigger`` view;
    * per-agent rows ``(..., N, obs_dim)``: ``(..., N)`` actions;
    * a dict ``{agent: obs}`` of the ParallelEnv: a dict of actions in its format.
    """

    def __init__(self, modules: Mapping[str, Any], spec: Mapping[str, Any], name: str = "rllib") -> None:
        missing = sorted(set(spec["policy_of_agent"].values()) - set(modules))
        if missing:
            raise ConfigError("modules", f"no RLModule for policy {missing[0]!r}; have {sorted(modules)}")
        self.modules = dict(modules)
        self.spec = dict(spec)
        self.name = name
        self.agents: list[str] = list(spec["agents"])
        self.num_agents = int(spec["num_agents"])
        self.obs_dim = int(spec["obs_dim"])
        self.view: str = spec["view"]
        self.action_mode: str = spec["action_mode"]
        self.low = spec.get("action_low")
        self.high = spec.get("action_high")
        # agent indices per policy, in env order
        self._groups: dict[str, np.ndarray] = {}
        for k, a in enumerate(self.agents):
            self._groups.setdefault(spec["policy_of_agent"][a], []).append(k)  # type: ignore[arg-type]
        self._groups = {p: np.asarray(ix, dtype=np.int64) for p, ix in self._groups.items()}
        for m in self.modules.values():
            if hasattr(m, "eval"):
                m.eval()

    # ------------------------------------------------------------------ acting
    def _act(self, policy_id: str, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions of one module on ``(B, obs_dim)`` rows -> ``(B,)``."""
        import torch

        module = self.modules[policy_id]
        with torch.no_grad():
            out = module.forward_inference({"obs": torch.as_tensor(obs, dtype=torch.float32)})
            dist = module.get_inference_action_dist_cls().from_logits(out["action_dist_inputs"])
            act = dist.to_deterministic().sample().cpu().numpy()
        act = act.reshape(obs.shape[0], -1)[:, 0]
        if self.action_mode == "trigger":
            return act.astype(np.int64)
        lo, hi = float(self.low), float(self.high)
        if self.spec.get("normalize_actions", True):
            act = lo + (act + 1.0) * (hi - lo) / 2.0  # RLlib's unsquash_action
        return np.clip(act, lo, hi).astype(np.float32)

    def act_rows(self, rows: np.ndarray) -> np.ndarray:
        """``(..., N, obs_dim)`` -> ``(..., N)`` per-agent actions, each agent with the policy of its kind."""
        rows = np.asarray(rows, dtype=np.float32)
        N, d = self.num_agents, self.obs_dim
        if rows.shape[-2:] != (N, d):
            raise ConfigError("obs", f"expected rows (..., {N}, {d}), got shape {rows.shape}")
        lead = rows.shape[:-2]
        flat = rows.reshape(-1, N, d)
        dtype = np.int64 if self.action_mode == "trigger" else np.float32
        acts = np.zeros(flat.shape[:2], dtype=dtype)
        for pid, idx in self._groups.items():
            sub = flat[:, idx, :].reshape(-1, d)
            acts[:, idx] = self._act(pid, sub).reshape(flat.shape[0], idx.size)
        return acts.reshape(*lead, N)

    def compute_action(self, obs: Any) -> Any:
        """Action(s) for ``obs`` in any of the env formats (class notes)."""
        N, d = self.num_agents, self.obs_dim
        box = self.action_mode in ("threshold", "gain")
        if isinstance(obs, Mapping):
            unknown = sorted(set(obs) - set(self.agents))
            if unknown:
                raise ConfigError(f"obs[{unknown[0]}]", f"unknown agent; expected some of {self.agents}")
            rows = np.zeros((N, d), dtype=np.float32)
            for a, o in obs.items():
                rows[self.agents.index(a)] = np.asarray(o, dtype=np.float32).reshape(d)
            acts = self.act_rows(rows)
            return {a: (np.array([acts[self.agents.index(a)]], dtype=np.float32) if box
                        else int(acts[self.agents.index(a)])) for a in obs}
        x = np.asarray(obs, dtype=np.float32)
        if x.shape[-1] == N * d + 1:  # centralised state of a Gymnasium view
            rows = x[..., :N * d].reshape(*x.shape[:-1], N, d)
            acts = self.act_rows(rows)
            if box:
                return acts.astype(np.float32)
            if self.view == "trigger":
                return acts.any(axis=-1).astype(np.int64)
            return acts.astype(np.int8)
        if x.ndim >= 2 and x.shape[-2:] == (N, d):
            acts = self.act_rows(x)
            return acts[..., None].astype(np.float32) if box else acts
        raise ConfigError("obs", f"expected a dict of agent observations, (..., {N}, {d}) rows or a "
                          f"(..., {N * d + 1}) centralised state; got shape {x.shape}")

    def __repr__(self) -> str:
        return f"RLlibPolicy({self.name!r}, view={self.view!r}, policies={sorted(self.modules)})"


def _resolve_checkpoint(path: Path) -> Path:
    if (path / "petic_policy.json").exists():
        return path
    if (path / "checkpoints").is_dir():  # a run folder: its latest checkpoint
        from train.rllib_ppo import latest_rllib_checkpoint

        ckpt = latest_rllib_checkpoint(path)
        if ckpt is not None:
            return ckpt
    raise ConfigError("checkpoint_dir", f"{path} is neither a checkpoint of train.rllib_ppo (with "
                      "petic_policy.json) nor a run folder with such checkpoints")


def load_rllib_policy(checkpoint_dir: str | Path) -> RLlibPolicy:
    """Load the policies of an RLlib checkpoint of :mod:`train.rllib_ppo`.

    Parameters
    ----------
    checkpoint_dir
        A checkpoint (``runs/<run>/checkpoints/iter_000050``) or a run folder
        (its latest checkpoint).

    Returns
    -------
    RLlibPolicy
        With ``compute_action(state)`` on the centralised state of the
        Gymnasium views (and the other env formats); ``policy.view`` is the
        view to evaluate it on (``agent_trigger``, ``trigger``, ``threshold``, ``gain``).

    Raises
    ------
    ConfigError
        If the folder holds no such checkpoint, or Ray (the ``ray`` extra) is missing.
    """
    path = _resolve_checkpoint(Path(checkpoint_dir))
    spec = json.loads((path / "petic_policy.json").read_text())
    try:
        from ray.rllib.core.rl_module.rl_module import RLModule
    except ImportError:
        raise ConfigError("ray", "loading an RLlib policy needs the ray extra: "
                          "pip install 'petic-env[ray]' torch==2.13.0") from None
    modules = {}
    for pid in spec["policy_ids"]:
        mdir = path / RL_MODULE_DIR / pid
        if not mdir.is_dir():
            raise ConfigError("checkpoint_dir", f"{mdir} is missing: not a complete RLlib checkpoint")
        modules[pid] = RLModule.from_checkpoint(str(mdir.resolve()))
    name = path.parent.parent.name if path.parent.name == "checkpoints" else path.name
    return RLlibPolicy(modules, spec, name=f"{name}@{spec.get('iteration', '?')}")
