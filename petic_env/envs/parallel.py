"""PettingZoo parallel environment of the PETIC multi-agent system."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from petic_env.envs.config import EnvConfig, check_reset_options
from petic_env.envs.core import PeticCore
from petic_env.errors import ConfigError
from petic_env.laws import topology as energy_law

__all__ = ["PeticParallelEnv", "env", "parallel_env"]

_SCALARS = frozenset({int, float, bool, np.int8, np.int16, np.int32, np.int64, np.uint8, np.float32, np.float64,
                      np.bool_})


class PeticParallelEnv(ParallelEnv):
    """Leader-following stochastic MAS under PETIC (Yang, An, Zhu), as a PettingZoo ``ParallelEnv``.

    The followers of a scenario learn when to fire their impulse, their
    triggering threshold, their gain, or when to fire and with which gain,
    against a communication cost, optionally inside a safe mode that keeps
    the paper's theorems (``shield``).
    Observations live in the common virtual space (eq. (04)), so UAVs and
    UGVs share one observation space and a policy can be shared.

    ==================  ======================================================
    Import              ``petic_env.parallel_env(...)`` (AEC: ``petic_env.env(...)``)
    Agents              the scenario's followers, ``uav_0, uav_1, ugv_0, ugv_1`` for ``uav_ugv``
    Action space        ``trigger``: ``Discrete(2)``; ``threshold``: ``Box(psi_low, psi_high, (1,))``;
                        ``gain``: ``Box(gain_low, gain_high, (1,))``; ``impulse``: ``Box([0, k_lo], [1, k_hi])``
    Observation space   ``Box(-inf, inf, (2m + 4,), float32)`` (values clipped at :math:`\\pm 10^{30}`; no subnormals)
    State space         ``Box(-inf, inf, (N (2m + 4) + 1,), float32)``
    ==================  ======================================================

    **Step.** One step is one sampling period :math:`\\Delta` of the PETM: at
    the sampling instant the agents that fire gather their neighbours'
    virtual states and apply the impulse (00) (or (000) with the reference
    preset's actuation delay); the SDE is then integrated with ``dt``
    sub-steps to the next sampling instant. The first observation is at
    :math:`t = \\Delta`.

    **Actions** (``action_mode``):

    * ``trigger``: 1 = fire my impulse now, 0 = don't. With
      ``coordination="synchronous"`` all agents fire when any does (the paper's
      centralised PETM).
    * ``threshold``: my :math:`\\psi_2` for the next inter-event interval; I fire
      when :math:`W(y(t)) > \\psi W(y(t_s^i))` (:math:`\\psi_1` of the reference
      preset before my first update).
    * ``gain``: my :math:`k_i` for the next impulse; firing by the PETM.
    * ``impulse``: ``[fire, k_i]``: fire now when ``fire >= 0.5``, with my gain :math:`k_i`.

    **Safe modes** (``docs/environments.md``; coordination is then synchronous: the default
    ``coordination=None`` picks it, an explicit ``"independent"`` is an error):
    ``shield="petm"`` -- the PETM (threshold ``shield_threshold``, rate ``shield_decay_rate``)
    fires whenever its condition holds and a policy can only add impulses;
    ``shield="certified-gains"`` -- gains outside the certified box are replaced by the
    certified ones; ``psi_bounds="certified"`` -- thresholds in the certified range. Theorem 1
    (2 with the delay) then holds whatever the policy does.

    **Observation** of agent ``i``: ``[y_i (m), e_i (m), weight, since, ratio,
    pending]`` -- own virtual state, local consensus error
    :math:`\\sum_j \\bar a_{ij}(y_i - y_j) + \\bar b_i y_i`, energy weight
    :math:`e^{-\\alpha\\tau_i(t)}`, time since my last update,
    :math:`W(y(t))/W(y(t_s^i))`, and 1 before my first update.

    **Reward** of agent ``i`` per step:

    .. math::

        r_i = -\\Big(w_y \\sum_{\\text{sub-steps}} y_i^T P_{ii} y_i\\,dt
              + w_c\\,(\\text{sent}_i + \\text{received}_i) + w_u |\\Delta z_i|^2\\Big)

    (``tracking_weight``, ``communication_weight``, ``effort_weight``); with
    ``reward="log"`` the tracking term is the step's increase of
    :math:`\\ln y_i^TP_{ii}y_i` instead (an episode's sum is the decades of decay), and
    ``terminal_weight`` :math:`w_T` charges :math:`w_T(\\ln q_i(T) - \\ln q_i(\\Delta))` at the last step;
    with ``team_reward=True`` every agent receives the sum over agents. A firing
    agent receives one message per neighbour (plus one from the leader if
    pinned); each neighbour sends one. **Bounds** (:mod:`petic_env.laws.reward`): every agent's reward is
    within :math:`\\pm 10^6` (``REWARD_BOUND``; the team reward, a sum over the :math:`N` followers,
    within :math:`\\pm N \\cdot 10^6`); on the step a path diverges every agent's reward is
    ``DIVERGENCE_PENALTY`` :math:`= -10^6`; observation entries are within :math:`\\pm 10^{30}`.

    **Episode end.** Never terminated (the system has no absorbing state);
    truncated after the last sampling instant of the horizon
    (``horizon``, default the scenario's, 5 s; at most ``max_cycles`` steps), or when the
    path diverges (``infos[agent]["diverged"]`` is then True).

    **Infos** per agent, the same keys at reset and at every step, plain Python
    numbers (no ``None``): ``updates``, ``messages`` (totals), ``step_messages``,
    ``fired``, ``W``, ``energy`` (:math:`\\tau_i(t)`), ``weight``, ``t``,
    ``diverged``, and with a safe mode ``shield_fired`` and ``gains_replaced``; with
    ``infos="lean"`` only ``diverged``, with ``infos="none"`` empty dicts.

    **Returned arrays** are the caller's: the observations of a step are one
    fresh copy (the agents' rows are views of it); ``state()`` returns a copy.

    **Actions out of range**: Box actions (``threshold``, ``gain``, ``impulse``) are clipped into
    their bounds by default (``action_clipping=True``, as Gymnasium's continuous envs do);
    ``action_clipping=False`` refuses them. NaN, inf and a value of the wrong type or shape are refused
    either way, with a :class:`~petic_env.errors.ConfigError` naming ``actions[agent]`` and the value.

    **Reset options**: none (``reset(options=...)`` takes ``None`` or a dict; a key is warned about,
    since PettingZoo's API tests pass one; anything else is a ``ConfigError`` naming ``options``).

    **Arguments**: see :class:`~petic_env.envs.core.EnvConfig` (``scenario``,
    ``controller``, ``action_mode``, ``coordination``, ``horizon``, reward
    weights, ``team_reward``, ``psi_bounds``, ``gain_bounds``, ``model``,
    ``scheme``, ``divergence_bound``, ``noise_block``, ``backend``,
    ``max_cycles``, ``infos``, ``action_clipping``) plus
    ``render_mode``; an unknown argument raises
    :class:`~petic_env.errors.UnknownArgumentError` (a ``TypeError``). ``backend="numba"``
    (default) runs a step as one compiled call; ``"numpy"`` is the reference path
    (``docs/environments.md``).

    **Version history.** v0: initial release; within v0 the compiled step became
    the default, noise blocks grew to 1024 sub-steps, and a reset without a seed
    continues the noise stream instead of dropping the rest of the block
    (episodes after an unseeded reset differ from earlier v0 builds); ``precision="float32"``
    was added (opt-in), then ``flush_subnormals`` (opt-in for float64);
    then observation entries below float32's smallest normal number became signed zeros;
    then, for the RL clients (episodes unchanged): observation and state spaces
    ``Box(-inf, inf)`` instead of ``Box(-1e30, 1e30)``; ``observation_spaces`` /
    ``action_spaces`` dicts; observations that no longer alias ``state()``; unknown
    arguments raise a ``TypeError`` subclass; ``max_cycles``, ``infos="lean"`` and
    ``action_clipping`` added (opt-in); invalid actions (``None`` included) name the agent.
    v0 (after 0.2.0; hostile input and client defaults, episodes of live paths unchanged): ``action_clipping``
    defaults to ``True`` (out-of-range Box actions are clipped, not refused; NaN/inf still refused);
    ``coordination`` defaults to ``None`` (synchronous with a safe mode, else independent); boolean
    arguments take only booleans, numeric ones refuse strings, weights are at most :math:`10^6`; rewards
    within :math:`\\pm 10^6` per agent and :math:`-10^6` on the step a path diverges (it was the
    step's raw cost, up to ~1e23); ``reset(options=...)`` is checked.
    v0 (one compiled env step, issue 22; episodes equal to round-off): ``flush_subnormals`` removed (it
    made no user workload 1.5x faster, docs/benchmarks.md); passing it is an unknown argument.
    v0 (the task suite, issue 23; the default episodes unchanged): ``task=NAME`` (:data:`petic_env.TASKS`,
    ``docs/tasks.md``), and the opt-in ``packet_loss``, ``switching``, ``proximity_radius`` (numpy step only),
    the controller's ``trigger_offset`` and the scenario's ``additive_noise`` / ``leader_input``.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "name": "petic_v0", "is_parallelizable": True,
                "render_fps": 10}

    def __init__(self, render_mode: str | None = None, **config: Any) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError("render_mode", f"expected one of {self.metadata['render_modes']} or None, "
                              f"got {render_mode!r}")
        self.config = EnvConfig.from_kwargs(config, extra=("render_mode",))
        self.render_mode = render_mode
        self.core = PeticCore(self.config, num_envs=1)
        self.possible_agents = list(self.config.scenario.agent_names)
        self.agents: list[str] = []
        self.agent_name_mapping = {a: i for i, a in enumerate(self.possible_agents)}
        # unbounded: entries are clipped at +-1e30 internally, which Box(-inf, inf) contains
        obs_space = spaces.Box(-np.inf, np.inf, (self.core.obs_dim,), np.float32)
        self.observation_spaces = dict.fromkeys(self.possible_agents, obs_space)  # one object: shared
        mode = self.config.action_mode
        low, high = self.config.action_bounds
        self._width = self.config.action_width
        if mode == "trigger":
            act: spaces.Space = spaces.Discrete(2)
            self._expected = "0 or 1 (Discrete(2))"
        elif mode == "impulse":  # [fire, k_i]: fire when fire >= 0.5, with the agent's own gain
            act = spaces.Box(np.array(low, np.float32), np.array(high, np.float32), (2,), np.float32)
            self._expected = f"[fire in [0, 1], gain in [{low[1]}, {high[1]}]] of shape (2,)"
        else:
            act = spaces.Box(np.float32(low[0]), np.float32(high[0]), (1,), np.float32)
            self._expected = f"a number in [{low[0]}, {high[0]}] of shape (1,) or ()"
        self.action_spaces = dict.fromkeys(self.possible_agents, act)
        self._bounds = (np.repeat(low, self.core.N)[None], np.repeat(high, self.core.N)[None])  # (1, width N)
        self._clip = self._bounds if mode != "trigger" and self.config.action_clipping else None
        self._safe = self.config.safe is not None
        self._lean = self.config.infos != "full"
        self._no_infos = self.config.infos == "none"
        self.state_space = spaces.Box(-np.inf, np.inf, (self.core.state_dim,), np.float32)
        self.np_random, self.np_random_seed = seeding.np_random(None)
        self._figure = None
        self._obs: np.ndarray | None = None
        self._agent_keys = frozenset(self.possible_agents)

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start an episode; ``seed`` reseeds the env's noise stream, ``options`` (``None`` or a dict) takes
        no keys: a key is reported by a :class:`UserWarning` naming it and otherwise ignored (PettingZoo's own
        ``parallel_api_test`` and ``api_test`` pass ``{"options": 1}`` and require it to be accepted); anything
        but ``None`` or a dict raises :class:`~petic_env.errors.ConfigError` naming ``options``."""
        check_reset_options(options, (), unknown="warn")
        if seed is not None:
            self.np_random, self.np_random_seed = seeding.np_random(seed)
        self.core.reset(np.ones(1, dtype=bool), [self.np_random])
        self.agents = list(self.possible_agents)
        self._obs = self.core.observations()[0].copy()  # one copy per step; the agents' rows are views of it
        if self._lean:
            return self._obs_dict(), self._lean_infos(False)
        N = self.core.N
        zero_i = [0] * N
        return self._obs_dict(), self._infos(zero_i, zero_i, zero_i, None, False)

    def _obs_dict(self) -> dict[str, np.ndarray]:
        return dict(zip(self.possible_agents, self._obs, strict=True))

    def _lean_infos(self, diverged: bool) -> dict[str, dict]:
        if self._no_infos:
            return {a: {} for a in self.possible_agents}
        return {a: {"diverged": diverged} for a in self.possible_agents}

    def _infos(self, fired: list, sent: list, received: list, energy: tuple | None,
               diverged: bool, shield: tuple | None = None) -> dict[str, dict]:
        """Per-agent infos from Python lists (built once per step, no per-agent numpy calls); with a safe mode
        also ``shield_fired`` and ``gains_replaced`` (``shield`` the two lists; zeros at reset)."""
        core = self.core
        t = float(core.loop.k[0]) * core.scenario.dt
        W = float(core.W()[0])
        if energy is None:  # at reset (the step reports its own)
            sc = core.scenario
            tau = energy_law.energy_consumption(core.loop.t[0], core.controller.energy_offset, core.loop.power,
                                                core.loop.updates[0],
                                                sc.update_cost if sc.energy_model == "per_update" else 0.0)
            energy = (tau.tolist(), core.loop.energy_weights()[0].tolist())
        tau, weight = energy
        upd, msg = core.total_updates[0].tolist(), core.total_messages[0].tolist()
        infos = {a: {"updates": upd[i], "messages": msg[i], "step_messages": sent[i] + received[i],
                     "fired": bool(fired[i]), "W": W, "energy": tau[i], "weight": weight[i], "t": t,
                     "diverged": diverged}
                 for i, a in enumerate(self.possible_agents)}
        if self._safe:
            sf, gr = shield if shield is not None else ([0] * core.N, [0] * core.N)
            for i, a in enumerate(self.possible_agents):
                infos[a]["shield_fired"] = bool(sf[i])
                infos[a]["gains_replaced"] = bool(gr[i])
        return infos

    def _action_row(self, actions: dict[str, Any]) -> np.ndarray:
        """``(1, N)`` float action from the dict, with errors naming the agent (values are checked in the step)."""
        if not isinstance(actions, dict):
            raise ConfigError("actions", f"expected a dict keyed by agent, got {type(actions).__name__}")
        if actions.keys() != self._agent_keys:
            unknown = sorted(set(actions) - set(self.agents), key=str)
            missing = sorted(set(self.agents) - set(actions))
            if unknown:
                raise ConfigError(f"actions[{unknown[0]}]", f"unknown agent; expected the keys {self.agents}")
            raise ConfigError(f"actions[{missing[0]}]", f"missing action; expected the keys {self.agents}")
        vals = [actions[a] for a in self.possible_agents]
        if self._width == 2:  # impulse: the fire entries, then the gains
            pairs = [self._agent_pair(a, v) for a, v in zip(self.possible_agents, vals, strict=True)]
            row = np.array([[p[0] for p in pairs] + [p[1] for p in pairs]], dtype=np.float64)
        elif all(type(v) in _SCALARS for v in vals):  # plain Python/numpy scalars: no per-agent checks needed
            row = np.array([vals], dtype=np.float64)
        else:
            row = np.array([[self._agent_value(a, v) for a, v in zip(self.possible_agents, vals, strict=True)]])
        if self._clip is not None and np.isfinite(row).all():  # NaN and inf are left to the step, which refuses them
            np.clip(row, *self._clip, out=row)
        return row

    def _agent_value(self, agent: str, value: Any) -> float:
        """One agent's action as a float; shape and type errors name the agent and the value passed."""
        try:
            v = np.asarray(value)
        except (TypeError, ValueError):
            v = np.asarray(None)
        if v.dtype.kind not in "biuf":
            raise ConfigError(f"actions[{agent}]", f"expected {self._expected}, got {_shown(value)}")
        if self.config.action_mode == "trigger":
            if v.size != 1:
                raise ConfigError(f"actions[{agent}]", f"expected a scalar 0 or 1, got shape {v.shape}")
        elif v.shape not in ((1,), ()):
            raise ConfigError(f"actions[{agent}]", f"expected shape (1,), got {v.shape}")
        return float(v.reshape(-1)[0])

    def _agent_pair(self, agent: str, value: Any) -> tuple[float, float]:
        """One agent's ``impulse`` action ``[fire, gain]``; shape and type errors name the agent."""
        try:
            v = np.asarray(value)
        except (TypeError, ValueError):
            v = np.asarray(None)
        if v.dtype.kind not in "biuf" or v.shape != (2,):
            raise ConfigError(f"actions[{agent}]", f"expected {self._expected}, got {_shown(value)}")
        return float(v[0]), float(v[1])

    def _value_error(self, actions: dict[str, Any], row: np.ndarray, exc: ConfigError) -> ConfigError:
        """The step's rejection of ``row`` restated for the first agent whose value is invalid, as passed."""
        v = row[0]
        finite = np.isfinite(v)
        if not finite.all():  # NaN and inf first: they are refused whether or not actions are clipped
            bad, what, clipped = ~finite, "NaN or inf", ""
        else:
            if self.config.action_mode == "trigger":
                bad = ~((v == 0) | (v == 1))
            else:
                bad = ~((v >= self._bounds[0][0]) & (v <= self._bounds[1][0]))
            what, clipped = "out of range", " (after clipping)" if self._clip is not None else ""
        hits = np.flatnonzero(bad) % self.core.N  # an impulse row holds the fire entries, then the gains
        if hits.size == 0:  # pragma: no cover - the step and this check agree
            return exc
        agent = self.possible_agents[int(hits[0])]
        return ConfigError(f"actions[{agent}]", f"{what}: expected {self._expected}, got {_shown(actions[agent])}"
                                                + clipped)

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        row = self._action_row(actions)
        core = self.core
        try:
            if core.kernel is not None:  # one compiled call; values checked there
                out = core.step_arrays(row, "actions")
                if self._lean:  # one list conversion
                    reward, trunc, diverged = out.reward[0].tolist(), bool(out.truncated[0]), bool(out.diverged[0])
                else:  # two list conversions, by name
                    r0, trunc, diverged = out.env_lists(0)
                    reward, energy = r0["reward"], (r0["tau"], r0["weight"])
                    fired, sent, received = r0["fired"], r0["sent"], r0["received"]
                    shield = (r0["shield_fired"], r0["gains_replaced"])
            else:
                out = core.step(core.validate_action(row, "actions"), "actions")
                reward = out["reward"][0].tolist()
                fired, sent, received = (out[k][0].tolist() for k in ("fired", "sent", "received"))
                shield = (out["shield_fired"][0].tolist(), out["gains_replaced"][0].tolist())
                energy = None
                trunc, diverged = bool(out["truncated"][0]), bool(out["diverged"][0])
        except ConfigError as exc:
            raise self._value_error(actions, row, exc) from None
        self._obs = core.observations()[0].copy()
        agents = self.agents
        rewards = dict(zip(self.possible_agents, reward, strict=True))
        terminations = dict.fromkeys(agents, False)
        truncations = dict.fromkeys(agents, trunc)
        infos = self._lean_infos(diverged) if self._lean else self._infos(fired, sent, received, energy, diverged,
                                                                             shield)
        obs = self._obs_dict()
        if trunc:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """Global state for centralised critics: every agent's observation and :math:`t/T` (a copy)."""
        return self.core.global_state()[0].copy()

    def render(self) -> np.ndarray | None:
        from petic_env.envs.render import render

        return render(self, self.metadata["render_fps"])

    def close(self) -> None:
        self._figure = None


def _shown(value: Any) -> str:
    """A passed action as the user wrote it: numpy scalars as numbers, arrays as ``array([...])``."""
    if isinstance(value, np.generic):
        return repr(value.item())
    if isinstance(value, np.ndarray):
        return f"array({value.tolist()!r})"
    return repr(value)


def parallel_env(**kwargs: Any) -> PeticParallelEnv:
    """The PETIC ParallelEnv; arguments of :class:`PeticParallelEnv`."""
    return PeticParallelEnv(**kwargs)


def env(**kwargs: Any):  # noqa: ANN201 - PettingZoo AECEnv
    """AEC form of :func:`parallel_env`, through PettingZoo's own conversion."""
    from pettingzoo.utils import parallel_to_aec

    return parallel_to_aec(parallel_env(**kwargs))
