"""Centralised single-agent Gymnasium views of the PETIC system.

One controller sees the global state and acts for every follower.

=================  ==========================  =====================================================
``view``           action space                meaning
=================  ==========================  =====================================================
``trigger``        ``Discrete(2)``             fire every follower's impulse now (the paper's PETM form)
``agent_trigger``  ``MultiBinary(N)``          fire follower ``i`` now
``threshold``      ``Box(psi_lo, psi_hi, (N,))``  :math:`\\psi_2` per follower for its next interval
``gain``           ``Box(k_lo, k_hi, (N,))``   :math:`k_i` per follower for the next impulse
=================  ==========================  =====================================================
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from petic_env.envs.core import OBS_CLIP, EnvConfig, PeticCore
from petic_env.errors import ConfigError

__all__ = ["GYM_VIEWS", "PeticGymEnv", "gym_spaces", "view_config"]

GYM_VIEWS = ("trigger", "agent_trigger", "threshold", "gain")


def view_config(view: str, config: dict[str, Any]) -> EnvConfig:
    """The :class:`EnvConfig` behind a centralised ``view``."""
    if view not in GYM_VIEWS:
        raise ConfigError("view", f"expected one of {GYM_VIEWS}, got {view!r}")
    cfg = dict(config)
    for key in ("action_mode", "coordination"):
        if key in cfg:
            raise ConfigError(key, f"set by the view {view!r}; choose another view instead")
    mode = "trigger" if view in ("trigger", "agent_trigger") else view
    coordination = "synchronous" if view == "trigger" else "independent"
    cfg.setdefault("team_reward", True)
    try:
        return EnvConfig(action_mode=mode, coordination=coordination, **cfg)
    except TypeError as exc:
        raise ConfigError("config", f"{exc}; expected arguments of EnvConfig") from None


def gym_spaces(view: str, core: PeticCore) -> tuple[spaces.Box, spaces.Space]:
    """Observation and action space of one env of ``view``."""
    obs = spaces.Box(-OBS_CLIP, OBS_CLIP, (core.state_dim,), np.float32)
    N, c = core.N, core.config
    if view == "trigger":
        act: spaces.Space = spaces.Discrete(2)
    elif view == "agent_trigger":
        act = spaces.MultiBinary(N)
    else:
        lo, hi = c.psi_bounds if view == "threshold" else c.gain_bounds
        act = spaces.Box(np.float32(lo), np.float32(hi), (N,), np.float32)
    return obs, act


def actions_to_matrix(view: str, action: np.ndarray, B: int, N: int) -> np.ndarray:
    """Batched view actions (``(B,)`` or ``(B, N)``) to the core's ``(B, N)``."""
    a = np.asarray(action)
    if view == "trigger":
        if a.shape not in ((B,), (B, 1)):
            raise ConfigError("action", f"expected {B} scalar action(s) in {{0, 1}}, got shape {a.shape}")
        return np.repeat(a.reshape(B, 1), N, axis=1)
    if a.shape != (B, N):
        raise ConfigError("action", f"expected shape {(B, N) if B > 1 else (N,)}, got {a.shape}")
    return a


class PeticGymEnv(gym.Env):
    """Centralised Gymnasium view of the PETIC MAS (registered as ``petic_env/PETIC-<View>-v0``).

    **Observation**: ``Box(-inf, inf, (N (2m + 4) + 1,), float32)``, every
    follower's observation (see :class:`~petic_env.envs.parallel.PeticParallelEnv`)
    and :math:`t/T`. **Action**: by ``view`` (module table). **Reward**: the
    sum of the followers' rewards (``team_reward`` is on by default).
    **Episode end**: truncated after the last sampling instant of the horizon,
    or on divergence (``info["diverged"]``); never terminated.

    **Arguments**: ``view`` and those of :class:`~petic_env.envs.core.EnvConfig`
    other than ``action_mode``/``coordination``, plus ``render_mode``.

    **Version history.** v0: initial release; within v0 the compiled step
    (``backend="numba"``) became the default, and a reset without a seed now
    continues the noise stream (episodes after it differ from earlier v0 builds);
    ``precision="float32"`` was added (opt-in), then ``flush_subnormals`` (opt-in for float64);
    then observation entries below float32's smallest normal number became signed zeros.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    def __init__(self, view: str = "trigger", render_mode: str | None = None, **config: Any) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError("render_mode", f"expected one of {self.metadata['render_modes']} or None, "
                              f"got {render_mode!r}")
        self.view = view
        self.config = view_config(view, config)
        self.core = PeticCore(self.config, num_envs=1)
        self.observation_space, self.action_space = gym_spaces(view, self.core)
        self.render_mode = render_mode
        self._figure = None
        self._done = True

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.core.reset(np.ones(1, dtype=bool), [self.np_random])
        self._done = False
        return self.core.global_state()[0], self._info(None)

    def _info(self, out: dict[str, np.ndarray] | None) -> dict[str, Any]:
        core = self.core
        info: dict[str, Any] = {"updates": core.total_updates[0].copy(), "messages": core.total_messages[0].copy(),
                                "W": float(core.W()[0]), "t": float(core.loop.t[0]),
                                "weight": core.loop.energy_weights()[0].copy(),
                                "diverged": bool(~core.loop.alive[0])}
        if out is not None:
            info["fired"] = out["fired"][0].copy()
            info["step_messages"] = (out["sent"][0] + out["received"][0]).copy()
            info["agent_rewards"] = out["reward"][0].copy() if not core.config.team_reward else None
        return info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        a = np.asarray(action)[None, ...] if self.view != "trigger" else np.asarray(action).reshape(1)
        matrix = actions_to_matrix(self.view, a, 1, self.core.N)
        out = self.core.step(self.core.check_action(matrix))
        reward = float(out["env_reward"][0])
        truncated = bool(out["truncated"][0])
        self._done = truncated
        if self.render_mode == "human":
            self.render()
        return self.core.global_state()[0], reward, False, truncated, self._info(out)

    def render(self) -> np.ndarray | None:
        from petic_env.envs.render import render

        return render(self, self.metadata["render_fps"])
