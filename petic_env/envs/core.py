"""Batched environment core shared by the PettingZoo, Gymnasium and vector envs.

:class:`PeticCore` runs ``B`` independent environments as one
:class:`~petic_env.simulate.ClosedLoop` of ``B`` sample paths. Each env step is
one sampling period :math:`\\Delta` of the PETM:

1. at the sampling instant :math:`t = \\iota\\Delta` the agents that fire
   (by action, by their threshold or by the PETM) gather their neighbours'
   virtual states and apply their impulse (00)/(000);
2. the SDE is integrated over :math:`\\Delta` in ``dt`` sub-steps to the next
   sampling instant, where the next observation is taken (before any impulse).

The first observation is taken at :math:`t = \\Delta` (the paper's first
sampling instant; :math:`t_0 \\ne 0`). Every environment draws its Wiener
increments from its own generator in blocks, so a batch of ``B`` equals ``B``
single environments seeded alike, and a single environment equals
:func:`~petic_env.simulate.simulate` with ``paths=1`` on the same seed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import fields
from typing import TYPE_CHECKING

import numpy as np

from petic_env.dynamics import draw_phases
from petic_env.envs.config import (  # noqa: F401 - EnvConfig and the checks of the options, re-exported
    ACTION_MODES,
    BACKENDS,
    COORDINATIONS,
    INFO_LEVELS,
    OBS_CLIP,
    OBS_TINY,
    SHIELDS,
    EnvConfig,
    check_reset_options,
    default_preset,
    firing_rule,
)
from petic_env.errors import ConfigError
from petic_env.impulse import consensus_bracket
from petic_env.laws import impulse as impulse_law
from petic_env.laws import reward as reward_law
from petic_env.laws import sde as sde_law
from petic_env.laws import trigger as trigger_law
from petic_env.simulate import ClosedLoop
from petic_env.trigger import lyapunov_W

if TYPE_CHECKING:  # pragma: no cover
    from petic_env.envs.kernel import StepOutputs

__all__ = ["ACTION_MODES", "BACKENDS", "COORDINATIONS", "INFO_LEVELS", "EnvConfig", "NoiseStreams", "PeticCore",
           "check_reset_options", "default_preset"]

class NoiseStreams:
    """Per-environment Wiener increments, drawn in blocks from each env's own generator.

    Each env's buffer holds what is left of its current block; :meth:`ensure`
    tops up, before a step, the envs with fewer than ``need`` increments left
    (the rest moves to the front and a new block of ``block`` sub-steps is
    drawn behind it), so a step never waits on a generator and the stream of
    increments is exactly the generator's sequence, whatever the block size.
    Refilling loops over the envs whose block is used up, once every
    ``block`` sub-steps, so the amortised cost per step is array work only.

    With ``compiled=True`` (the compiled env step) a refill of
    ``COMPILED_REFILL_MIN`` envs or more runs in one numba call over the envs in
    parallel threads (:func:`~petic_env.envs.kernel.refill_streams`, numba's
    own :class:`numpy.random.Generator` support: the same algorithm, so the
    same numbers, tested), instead of one generator call per env.
    """

    COMPILED_REFILL_MIN = 256

    def __init__(self, B: int, n_noise: int, dt: float, block: int, max_draw: int = 1,
                 compiled: bool = False) -> None:
        self.B, self.n_noise, self.block = B, n_noise, block
        self.compiled = bool(compiled)
        self._typed = None  # numba typed List mirroring self.rngs, built on the first compiled refill
        self._stale: list[int] = []  # its entries replaced in self.rngs since (synced before use)
        self._distinct = False  # whether every env of the typed List has its own generator
        self.max_draw = int(max_draw)
        self.sqrt_dt = math.sqrt(dt)
        self.rngs: list[np.random.Generator] = [np.random.default_rng() for _ in range(B)]
        self.buf = np.zeros((B, block + self.max_draw, n_noise))  # (B, L + q, n_noise)
        self.fill = np.zeros(B, dtype=np.int64)   # valid increments in buf[b]
        self.pos = np.zeros(B, dtype=np.int64)    # next unused one
        self._slack = -1  # a lower bound on min(fill - pos) after the pending draws (-1: unknown)

    def seed(self, index: int, rng: np.random.Generator) -> None:
        """Draw env ``index``'s increments from ``rng`` from now on; the same generator as before
        continues its stream (an unseeded reset), a new one discards what the old one drew."""
        if rng is self.rngs[index]:
            return
        self.rngs[index] = rng
        if self._typed is not None:
            self._stale.append(index)
        self.pos[index] = self.fill[index]  # discard what was drawn from the old stream
        self._slack = -1

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_typed"], state["_stale"] = None, []  # rebuilt from rngs when needed (a typed List does not pickle)
        return state

    def _typed_streams(self):  # noqa: ANN202 - numba typed List or None
        """The generators as a numba typed List for :func:`~petic_env.envs.kernel.refill_streams`, synced
        with :attr:`rngs`; ``None`` when envs share a generator (threads need one generator each)."""
        if self._typed is None or len(self._stale) > self.B // 4:
            from numba.typed import List

            self._typed = List(self.rngs)  # ~25 us per env; replacing an entry costs ~40 us
            self._distinct = len({id(g) for g in self.rngs}) == self.B
        elif self._stale:
            for i in self._stale:
                self._typed[i] = self.rngs[i]
            self._distinct = len({id(g) for g in self.rngs}) == self.B
        self._stale = []
        return self._typed if self._distinct else None

    def ready(self, need: int) -> bool:
        """Whether every env is known to have ``need`` increments left (then :meth:`ensure` only counts them)."""
        return self._slack >= need

    def uncount(self, need: int) -> None:
        """Undo the count of an :meth:`ensure` that found every env ready (:meth:`ready`), for a step that drew nothing."""
        self._slack += need

    def ensure(self, need: int) -> None:
        """Make at least ``need`` (``<= max_draw``) increments available to every env, for a draw of at most ``need``.

        Which envs are topped up depends only on their own consumption, so a
        batch of envs equals single envs seeded alike.
        """
        if self._slack >= need:  # every env still has enough: skip the scan
            self._slack -= need
            return
        left = self.fill - self.pos
        todo = np.flatnonzero(left < need)
        typed = self._typed_streams() if self.compiled and todo.size >= self.COMPILED_REFILL_MIN else None
        if typed is not None:
            from petic_env.envs.kernel import refill_streams

            refill_streams(typed, self.buf, self.pos, self.fill, todo, int(need), int(self.block))
            self._slack = int((self.fill - self.pos).min()) - need
            return
        for b in todo:  # amortised: once per `block` sub-steps per env
            p, f = self.pos[b], self.fill[b]
            rest = f - p
            if rest:
                self.buf[b, :rest] = self.buf[b, p:f]
            while rest < need:  # one block, or more when a block is shorter than a step
                self.rngs[b].standard_normal(out=self.buf[b, rest:rest + self.block])
                rest += self.block
            self.pos[b], self.fill[b] = 0, rest
            left[b] = rest
        self._slack = int(left.min()) - need

    def draw(self, active: np.ndarray) -> np.ndarray:
        """``(B, n_noise)`` increments; only ``active`` envs consume their stream (after :meth:`ensure`)."""
        if np.any(active & (self.pos >= self.fill)):
            self._slack = -1
            self.ensure(1)
            self._slack = -1
        dW = self.buf[np.arange(self.B), self.pos] * self.sqrt_dt
        self.pos += active
        return dW


class PeticCore:
    """``B`` PETIC environments stepped as one batched simulation.

    Observation of agent ``i`` (``obs_dim = 2m + 4``), all in the common virtual space:

    =============  ======  ================================================================
    slice          size    meaning
    =============  ======  ================================================================
    ``y``          m       own virtual state :math:`y_i(t)` (eq. (04))
    ``e``          m       local consensus error :math:`\\sum_j \\bar a_{ij}(y_i - y_j) + \\bar b_i y_i` (bracket of (00))
    ``weight``     1       energy weight :math:`e^{-\\alpha\\tau_i(t)}`
    ``since``      1       time since the agent's last update (since 0 before the first)
    ``ratio``      1       :math:`W(y(t)) / W(y(t_s^i))`, :math:`t_s^i` its last update (0 before the first)
    ``pending``    1       1 before the agent's first update (the PETM then uses :math:`\\psi_1`), else 0
    =============  ======  ================================================================

    Reward of agent ``i`` for a step:

    .. math::

        r_i = -\\Big(w_y \\sum_{\\text{sub-steps}} y_i^T P_{ii} y_i\\,dt
              + w_c\\,(\\text{sent}_i + \\text{received}_i)
              + w_u\\,|\\Delta z_i|^2\\Big)

    with :math:`P_{ii}` the ``(m, m)`` diagonal block of :math:`P`. An agent that
    fires receives one message per neighbour (and one from the leader if
    :math:`\\bar b_i > 0`); each neighbour sends one. Every engine passes each agent's reward through
    :func:`~petic_env.laws.reward.client_reward`: within :math:`\\pm 10^6`, and
    :data:`~petic_env.laws.reward.DIVERGENCE_PENALTY` (:math:`-10^6`) on the step a path diverges.
    """

    def __init__(self, config: EnvConfig, num_envs: int = 1) -> None:
        self.config = config
        self.scenario = sc = config.scenario
        self.controller = c = config.resolved
        if not isinstance(num_envs, int | np.integer) or isinstance(num_envs, bool) or num_envs < 1:
            raise ConfigError("num_envs", f"expected a positive integer, got {num_envs!r}")
        self.B = int(num_envs)
        from petic_env.laws.registry import check_env_engine
        from petic_env.simulate import check_memory

        # every variant the configuration selects must be one this env engine implements, before anything is built
        engine = config.env_engine
        check_env_engine(engine, scenario=sc, controller=c, trigger=firing_rule(config, engine), scheme=config.scheme,
                         action_mode=config.action_mode, reward_mode=config.reward, shield=config.shield,
                         channel=config.channel, channel_delay=config.channel_delay,
                         graph_process=config.graph_process)
        needed = self.memory_estimate(config, self.B)
        check_memory(needed, what=f"{self.B:,} envs", field=self._memory_field(config, self.B, needed),
                     remedies=f"use fewer num_envs or a smaller noise_block (now {config.noise_block}; "
                              f"each env holds noise_block sub-steps of Wiener increments)")
        self.loop = ClosedLoop(sc, c, self.B, model=config.model, scheme=config.scheme,
                               divergence_bound=config.divergence_bound)
        self.N, self.m = self.loop.N, self.loop.m
        #: the switching/proximity graph and lossy channel (numpy step only; None: the scenario's fixed graph)
        self.network = None
        if config.channel != "lossless" or config.graph_process != "fixed" or config.channel_delay != "none":
            from petic_env.envs.network import EnvNetwork

            self.network = EnvNetwork(config, self.B)
        self.obs_dim = reward_law.observation_size(self.m)
        self.state_dim = self.N * self.obs_dim + 1
        self.q = self.loop.period_steps                      # Delta / dt
        self.n_steps = sde_law.horizon_steps(config.T, sc.dt)
        self.n_instants = self.n_steps // self.q             # decisions per episode
        if self.n_instants < 1:
            raise ConfigError("horizon", f"horizon {config.T} is shorter than one sampling period "
                              f"{c.sampling_period}")
        self.P = c.weight_matrix(self.N * self.m)            # (N m, N m)
        blocks = self.P.reshape(self.N, self.m, self.N, self.m)
        self.P_ii = np.stack([blocks[i, :, i, :] for i in range(self.N)])  # (N, m, m)
        self.neighbours = (sc.adjacency > 0).astype(np.int64)             # (N, N): i hears j
        dims = self.loop.space.dims
        self._membership = np.repeat(np.eye(self.N), dims, axis=0)        # (sum n_i, N): coordinate -> agent
        self.in_degree = self.neighbours.sum(axis=1) + (sc.pinning > 0)   # messages received per fire
        self._decision_constants(config)
        self.noise = NoiseStreams(self.B, self.loop.model.n_noise, sc.dt, config.noise_block, self.q,
                                  compiled=config.backend == "numba")
        self.loop.reset(np.random.default_rng(0))
        self._init_episode_state(np.ones(self.B, dtype=bool))
        self.kernel = None
        self._state: np.ndarray | None = None  # global state and W after the last kernel call
        self._W: np.ndarray | None = None
        if config.backend == "numba":
            from petic_env.envs.kernel import EnvKernel

            self.kernel = EnvKernel(self)
            self._run_kernel(0, None, np.zeros(self.B, dtype=bool))  # observation of the initial state

    @staticmethod
    def memory_estimate(config: EnvConfig, num_envs: int) -> int:
        """Bytes ``num_envs`` envs of ``config`` hold: mostly each env's block of Wiener increments
        (``noise_block`` sub-steps), then the state, its delay history and the per-agent episode arrays."""
        sc, c = config.scenario, config.resolved
        D = sc.leader.dim + sum(f.dim for f in sc.followers)
        N, m = sc.num_followers, sc.virtual_dim
        L = impulse_law.delay_grid(c.actuation_delay, sc.dt)[2]
        per_env = (PeticCore.noise_bytes(config) + 8 * D * (3 + L) + 8 * N * 20
                   + 4 * 2 * (N * reward_law.observation_size(m) + 1))
        return int(num_envs * per_env)

    @staticmethod
    def _memory_field(config: EnvConfig, num_envs: int, needed: int) -> str:
        """The argument a memory refusal names: ``noise_block`` when a block larger than the default is what
        makes the envs too big (they would fit with the default), else ``num_envs``."""
        default = next(f.default for f in fields(EnvConfig) if f.name == "noise_block")
        if config.noise_block <= default:
            return "num_envs"
        from petic_env.simulate import available_memory

        avail = available_memory()
        noise = num_envs * PeticCore.noise_bytes(config)
        at_default = needed - noise * (config.noise_block - default) // (config.noise_block + config.period_steps)
        return "noise_block" if avail is not None and at_default <= 0.8 * avail else "num_envs"

    @staticmethod
    def noise_bytes(config: EnvConfig) -> int:
        """Bytes of one env's block of Wiener increments (``noise_block`` plus one period of sub-steps)."""
        sc, c = config.scenario, config.resolved
        q = trigger_law.sampling_steps(c.sampling_period, sc.dt)
        from petic_env.dynamics import noise_channels

        n_noise = sum(noise_channels(sc))  # the multiplicative channels, then the additive noise's
        return 8 * n_noise * (config.noise_block + q)

    def _decision_constants(self, config: EnvConfig) -> None:
        """The action mode's firing rule and the safe modes' constants (shared with the compiled step)."""
        c, safe = config.resolved, config.safe
        mode = config.action_mode
        self.mode_code = ACTION_MODES.index(mode)
        self.rule = trigger_law.rule_code(firing_rule(config))
        self.psi_after = float(safe["threshold"]) if safe and mode != "threshold" else float(c.trigger_threshold)
        self.gamma_gap = float(c.decay_rate - safe["decay_rate"]) if safe else 0.0  # PETM at the safe rate
        box = safe["gain_box"] if safe else None
        self.gain_box = (np.full(self.N, -np.inf), np.full(self.N, np.inf)) if box is None else box
        self.gain_shield = box is not None
        self.certified_gains = np.asarray(c.gains, dtype=np.float64)

    def agent_quads(self) -> np.ndarray:
        """:math:`q_i = y_i^T P_{ii} y_i` per env and agent, ``(B, N)`` (the ``log`` reward's quantity)."""
        y = self.loop.y
        return np.einsum("bim,imn,bin->bi", y, self.P_ii, y)

    # ------------------------------------------------------------------ episode state
    def _init_episode_state(self, mask: np.ndarray) -> None:
        B, N = self.B, self.N
        if not hasattr(self, "instant"):
            self.q_prev = np.ones((B, N))   # q_i at the last observation
            self.q_first = np.ones((B, N))  # q_i at the episode's first observation
            self.instant = np.zeros(B, dtype=np.int64)
            self.last_update_t = np.zeros((B, N))
            self.last_W = np.ones((B, N))
            self.psi = np.ones((B, N))
            self.pending = np.ones((B, N), dtype=bool)
            self.total_updates = np.zeros((B, N), dtype=np.int64)
            self.total_messages = np.zeros((B, N), dtype=np.int64)
            self.square_integral = np.zeros(B)
        self.instant[mask] = 0
        self.square_integral[mask] = 0.0
        self.last_update_t[mask] = 0.0
        self.pending[mask] = True  # psi and W(y(t_s)) from y(0): trigger_law.initial_reference, in reset()
        self.total_updates[mask] = 0
        self.total_messages[mask] = 0

    def reset(self, mask: np.ndarray, seeds: Sequence[np.random.Generator | None] | None = None) -> None:
        """Reset the envs in ``mask`` to :math:`t = 0` and integrate to the first sampling instant.

        ``seeds[b]`` (a Generator) replaces env ``b``'s noise stream when given. With a leader input
        (:class:`~petic_env.scenario.LeaderInput`) each reset env draws its episode's phases from its stream's
        generator first (:func:`petic_env.dynamics.draw_phases`; nothing is drawn without one), so the same seed
        gives the same maneuver on both backends.
        """
        mask = np.asarray(mask, dtype=bool)
        if seeds is not None:
            for b in np.flatnonzero(mask):
                if seeds[b] is not None:
                    self.noise.seed(int(b), seeds[b])
                    if self.network is not None:
                        self.network.seed(int(b), seeds[b])
        if self.network is not None:
            self.network.reset(mask)
        phase = None
        li = self.loop.model.leader_input
        if li is not None:
            phase = np.concatenate([draw_phases(li, self.noise.rngs[int(b)], 1) for b in np.flatnonzero(mask)]
                                   ) if mask.any() else np.zeros((0, li.size))           # (mask.sum(), K)
        self.loop.reset_paths(mask, phase=phase)
        self._init_episode_state(mask)
        if self.kernel is not None:
            self._run_kernel(0, None, mask)
            return
        self.noise.ensure(self.q)
        y0 = self.loop.y.reshape(self.B, -1)                                    # (B, N m)
        W0, psi0 = trigger_law.initial_reference(np.einsum("bk,kl,bl->b", y0, self.P, y0),
                                                 self.controller.decay_rate, self.controller.initial_threshold)
        self.last_W[mask] = W0[mask, None]                                      # eq. (007)
        self.psi[mask] = psi0
        self._integrate(self.q, mask)
        q = self.agent_quads()
        self.q_prev[mask] = q[mask]
        self.q_first[mask] = q[mask]

    def _integrate(self, n: int, active: np.ndarray) -> np.ndarray:
        """``n`` sub-steps for the ``active`` envs; returns the tracking cost ``(B, N)``.

        Also accumulates :math:`\\int |y|^2 dt` of the episode in :attr:`square_integral` ``(B,)``.
        """
        cost = np.zeros((self.B, self.N))
        dt = self.scenario.dt
        for _ in range(n):
            self.loop.step(self.noise.draw(active & self.loop.alive), active)
            y = self.loop.y                                                     # (B, N, m)
            cost += reward_law.tracking_increment(np.einsum("bim,imn,bin->bi", y, self.P_ii, y), dt)
            self.square_integral += np.where(active & self.loop.alive,
                                             reward_law.tracking_increment(np.einsum("bim,bim->b", y, y), dt), 0.0)
        return np.where(active[:, None], cost, 0.0)

    # ------------------------------------------------------------------ observation
    def W(self) -> np.ndarray:
        """:math:`W(y(t))` per env, ``(B,)``."""
        if self._W is not None:
            return self._W
        return lyapunov_W(self.loop.y, self.P, self.controller.decay_rate, self.loop.t)  # (B,)

    def _run_kernel(self, phase: int, action: np.ndarray | None, mask: np.ndarray | None,
                    field_name: str = "action", scratch: bool = False) -> tuple:
        if mask is not None:
            mask = np.ascontiguousarray(mask, dtype=bool)
        bad, out = self.kernel(self, phase, action, mask, scratch)
        if bad >= 0:  # an invalid action: nothing changed; the checker names it
            self.validate_action(action, field_name)
            raise AssertionError("the kernel and validate_action disagree on an action")  # pragma: no cover
        self._state, self._W = out.state, out.W
        return out

    def observations(self) -> np.ndarray:
        """``(B, N, obs_dim)`` float32 observations (table in the class docstring)."""
        if self._state is not None:  # a view of the compiled step's global state
            return self._state[:, :self.N * self.obs_dim].reshape(self.B, self.N, self.obs_dim)
        loop = self.loop
        t = loop.t[:, None]                                                      # (B, 1)
        with np.errstate(over="ignore", invalid="ignore"):
            ratio = reward_law.w_ratio(self.W()[:, None], self.last_W, OBS_CLIP)  # (B, N)
        fields = {"y": loop.y, "e": consensus_bracket(loop.y, self._H if self.network is None else self._graph_H()),           # (B, N, m) each
                  "weight": loop.energy_weights(), "since": t - self.last_update_t, "ratio": ratio,
                  "pending": self.pending}                                        # (B, N) each
        obs = np.empty((self.B, self.N, self.obs_dim))                            # (B, N, obs_dim)
        for name, where in reward_law.observation_layout(self.m).items():
            obs[..., where] = fields[name].reshape(self.B, self.N, -1)
        # clipped, and no float32 subnormals: each one costs a network layer a microcode assist
        return reward_law.observation_entry(obs, OBS_CLIP).astype(np.float32)

    def _positions(self) -> np.ndarray:
        """``(B, N, 3)`` follower positions (:func:`petic_env.envs.network.follower_positions`)."""
        from petic_env.envs.network import follower_positions

        return follower_positions(self.loop.space, self.loop.x[:, self.loop.n0:])

    def _graphs(self) -> tuple[np.ndarray, np.ndarray]:
        """``(B, N, N)`` weights and ``(B, N)`` pinning of each env's graph now (:class:`EnvNetwork`)."""
        return self.network.graphs(self._positions() if self.network.proximity is not None else None)

    def _graph_H(self) -> np.ndarray:
        """``(B, N, N)``: :math:`\\mathcal{L} + B` of each env's graph now (every message delivered)."""
        from petic_env.topology import consensus_matrices

        return consensus_matrices(*self._graphs())

    @property
    def _H(self) -> np.ndarray:
        """:math:`\\mathcal{L} + B`, the closed loop's."""
        return self.loop._H

    def global_state(self, obs: np.ndarray | None = None) -> np.ndarray:
        """``(B, N*obs_dim + 1)``: every agent's observation and :math:`t / T`."""
        if obs is None and self._state is not None:
            return self._state
        obs = self.observations() if obs is None else obs
        frac = (self.loop.t / self.config.T)[:, None].astype(np.float32)
        return np.concatenate([obs.reshape(self.B, -1), frac], axis=1)

    # ------------------------------------------------------------------ step
    def decide(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray]:
        """For a validated action (``(B, N)``; ``(B, 2N)`` ``[fire..., gains...]`` for ``impulse``): the fire mask
        ``(B, N)``, the gains override (or ``None``), and ``(B, N)`` flags of the shields: fired by the PETM alone,
        gains replaced by the certified ones."""
        mode, N = self.config.action_mode, self.N
        want = action[:, :N]                                                     # (B, N) the fire entries
        psi = self.psi
        if self.gamma_gap:  # the safe modes' PETM runs at their certified rate
            psi = trigger_law.rescaled_threshold(psi, self.gamma_gap, self.loop.t[:, None] - self.last_update_t)
        fire = trigger_law.fires(self.rule, self.W()[:, None], psi, self.last_W, want,
                                 self.controller.trigger_offset)                 # (B, N), eps: mixed threshold
        gains = action if mode == "gain" else action[:, N:] if mode == "impulse" else None
        if self.config.coordination == "synchronous":
            fire = np.broadcast_to(fire.any(axis=1, keepdims=True), fire.shape).copy()
        fire &= self.loop.alive[:, None]
        asked = trigger_law.fires(trigger_law.rule_code("action"), 0.0, 1.0, 1.0, want)
        shield_fired = fire & ~np.broadcast_to(asked.any(axis=1, keepdims=True), fire.shape) \
            if self.rule == trigger_law.rule_code("shielded") else np.zeros_like(fire)
        replaced = np.zeros_like(fire)
        if gains is not None and self.gain_shield:
            ok = impulse_law.gains_in_box(gains, *self.gain_box).all(axis=1, keepdims=True)  # (B, 1)
            gains = impulse_law.shielded_gains(gains, ok, self.certified_gains)
            replaced = fire & ~ok
        return fire, gains, shield_fired, replaced

    def step_arrays(self, action: np.ndarray, field_name: str = "action", scratch: bool = False) -> StepOutputs:
        """The compiled step (``backend="numba"``) and its results by name
        (:class:`~petic_env.envs.kernel.StepOutputs`; ``scratch``: see :class:`EnvKernel.__call__
        <petic_env.envs.kernel.EnvKernel.__call__>`); an invalid action raises :class:`ConfigError` and
        changes nothing."""
        a = action if (type(action) is np.ndarray and action.dtype == np.float64
                       and action.flags.c_contiguous) else np.ascontiguousarray(action, dtype=np.float64)
        return self._run_kernel(1, a, None, field_name, scratch)

    def step(self, action: np.ndarray, field_name: str = "action") -> dict[str, np.ndarray]:
        """Advance every env one sampling period; ``action`` is ``(B, N)`` (from :meth:`check_action`).

        Returns a dict of ``(B, N)`` arrays (``reward``, ``fired``, ``sent``,
        ``received``, ``step_messages`` = sent + received, ``effort``, ``tracking``, and the
        episode's ``updates`` and ``messages`` so far) and ``(B,)`` arrays (``env_reward``, the sum
        of the agents' rewards, or the team reward; ``t`` after the step; ``truncated``,
        ``diverged``). The arrays are the step's own (later steps do not change them).
        """
        if self.kernel is not None:
            return self.step_arrays(action, field_name).as_dict()
        self.noise.ensure(self.q)
        fire, gains, shield_fired, replaced = self.decide(action)
        t = self.loop.t.copy()
        hears, in_degree, H, bracket = self.neighbours[None], self.in_degree, None, None
        if self.network is not None:  # this instant's graph and the messages that arrive
            A_t, b_t = self._graphs()                                            # (B, N, N), (B, N)
            hears = A_t > 0
            in_degree = hears.sum(axis=2) + (b_t > 0)                            # (B, N)
            if self.network.delay:  # the neighbours' states of d_ij instants ago
                bracket = self.network.delayed_bracket(fire, self.loop.y, A_t, b_t)  # (B, N, m)
            else:
                H = self.network.impulse_matrices(fire, A_t, b_t)                # (B, N, N)
        jump = self.loop.apply_impulse(fire, gains=gains, H=H, bracket=bracket)  # (B, sum n_i)
        effort = reward_law.effort_increment(jump) @ self._membership           # (B, N): |dz_i|^2
        fired_any = fire.any(axis=1)
        if fired_any.any():
            W_post = lyapunov_W(self.loop.y, self.P, self.controller.decay_rate, t)  # (B,)
            new_psi = action if self.config.action_mode == "threshold" else self.psi_after
            self.last_W, self.psi = trigger_law.reference_after_event(fire, W_post[:, None], new_psi, self.last_W,
                                                                      self.psi)            # eq. (07)
            self.last_update_t, self.pending = trigger_law.clock_after_event(fire, t[:, None], self.last_update_t,
                                                                             self.pending)
        received = reward_law.received(fire, in_degree)                          # (B, N)
        sent = reward_law.sent_to(fire[:, :, None], hears).sum(axis=1)           # (B, N): to firing a
        step_messages = reward_law.messages(sent, received)
        self.total_updates += fire
        self.total_messages += step_messages
        self.instant += 1
        last = self.instant >= self.n_instants
        # every env takes q sub-steps, except those on their last instant, which take
        # the remainder r of the ceil(T/dt)-step grid (0 <= r < q)
        r = self.n_steps - self.n_instants * self.q
        everyone = np.ones(self.B, dtype=bool)
        tracking = self._integrate(r, everyone) if r else np.zeros((self.B, self.N))
        tracking += self._integrate(self.q - r, ~last)
        c = self.config
        q = self.agent_quads()
        if c.reward == "log":
            tracking = reward_law.log_increase(self.q_prev, q)
        self.q_prev = q
        reward = reward_law.reward(c.tracking_weight, c.communication_weight, c.effort_weight, tracking,
                                   step_messages, effort)
        end = reward_law.episode_end(last, self.loop.alive)                      # (B,)
        if self.network is not None:
            self.network.advance(~end)  # the graph of the next instant (the next observation shows it)
        with np.errstate(invalid="ignore", over="ignore"):  # an overflowed path: its reward is the penalty
            reward = np.where(end[:, None], reward_law.with_terminal(reward, c.terminal_weight,
                                                                     reward_law.log_increase(self.q_first, q)), reward)
        reward = reward_law.client_reward(reward, ~self.loop.alive[:, None])  # what clients see: bounded
        env_reward = reward.sum(axis=1)
        reward = reward_law.agent_reward(reward, env_reward[:, None], bool(c.team_reward))
        return {"reward": reward, "effort": effort, "tracking": tracking, "fired": fire, "sent": sent,
                "received": received, "step_messages": step_messages, "updates": self.total_updates.copy(),
                "messages": self.total_messages.copy(), "shield_fired": shield_fired, "gains_replaced": replaced,
                "env_reward": env_reward, "t": self.loop.t, "truncated": end, "diverged": ~self.loop.alive}

    # ------------------------------------------------------------------ actions
    @property
    def action_shape(self) -> tuple[int, int]:
        """``(B, N)``, or ``(B, 2N)`` for ``impulse`` (the fire entries, then the gains)."""
        return (self.B, self.N * self.config.action_width)

    def check_action(self, action: np.ndarray, field_name: str = "action") -> np.ndarray:
        """The ``(B, N)`` (``impulse``: ``(B, 2N)``) action for :meth:`step`: fully checked here on the numpy
        path; on the compiled path only its shape (the kernel checks the values before it changes anything)."""
        if self.kernel is None:
            return self.validate_action(action, field_name)
        a = np.asarray(action)
        if a.shape != self.action_shape:
            raise ConfigError(field_name, f"expected shape {self.action_shape}, got {a.shape}")
        if a.dtype.kind not in "biuf":
            return self.validate_action(a, field_name)
        return a

    def validate_action(self, action: np.ndarray, field_name: str = "action") -> np.ndarray:
        """The checked action: finite, in range, integers 0/1 for ``trigger``."""
        a = np.asarray(action)
        if a.shape != self.action_shape:
            raise ConfigError(field_name, f"expected shape {self.action_shape}, got {a.shape}")
        mode = self.config.action_mode
        if a.dtype.kind not in "biuf":
            expected = "0 or 1" if mode == "trigger" else "floats"
            raise ConfigError(field_name, f"expected numbers ({expected}), got an array of {a.dtype} "
                                          f"({a.reshape(-1)[:4].tolist()})")
        if mode == "trigger":
            if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
                raise ConfigError(field_name, "NaN or inf in a trigger action; expected 0 or 1")
            ok = (a == 0) | (a == 1)
            if not np.all(ok):
                raise ConfigError(field_name, f"trigger actions must be 0 or 1, got {_entries(a, ~ok)}")
            return a.astype(np.int64)
        a = a.astype(np.float64)
        if not np.all(np.isfinite(a)):
            raise ConfigError(field_name, f"NaN or inf in the action: {_entries(a, ~np.isfinite(a))}")
        low, high = self.config.action_bounds
        lo, hi = np.repeat(low, self.N), np.repeat(high, self.N)  # (width N,): per entry
        bad = (a < lo) | (a > hi)
        if np.any(bad):
            what = f"[{low[0]}, {high[0]}]" if len(low) == 1 else \
                f"[{low[0]}, {high[0]}] (fire entries) and [{low[1]}, {high[1]}] (gains)"
            raise ConfigError(field_name, f"{mode} actions must lie in {what}, got {_entries(a, bad)}")
        return a


def _entries(a: np.ndarray, bad: np.ndarray) -> str:
    """The ``bad`` entries of a ``(B, N)`` action with their (env, agent) positions, integers shown as such."""
    idx = np.argwhere(bad)[:4]
    vals = [a[tuple(i)].item() for i in idx]
    vals = [int(v) if isinstance(v, float) and v.is_integer() else v for v in vals]
    where = ", ".join(f"{v!r} at {'agent ' + str(i[1]) if a.shape[0] == 1 else 'env, agent ' + str(tuple(i.tolist()))}"
                      for v, i in zip(vals, idx, strict=True))
    more = int(bad.sum()) - len(vals)
    return where + (f" (and {more} more)" if more > 0 else "")
