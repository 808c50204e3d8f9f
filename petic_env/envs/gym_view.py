"""Centralised single-agent Gymnasium views of the PETIC system.

One controller sees the global state and acts for every follower.

=================  ==========================  =====================================================
``view``           action space                meaning
=================  ==========================  =====================================================
``trigger``        ``Discrete(2)``             fire every follower's impulse now (the paper's PETM form)
``agent_trigger``  ``MultiBinary(N)``          fire follower ``i`` now
``threshold``      ``Box(psi_lo, psi_hi, (N,))``  :math:`\\psi_2` per follower for its next interval
``gain``           ``Box(k_lo, k_hi, (N,))``   :math:`k_i` per follower for the next impulse
``impulse``        ``Box((2N,))``              per follower whether to fire now (at 0.5 or above), then the gains
=================  ==========================  =====================================================
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from petic_env.envs.config import EnvConfig, check_reset_options
from petic_env.envs.core import PeticCore
from petic_env.errors import ConfigError

__all__ = ["GYM_VIEWS", "PeticGymEnv", "actions_to_matrix", "clip_actions", "gym_spaces", "view_config"]

GYM_VIEWS = ("trigger", "agent_trigger", "threshold", "gain", "impulse")


def view_config(view: str, config: dict[str, Any]) -> EnvConfig:
    """The :class:`EnvConfig` behind a centralised ``view`` (an unknown argument raises
    :class:`~petic_env.errors.UnknownArgumentError`, a ``TypeError``)."""
    if view not in GYM_VIEWS:
        raise ConfigError("view", f"expected one of {GYM_VIEWS}, got {view!r}")
    cfg = dict(config)
    for key in ("action_mode", "coordination"):
        if key in cfg:
            raise ConfigError(key, f"set by the view {view!r}; choose another view instead")
    mode = "trigger" if view in ("trigger", "agent_trigger") else view
    # None: EnvConfig's default, synchronous with a safe mode (which certifies full jumps only), else independent
    coordination = "synchronous" if view == "trigger" else None
    cfg.setdefault("team_reward", True)
    return EnvConfig.from_kwargs(dict(action_mode=mode, coordination=coordination, **cfg),
                                 extra=("view", "render_mode"))


def gym_spaces(view: str, core: PeticCore) -> tuple[spaces.Box, spaces.Space]:
    """Observation and action space of one env of ``view`` (observations unbounded: values are clipped at
    :math:`\\pm 10^{30}` internally, which ``Box(-inf, inf)`` contains)."""
    obs = spaces.Box(-np.inf, np.inf, (core.state_dim,), np.float32)
    N, c = core.N, core.config
    if view == "trigger":
        act: spaces.Space = spaces.Discrete(2)
    elif view == "agent_trigger":
        act = spaces.MultiBinary(N)
    else:  # per follower (impulse: the fire entries of every follower, then their gains)
        low, high = c.action_bounds
        act = spaces.Box(np.repeat(np.array(low, np.float32), N), np.repeat(np.array(high, np.float32), N),
                         (N * len(low),), np.float32)
    return obs, act


def expected_action(view: str, config: EnvConfig, N: int) -> str:
    """What one env of ``view`` takes as an action, in words (for error messages)."""
    if view == "trigger":
        return "a scalar 0 or 1 (Discrete(2))"
    if view == "agent_trigger":
        return f"0 or 1 per follower, shape ({N},) (MultiBinary({N}))"
    low, high = config.action_bounds
    if view == "impulse":
        return (f"shape ({2 * N},): {N} fire entries in [0, 1] (fire at 0.5 or above), then {N} gains in "
                f"[{low[1]}, {high[1]}]")
    return f"numbers in [{low[0]}, {high[0]}] of shape ({N},)"


def actions_to_matrix(view: str, action: Any, B: int, N: int, single: bool = False,
                      expected: str = "") -> np.ndarray:
    """View actions to the core's ``(B, N)`` (``impulse``: ``(B, 2N)``): ``(B,)``/``(B, 1)`` or ``(B, N)``
    batched, or with ``single`` (``B = 1``) one env's scalar or ``(N,)`` action. Shape and type errors name
    what was passed."""
    W = 2 * N if view == "impulse" else N
    try:
        a = np.asarray(action)
    except (TypeError, ValueError):  # ragged nesting
        a = np.asarray(None)
    what = f"expected {expected}, got " if expected else "got "
    if a.dtype.kind not in "biuf":
        raise ConfigError("action", f"{what}{action!r}" if single else
                          f"expected numbers for {B} envs, got an array of {a.dtype} {a.shape}")
    if single:
        if view == "trigger":
            if a.size != 1:
                raise ConfigError("action", f"{what}shape {a.shape}")
            return np.repeat(a.reshape(1, 1), N, axis=1)
        if a.shape != (W,):
            raise ConfigError("action", f"{what}shape {a.shape}")
        return a.reshape(1, W)
    if view == "trigger":
        if a.shape not in ((B,), (B, 1)):
            raise ConfigError("action", f"expected {B} scalar action(s) in {{0, 1}}, got shape {a.shape}")
        return np.repeat(a.reshape(B, 1), N, axis=1)
    if a.shape != (B, W):
        raise ConfigError("action", f"expected shape {(B, W)}, got {a.shape}")
    return a


def clip_actions(matrix: np.ndarray, bounds: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """``matrix`` clipped into ``bounds`` (per column) when every entry is finite; with a NaN or inf it is
    returned as it is, for the step to refuse (clipping would turn an inf into a bound)."""
    if not np.isfinite(matrix).all():
        return matrix
    return np.clip(matrix, *bounds)


def restate_action_error(view: str, config: EnvConfig, action: Any, matrix: np.ndarray, single: bool,
                         expected: str, exc: ConfigError) -> ConfigError:
    """The step's rejection of ``matrix`` restated in the view's terms, with the action as it was passed
    (the whole action for one env; env ``b``'s row in a batch)."""
    if config.action_mode == "trigger":
        bad = ~((matrix == 0) | (matrix == 1))
    else:
        N = matrix.shape[1] // config.action_width
        low, high = config.action_bounds
        bad = ~((matrix >= np.repeat(low, N)) & (matrix <= np.repeat(high, N)))  # NaN included
    nonfinite = ~np.isfinite(matrix)
    if nonfinite.any():  # NaN and inf first: refused whether or not actions are clipped
        bad = nonfinite
    rows = np.flatnonzero(bad.any(axis=1))
    if rows.size == 0:  # pragma: no cover - the step and this check agree
        return exc
    b = int(rows[0])
    finite = not nonfinite.any()
    what = "out of range" if finite else "NaN or inf"
    clipped = " (after clipping)" if finite and config.action_clipping and config.action_mode != "trigger" else ""
    a = np.asarray(action)
    if single:
        return ConfigError("action", f"{what}: expected {expected}, got {a.tolist()}{clipped}")
    return ConfigError(f"action[{b}]", f"{what}: expected {expected} per env, got {a[b].tolist()}{clipped}")


class PeticGymEnv(gym.Env):
    """Centralised Gymnasium view of the PETIC MAS (registered as ``petic_env/PETIC-<View>-v0``).

    **Observation**: ``Box(-inf, inf, (N (2m + 4) + 1,), float32)``, every
    follower's observation (see :class:`~petic_env.envs.parallel.PeticParallelEnv`)
    and :math:`t/T`; entries are clipped at :math:`\\pm 10^{30}`, so the
    space is truly unbounded and Gymnasium's bound-based wrappers treat it so
    (``RescaleObservation`` refuses it, ``DtypeObservation(float16)`` accepts
    it, ``observation_space.sample()`` draws standard normals). Each returned
    observation is a fresh array. **Action**: by ``view`` (module table).
    **Reward**: the sum of the followers' rewards (``team_reward`` is on by default).
    **Episode end**: truncated after the last sampling instant of the horizon
    (at most ``max_cycles`` steps), or on divergence (``info["diverged"]``);
    never terminated. The registered ids carry that length as
    ``spec.max_episode_steps`` (:mod:`petic_env.envs.registration`).

    **Info** (the same keys at reset and at every step; numbers and arrays, never ``None``):
    ``updates``, ``messages`` (episode totals per follower), ``step_messages``, ``fired``
    (this step, per follower; zeros at reset), ``W``, ``t``, ``weight`` (per follower),
    ``diverged``, and, with ``team_reward=False``, ``agent_rewards`` (per follower).
    ``infos="lean"``: only ``diverged``; ``infos="none"``: an empty dict.

    With a safe mode (``shield=...``, ``psi_bounds="certified"``) also ``shield_fired`` and
    ``gains_replaced`` (per follower), and every view is synchronous (the certificate covers full
    jumps only; ``docs/environments.md``).

    **Reward bounds** (:mod:`petic_env.laws.reward`): each follower's reward is within
    :math:`\\pm 10^6`, so the reward (their sum) is within :math:`\\pm N \\cdot 10^6`; on the step a
    path diverges it is :math:`N \\cdot` ``DIVERGENCE_PENALTY`` :math:`= -N \\cdot 10^6`
    (:math:`-4 \\cdot 10^6` for ``uav_ugv``).

    **Out-of-range actions** of the Box views (``threshold``, ``gain``, ``impulse``) are clipped into
    the action space by default (``action_clipping=True``, as Gymnasium's own continuous envs do);
    ``action_clipping=False`` refuses them. NaN and inf are refused either way
    (:class:`~petic_env.errors.ConfigError` naming ``action`` and the values).

    **Reset options**: none; ``options`` is ``None`` or a dict whose only accepted key is
    ``reset_mask`` (passed on by Gymnasium's vector envs, not read); anything else is a ``ConfigError``.

    **Arguments**: ``view`` and those of :class:`~petic_env.envs.core.EnvConfig`
    other than ``action_mode``/``coordination``, plus ``render_mode``; an unknown argument raises
    :class:`~petic_env.errors.UnknownArgumentError` (a ``TypeError``).

    **Version history.** v0: initial release; within v0 the compiled step
    (``backend="numba"``) became the default, and a reset without a seed now
    continues the noise stream (episodes after it differ from earlier v0 builds);
    ``precision="float32"`` was added (opt-in), then ``flush_subnormals`` (opt-in for float64);
    then observation entries below float32's smallest normal number became signed zeros;
    then, for the RL clients (episodes unchanged): ``Box(-inf, inf)`` observations instead of
    ``Box(-1e30, 1e30)``; the same info keys at reset and step, no ``None`` values
    (``agent_rewards`` only without the team reward); fresh observation arrays;
    ``spec.max_episode_steps`` on every id; unknown arguments raise a ``TypeError`` subclass;
    ``max_cycles``, ``infos="lean"`` and ``action_clipping`` added (opt-in); action errors
    name the shape and values passed. v0 (0.2.0): the laws written once
    (docs/architecture.md): episodes equal to round-off; ``precision="float32"`` removed
    (no faster than float64, docs/benchmarks.md); ``flush_subnormals`` defaults to ``False``.
    v0 (after 0.2.0; hostile input and client defaults, episodes of live paths unchanged):
    ``action_clipping`` defaults to ``True``; boolean arguments take only booleans, numeric ones refuse
    strings, weights are at most :math:`10^6`; rewards bounded (above) and a fixed penalty on the
    diverging step (it was the step's raw cost, up to ~1e24); ``reset(options=...)`` is checked;
    :func:`gymnasium.make_vec` with ``vectorization_mode="vector_entry_point"`` gives the env of
    :func:`gymnasium.make` (same horizon) with Gymnasium's default ``NEXT_STEP`` autoreset.
    v0 (one compiled env step, issue 22; episodes equal to round-off): ``flush_subnormals`` removed (it
    made no user workload 1.5x faster, docs/benchmarks.md); passing it is an unknown argument.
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
        self._lean = self.config.infos != "full"
        self._expected = expected_action(view, self.config, self.core.N)
        mode = self.config.action_mode
        self._clip = None
        if mode != "trigger" and self.config.action_clipping:
            low, high = self.config.action_bounds
            self._clip = (np.repeat(low, self.core.N), np.repeat(high, self.core.N))

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode (Gymnasium's ``reset``). ``options``: ``None`` or a dict with no key but
        ``reset_mask`` (which Gymnasium's ``SyncVectorEnv``/``AsyncVectorEnv`` pass on to every sub-env they
        reset; not read here); another key raises :class:`~petic_env.errors.ConfigError` naming
        ``options.KEY``, another type one naming ``options``."""
        check_reset_options(options, (), ignored=("reset_mask",))
        super().reset(seed=seed)
        self.core.reset(np.ones(1, dtype=bool), [self.np_random])
        self._done = False
        return self.core.global_state()[0].copy(), self._info(None)

    def _info(self, out: dict[str, np.ndarray] | None) -> dict[str, Any]:
        core = self.core
        if self._lean:
            return {} if self.config.infos == "none" else {"diverged": bool(~core.loop.alive[0])}
        N = core.N
        info: dict[str, Any] = {"updates": core.total_updates[0].copy(), "messages": core.total_messages[0].copy(),
                                "W": float(core.W()[0]), "t": float(core.loop.t[0]),
                                "weight": core.loop.energy_weights()[0].copy(),
                                "diverged": bool(~core.loop.alive[0])}
        if out is None:
            info["fired"] = np.zeros(N, dtype=bool)
            info["step_messages"] = np.zeros(N, dtype=np.int64)
            if not core.config.team_reward:
                info["agent_rewards"] = np.zeros(N)
            if core.config.safe is not None:
                info["shield_fired"] = np.zeros(N, dtype=bool)
                info["gains_replaced"] = np.zeros(N, dtype=bool)
        else:
            info["fired"] = out["fired"][0].copy()
            info["step_messages"] = (out["sent"][0] + out["received"][0]).astype(np.int64)
            if not core.config.team_reward:
                info["agent_rewards"] = out["reward"][0].copy()
            if core.config.safe is not None:
                info["shield_fired"] = np.asarray(out["shield_fired"][0], dtype=bool).copy()
                info["gains_replaced"] = np.asarray(out["gains_replaced"][0], dtype=bool).copy()
        return info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        core = self.core
        matrix = actions_to_matrix(self.view, action, 1, core.N, single=True, expected=self._expected)
        if self._clip is not None:
            matrix = clip_actions(matrix, self._clip)
        try:
            out = core.step(core.check_action(matrix))
        except ConfigError as exc:
            raise restate_action_error(self.view, self.config, action, np.asarray(matrix, dtype=np.float64), True,
                                       self._expected, exc) from None
        reward = float(out["env_reward"][0])
        truncated = bool(out["truncated"][0])
        self._done = truncated
        if self.render_mode == "human":
            self.render()
        return core.global_state()[0].copy(), reward, False, truncated, self._info(out)

    def render(self) -> np.ndarray | None:
        from petic_env.envs.render import render

        return render(self, self.metadata["render_fps"])
