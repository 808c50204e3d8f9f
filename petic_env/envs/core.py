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

Every constant of the step (graph, :math:`\\mathcal{L} + B`, :math:`P` and its blocks, thresholds, the firing
rule, the time grid, the safe modes' constants, the reward's weights, the observation layout, the compiled
step's sparse rows) is in one frozen :class:`EnvStepPlan`, built from the configuration alone by
:func:`env_step_plan`: :class:`PeticCore` takes its constants from it and the compiled step
(:class:`~petic_env.envs.kernel.EnvKernel`) is built from it, its state bound by name
(:meth:`PeticCore.state_arrays`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields, is_dataclass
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

__all__ = ["ACTION_MODES", "BACKENDS", "COORDINATIONS", "INFO_LEVELS", "EnvConfig", "EnvStepPlan", "NoiseStreams",
           "PeticCore", "RewardWeights", "StepRows", "check_reset_options", "default_preset", "env_step_plan"]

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


# ---------------------------------------------------------------------- the env step's constants
def _frozen(a: np.ndarray, dtype: type | None = None) -> np.ndarray:
    """A read-only copy of ``a`` (the plan's arrays are never written; a copy, so nothing it came from is frozen)."""
    a = np.array(a, dtype=dtype)
    a.flags.writeable = False
    return a


def _sym_triplets(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Upper-triangle nonzeros of the symmetric ``P``: rows, columns and values (doubled off the diagonal),
    so that :math:`y^T P y = \\sum_p v_p y_{k_p} y_{l_p}`."""
    P = np.asarray(P, dtype=np.float64)
    k, l = np.nonzero(np.triu(P) != 0.0)  # noqa: E741
    v = np.where(k == l, P[k, l], 2.0 * P[k, l])
    return k.astype(np.int64), l.astype(np.int64), v


def _same(a: object, b: object) -> bool:
    """Plan equality: arrays bit for bit (dtype, shape, bytes), nested plans field by field, the rest by ``==``."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                and a.shape == b.shape and a.tobytes() == b.tobytes())
    if is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(_same(getattr(a, f.name), getattr(b, f.name)) for f in fields(a))
    if isinstance(a, tuple):
        return isinstance(b, tuple) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return type(a) is type(b) and a == b


class _PlanEquality:
    """``==`` by :func:`_same` (the dataclasses' own ``==`` cannot compare arrays); unhashable."""

    def __eq__(self, other: object) -> bool:
        return type(other) is type(self) and _same(self, other)

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class RewardWeights:
    """The reward's weights by name (:func:`petic_env.laws.reward.reward`; EnvConfig's ``*_weight``)."""

    tracking: float
    communication: float
    effort: float
    terminal: float


@dataclass(frozen=True, eq=False)
class StepRows(_PlanEquality):
    """The compiled step's sparse rows and layout sizes (names as the fields of
    :class:`petic_env.envs.kernel.EnvPlan`), from the closed loop's :class:`~petic_env.engines.plan.KernelPlan`
    and the plan's graph and quadratic forms. Read-only arrays.

    ``ell`` and ``step_ptr, step_cols, ca, cg, ch``: the drift/diffusion rows (:func:`~petic_env.engines.plan.step_pattern`);
    ``term_*``: the nonlinearity terms; ``E_*, cz`` / ``Y_*, yc`` / ``M_*, mc``: the read-outs and the impulse map
    (CSR); ``snd_ptr, snd_idx``: row ``i`` the agents that hear ``i``; ``H_*``: :math:`\\mathcal{L} + B` by rows;
    ``qk, ql, qv``: the upper triangle of :math:`P`, ``ck, cl, cv`` that of each :math:`P_{ii}` (entries
    ``cptr[i] .. cptr[i + 1]``); ``add_*, in_*``: the exogenous terms (:meth:`KernelPlan.exogenous_rows
    <petic_env.engines.plan.KernelPlan.exogenous_rows>`).
    """

    # the closed loop's scalars
    D: int
    nz: int
    ny: int
    n0: int
    n_noise: int
    n_terms: int
    form: int
    lag_int: int
    lag_frac: float
    L: int
    alpha: float
    e_offset: float
    upd_cost: float
    eps: float
    has_exo: bool
    has_in: bool
    ell: bool
    # per agent
    gains: np.ndarray
    power: np.ndarray
    # rows
    step_ptr: np.ndarray
    step_cols: np.ndarray
    ca: np.ndarray
    cg: np.ndarray
    ch: np.ndarray
    term_in: np.ndarray
    term_code: np.ndarray
    term_amp: np.ndarray
    term_rate: np.ndarray
    term_row: np.ndarray
    noise_index: np.ndarray
    E_ptr: np.ndarray
    E_idx: np.ndarray
    E_val: np.ndarray
    cz: np.ndarray
    Y_ptr: np.ndarray
    Y_idx: np.ndarray
    Y_val: np.ndarray
    yc: np.ndarray
    M_ptr: np.ndarray
    M_idx: np.ndarray
    M_val: np.ndarray
    mc: np.ndarray
    agent_of: np.ndarray
    snd_ptr: np.ndarray
    snd_idx: np.ndarray
    H_ptr: np.ndarray
    H_idx: np.ndarray
    H_val: np.ndarray
    qk: np.ndarray
    ql: np.ndarray
    qv: np.ndarray
    ck: np.ndarray
    cl: np.ndarray
    cv: np.ndarray
    cptr: np.ndarray
    add_ptr: np.ndarray
    add_ch: np.ndarray
    add_val: np.ndarray
    in_ptr: np.ndarray
    in_idx: np.ndarray
    in_val: np.ndarray
    in_row: np.ndarray
    in_amp: np.ndarray
    in_freq: np.ndarray


@dataclass(frozen=True, eq=False)
class EnvStepPlan(_PlanEquality):
    """Every constant of the env step of one :class:`EnvConfig`, built once by :func:`env_step_plan`.

    :class:`PeticCore` takes its constants from it (the numpy step) and
    :class:`~petic_env.envs.kernel.EnvKernel` packs it (the compiled step), so each is derived in one place.
    Frozen, its arrays read-only; two plans of the same configuration compare equal (arrays bit for bit).

    Attributes
    ----------
    model, scheme, action_mode, reward_mode
        The configuration's choices (``reward_mode`` one of :data:`~petic_env.laws.reward.REWARD_MODES`).
    N, m, D, obs_dim, state_dim
        Agents, virtual dimension, stacked state size, one agent's observation, the global state.
    dt, T, q, n_steps, n_instants, remainder
        The sub-step, the horizon, sub-steps per sampling period :math:`\\Delta/dt`, sub-steps of the horizon
        :math:`\\lceil T/dt \\rceil`, decisions per episode, and the last instant's sub-steps ``n_steps -
        n_instants q`` (``0 <= remainder < q``).
    neighbours, H, in_degree, membership
        ``(N, N)`` int: agent ``i`` hears ``j``; ``(N, N)`` :math:`\\mathcal{L} + B`; ``(N,)`` messages received
        per fire (neighbours and the leader); ``(sum n_i, N)`` the agent of each error coordinate.
    P, P_ii
        ``(Nm, Nm)`` :math:`P` of :math:`W = e^{\\gamma t} y^T P y` and its ``(N, m, m)`` diagonal blocks.
    mode_code, rule
        The action mode's index in :data:`ACTION_MODES` and the firing rule's code
        (:func:`~petic_env.envs.config.firing_rule`, :func:`petic_env.laws.trigger.rule_code`).
    psi1, psi_after, gamma, gamma_gap, eps
        :math:`\\psi_1`; the threshold after an agent's first update (the safe mode's, or the preset's
        :math:`\\psi_2`); :math:`\\gamma`; the safe modes' rate gap :math:`\\gamma - \\gamma_s` (0 without one);
        the mixed threshold's :math:`\\varepsilon`.
    gain_shield, gain_box, certified_gains
        Whether proposed gains are checked against the certified box ``(lo, hi)`` (each ``(N,)``, infinite
        without a box), and the preset's gains that replace them.
    action_low, action_high
        One agent's action entries' bounds (:attr:`EnvConfig.action_bounds`).
    synchronous, team_reward
        ``coordination == "synchronous"``; every agent gets the team's reward.
    weights, use_q
        The reward's weights by name; whether the step tracks :math:`q_i = y_i^T P_{ii} y_i` (``log`` reward
        or a terminal term).
    obs_layout
        ``(name, start)`` of each observation field in an agent's entries
        (:func:`petic_env.laws.reward.observation_layout`).
    divergence_bound
        A path with :math:`\\max |S|` beyond it is stopped.
    rows
        The compiled step's sparse rows (:class:`StepRows`).
    """

    model: str
    scheme: str
    action_mode: str
    reward_mode: str
    N: int
    m: int
    D: int
    obs_dim: int
    state_dim: int
    dt: float
    T: float
    q: int
    n_steps: int
    n_instants: int
    remainder: int
    neighbours: np.ndarray
    H: np.ndarray
    in_degree: np.ndarray
    membership: np.ndarray
    P: np.ndarray
    P_ii: np.ndarray
    mode_code: int
    rule: int
    psi1: float
    psi_after: float
    gamma: float
    gamma_gap: float
    eps: float
    gain_shield: bool
    gain_box: tuple[np.ndarray, np.ndarray]
    certified_gains: np.ndarray
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    synchronous: bool
    team_reward: bool
    weights: RewardWeights
    use_q: bool
    obs_layout: tuple[tuple[str, int], ...]
    divergence_bound: float
    rows: StepRows

    def obs_offset(self, name: str) -> int:
        """Where observation field ``name`` starts in an agent's entries."""
        return dict(self.obs_layout)[name]


def env_step_plan(config: EnvConfig) -> EnvStepPlan:
    """The :class:`EnvStepPlan` of ``config``: its scenario (``config.scenario``), its controller
    (``config.resolved``, the safe modes' constants from ``config.safe``) and its options. No env is built.

    Raises
    ------
    ConfigError
        ``horizon``: a horizon shorter than one sampling period.
    """
    from petic_env.engines.plan import KernelPlan, csr, step_pattern
    from petic_env.topology import consensus_matrix

    sc, c, safe = config.scenario, config.resolved, config.safe
    mode = config.action_mode
    kp = KernelPlan.build(sc, c, model=config.model)
    space = kp.model.space
    N, m, q = space.N, space.m, kp.q
    n_steps = sde_law.horizon_steps(config.T, sc.dt)
    n_instants = n_steps // q                                           # decisions per episode
    if n_instants < 1:
        raise ConfigError("horizon", f"horizon {config.T} is shorter than one sampling period "
                          f"{c.sampling_period}")
    P = c.weight_matrix(N * m)                                          # (N m, N m)
    blocks = P.reshape(N, m, N, m)
    P_ii = np.stack([blocks[i, :, i, :] for i in range(N)])             # (N, m, m)
    neighbours = (sc.adjacency > 0).astype(np.int64)                    # (N, N): i hears j
    in_degree = neighbours.sum(axis=1) + (sc.pinning > 0)               # messages received per fire
    H = consensus_matrix(sc.adjacency, sc.pinning)                      # L + B
    # the safe modes (EnvConfig._resolve_safe_modes): the PETM at the safe rate, the certified gain box
    psi_after = float(safe["threshold"]) if safe and mode != "threshold" else float(c.trigger_threshold)
    gamma_gap = float(c.decay_rate - safe["decay_rate"]) if safe else 0.0
    box = safe["gain_box"] if safe else None
    gain_box = (np.full(N, -np.inf), np.full(N, np.inf)) if box is None else box
    low, high = config.action_bounds
    layout = reward_law.observation_layout(m)
    # the compiled step's rows
    ell, ptr, cols, (ca, cg, ch) = step_pattern(kp)
    ti, _, ta, tr, tc = kp.terms
    snd = csr(neighbours.T)                 # row i: the agents a that hear i (i sends to them)
    Hr = csr(H)                             # row i of L + B, its nonzeros in ascending column
    qk, ql, qv = _sym_triplets(P)
    tri = [_sym_triplets(P_ii[a]) for a in range(N)]
    row_arrays = dict(
        gains=np.asarray(kp.gains, float), power=np.asarray(kp.power, float),
        step_ptr=ptr, step_cols=np.ascontiguousarray(cols.ravel()), ca=np.ascontiguousarray(ca.ravel()),
        cg=np.ascontiguousarray(cg.ravel()), ch=np.ascontiguousarray(ch.ravel()),
        term_in=ti, term_code=tc, term_amp=ta, term_rate=tr, term_row=kp.term_row(), noise_index=kp.noise_index,
        **dict(zip(("E_ptr", "E_idx", "E_val"), csr(kp.E), strict=True)), cz=np.asarray(kp.c, float),
        **dict(zip(("Y_ptr", "Y_idx", "Y_val"), csr(kp.Y), strict=True)), yc=np.asarray(kp.yc, float),
        **dict(zip(("M_ptr", "M_idx", "M_val"), csr(kp.M), strict=True)), mc=np.asarray(kp.mc, float),
        agent_of=kp.agent_of, snd_ptr=snd[0], snd_idx=snd[1], H_ptr=Hr[0], H_idx=Hr[1], H_val=Hr[2],
        qk=qk, ql=ql, qv=qv, ck=np.concatenate([t[0] + a * m for a, t in enumerate(tri)]),
        cl=np.concatenate([t[1] + a * m for a, t in enumerate(tri)]), cv=np.concatenate([t[2] for t in tri]),
        cptr=np.concatenate([[0], np.cumsum([len(t[2]) for t in tri])]).astype(np.int64), **kp.exogenous_rows())
    rows = StepRows(
        D=int(kp.D), nz=int(kp.E.shape[0]), ny=int(kp.Y.shape[0]), n0=int(kp.model.n0),
        n_noise=int(kp.model.n_noise), n_terms=int(kp.n_terms), form=int(kp.form), lag_int=int(kp.lag_int),
        lag_frac=float(kp.lag_frac), L=int(kp.hist_len), alpha=float(kp.alpha), e_offset=float(kp.offset),
        upd_cost=float(kp.update_cost), eps=float(kp.eps), has_exo=bool(kp.n_add or kp.leader_input is not None),
        has_in=kp.leader_input is not None, ell=bool(ell),
        **{name: _frozen(a) for name, a in row_arrays.items()})
    obs_dim = reward_law.observation_size(m)
    return EnvStepPlan(
        model=config.model, scheme=config.scheme, action_mode=mode, reward_mode=config.reward,
        N=int(N), m=int(m), D=int(kp.D), obs_dim=int(obs_dim), state_dim=int(N * obs_dim + 1),
        dt=sc.dt, T=config.T, q=int(q), n_steps=int(n_steps), n_instants=int(n_instants),
        remainder=int(n_steps - n_instants * q),
        neighbours=_frozen(neighbours), H=_frozen(H), in_degree=_frozen(in_degree, np.int64),
        membership=_frozen(np.repeat(np.eye(N), space.dims, axis=0)), P=_frozen(P), P_ii=_frozen(P_ii),
        mode_code=ACTION_MODES.index(mode), rule=trigger_law.rule_code(firing_rule(config)),
        psi1=float(c.initial_threshold), psi_after=psi_after, gamma=float(c.decay_rate), gamma_gap=gamma_gap,
        eps=float(c.trigger_offset), gain_shield=box is not None,
        gain_box=(_frozen(gain_box[0]), _frozen(gain_box[1])), certified_gains=_frozen(c.gains, np.float64),
        action_low=tuple(low), action_high=tuple(high), synchronous=config.coordination == "synchronous",
        team_reward=bool(config.team_reward),
        weights=RewardWeights(config.tracking_weight, config.communication_weight, config.effort_weight,
                              config.terminal_weight),
        use_q=config.reward == "log" or config.terminal_weight > 0,
        obs_layout=tuple((name, int(sl.start)) for name, sl in layout.items()),
        divergence_bound=config.divergence_bound, rows=rows)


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
        #: every constant of the step (:func:`env_step_plan`); the attributes below are the plan's
        self.plan = plan = env_step_plan(config)
        self.obs_dim, self.state_dim = plan.obs_dim, plan.state_dim
        self.q, self.n_steps, self.n_instants = plan.q, plan.n_steps, plan.n_instants  # Delta / dt; decisions
        self.P, self.P_ii = plan.P, plan.P_ii                                # (N m, N m), (N, m, m)
        self.neighbours, self.in_degree = plan.neighbours, plan.in_degree   # (N, N): i hears j; (N,)
        self._membership = plan.membership                                  # (sum n_i, N): coordinate -> agent
        self.mode_code, self.rule = plan.mode_code, plan.rule              # the action mode's firing rule
        # the safe modes' constants: the threshold after the first update, the PETM's rate gap, the gain box
        self.psi_after, self.gamma_gap = plan.psi_after, plan.gamma_gap
        self.gain_box, self.gain_shield, self.certified_gains = plan.gain_box, plan.gain_shield, plan.certified_gains
        self.noise = NoiseStreams(self.B, self.loop.model.n_noise, sc.dt, config.noise_block, self.q,
                                  compiled=config.backend == "numba")
        self.loop.reset(np.random.default_rng(0))
        self._init_episode_state(np.ones(self.B, dtype=bool))
        self.kernel = None
        self._state: np.ndarray | None = None  # global state and W after the last kernel call
        self._W: np.ndarray | None = None
        if config.backend == "numba":
            from petic_env.envs.kernel import EnvKernel

            self.kernel = EnvKernel(plan, self.B)
            self._bind_kernel()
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
        loop, bound = self.loop, self._kernel_bound
        if (loop.S.base is not self.kernel.S_T or bound[0] is not loop.k or bound[1] is not self.noise.buf
                or bound[2] is not self.last_W or bound[3] is not loop.phase or self.kernel.state is None):
            self._bind_kernel()  # the state arrays were replaced (ClosedLoop.reset, a copy or an unpickled env)
        bad, out = self.kernel(phase, action, mask, self.noise, scratch)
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
        """:math:`\\mathcal{L} + B` (the plan's; the closed loop's is the same matrix)."""
        return self.plan.H

    # ------------------------------------------------------------------ the compiled step's state
    #: the arrays the compiled step was last bound to (k, the noise buffer, last_W, the phases; none yet)
    _kernel_bound: tuple = (None, None, None, None)

    def state_arrays(self) -> dict[str, np.ndarray | None]:
        """The episode's state arrays by name (the fields of :class:`~petic_env.envs.kernel.EnvState` but
        ``W_cur``, the kernel's own): the loop's state ``S`` ``(B, D)``, its step ``kstep``, updates ``upd``,
        ``alive``, divergence step ``dstep``, delay history ``hist`` ``(L, B, D)`` (``None`` without a delay), the
        leader input's ``phase``; the episode's ``inst``, ``last_t``, ``last_W``, ``psi``, ``pending``,
        ``tot_upd``, ``tot_msg``, ``sqint``, ``q_prev``, ``q_first``; the noise buffer ``nbuf`` and position
        ``npos``. The arrays themselves (the compiled step updates them in place), not copies."""
        loop, noise = self.loop, self.noise
        hist = loop.delay_history
        return {"S": loop.S, "kstep": loop.k, "upd": loop.updates, "alive": loop.alive, "dstep": loop.diverged_step,
                "hist": hist, "inst": self.instant, "last_t": self.last_update_t, "last_W": self.last_W,
                "psi": self.psi, "pending": self.pending, "tot_upd": self.total_updates,
                "tot_msg": self.total_messages, "sqint": self.square_integral, "nbuf": noise.buf, "npos": noise.pos,
                "q_prev": self.q_prev, "q_first": self.q_first, "phase": loop.phase}

    def _bind_kernel(self) -> None:
        """Bind :meth:`state_arrays` to the compiled step; the loop then holds its state as the kernel's
        ``(B, D)`` view of a ``(D, B)`` array (:meth:`EnvKernel.bind <petic_env.envs.kernel.EnvKernel.bind>`)."""
        self.loop.S = self.kernel.bind(self.state_arrays())
        self._kernel_bound = (self.loop.k, self.noise.buf, self.last_W, self.loop.phase)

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
