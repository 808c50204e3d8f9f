"""Compiled env step: one numba call per :meth:`PeticCore.step <petic_env.envs.core.PeticCore.step>`.

The numpy path of :class:`~petic_env.envs.core.PeticCore` issues a few dozen
numpy calls per env step on arrays of a few dozen entries; at about a
microsecond each they, not the arithmetic, set the speed of a single env.
:class:`EnvKernel` does the whole step in one compiled call, on the state
arrays of the core's :class:`~petic_env.simulate.ClosedLoop` and episode (updated in
place), with the same Wiener increments (the core's
:class:`~petic_env.envs.core.NoiseStreams`):

1. the firing rule of the action mode (:func:`petic_env.laws.trigger.fires`: the
   agent's action, or the PETM (007)/(07) with :math:`W = e^{\\gamma t}y^TPy`);
2. the impulse (00)/(000) (:mod:`petic_env.laws.impulse`, energy weights of
   :mod:`petic_env.laws.topology`);
3. the :math:`\\Delta/dt` Euler-Maruyama or Milstein sub-steps of (03)/(05)
   (:mod:`petic_env.laws.sde`) with the divergence rule;
4. the reward terms and the observation (:mod:`petic_env.laws.reward`).

Every formula comes from :mod:`petic_env.laws`; this module owns the loops and
the memory layout. One step function, :func:`_chunk`, advances a chunk of up to
``CHUNK`` envs held as ``(D, C)`` rows (:mod:`petic_env.engines.rows`), so the loops
over envs vectorise; two drivers call it, by batch size:

* up to ``PARALLEL_MIN_ENVS`` envs: the chunks one after the other (:func:`_run_serial`);
* from ``PARALLEL_MIN_ENVS`` envs: the chunks in parallel threads (numba ``prange``, :func:`_run_parallel`).

The kernel is built from the step's constants alone, a frozen
:class:`~petic_env.envs.core.EnvStepPlan` (:func:`~petic_env.envs.core.env_step_plan`), which it packs
into one :class:`EnvPlan`; the state arrays come by name
(:meth:`PeticCore.state_arrays <petic_env.envs.core.PeticCore.state_arrays>`, :meth:`EnvKernel.bind`) into
one :class:`EnvState` (named fields, :mod:`petic_env.engines.structs`). The kernel holds the state as
``(D, B)`` and ``ClosedLoop.S`` is its ``(B, D)`` view.

Results equal the numpy path to floating-point tolerance (summation order differs in
the last bits; ``tests/test_envs_kernel.py``). Single-env scalar loops, lane loops generated
per scenario and an MXCSR flush of subnormals were removed in issue 22: none made a user's
workload 1.5x faster (``docs/benchmarks.md``).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from petic_env import laws
from petic_env.engines import structs
from petic_env.engines.rows import (
    HAVE_NUMBA,
    compiled_bound,
    exogenous_rows,
    leader_rows,
    njit,
    nonlinear_rows,
    prange,
    sde_csr,
    sde_ell2,
    spmv,
)
from petic_env.laws import impulse as impulse_law
from petic_env.laws import reward as reward_law
from petic_env.laws import sde as sde_law
from petic_env.laws import topology as energy_law
from petic_env.laws import trigger as trigger_law
from petic_env.laws.reward import OBS_CLIP, REWARD_MODES

if TYPE_CHECKING:  # pragma: no cover
    from petic_env.envs.core import EnvStepPlan, NoiseStreams

__all__ = ["HAVE_NUMBA", "BufferPool", "EnvKernel", "EnvPlan", "EnvState", "refill_streams"]

PARALLEL_MIN_ENVS = 256  # below this a single thread is faster than starting the pool
CHUNK = 128              # envs per chunk (64-512 measured on the UAV-UGV scenario: 128-256 best)
MODES = {name: code for code, name in enumerate(laws.ACTION_MODES)}  # the p.mode code of each action mode
MODE_THRESHOLD = MODES["threshold"]
#: by mode code, how :func:`_invalid_action` checks an action (``laws.ACTION_MODE_BINARY``: 0/1 entries only;
#: ``laws.ACTION_MODE_ENTRIES``: entries per agent, 0 for a mode without one, which :func:`_gain_column` refuses)
MODE_BINARY = tuple(bool(laws.ACTION_MODE_BINARY.get(name, False)) for name in laws.ACTION_MODES)
MODE_ENTRIES = tuple(int(laws.ACTION_MODE_ENTRIES.get(name, 0)) for name in laws.ACTION_MODES)
RULE_ACTION = trigger_law.rule_code("action")
RULE_SHIELDED = trigger_law.rule_code("shielded")
LOG_REWARD = REWARD_MODES.index("log")

# The layout of the step's outputs is this module's alone: the compiled code writes rows by these names and
# :class:`StepOutputs` reads them by the same names; no other module indexes the raw arrays.
#: rows of ``out_f`` ``(B, 5, N)``: the agents' float results of a step
FLOAT_ROWS = ("reward", "effort", "tracking", "tau", "weight")
#: rows of ``out_i`` ``(B, 8, N)``: the agents' integer results (the last two are flags)
INT_ROWS = ("fired", "sent", "received", "step_messages", "updates", "messages", "shield_fired", "gains_replaced")
#: columns of ``out_e`` ``(B, 2)``: the env's reward (the sum over agents) and t after the step
ENV_COLUMNS = ("env_reward", "t")
#: columns of ``out_b`` ``(B, 2 + N)``: truncated, diverged, then fired per agent
FLAG_COLUMNS = ("truncated", "diverged")
F_REWARD, F_EFFORT, F_TRACKING, F_TAU, F_WEIGHT = range(len(FLOAT_ROWS))
I_FIRED, I_SENT, I_RECEIVED, I_MESSAGES, I_UPDATES, I_TOTAL_MESSAGES, I_SHIELD, I_REPLACED = range(len(INT_ROWS))
E_REWARD, E_T = range(len(ENV_COLUMNS))
B_TRUNCATED, B_DIVERGED = range(len(FLAG_COLUMNS))
B_FIRED = len(FLAG_COLUMNS)  # out_b[:, B_FIRED + i]: agent i fired
OUT_I_ROWS = len(INT_ROWS)

ENV_PLAN_FIELDS = (
    # scalars of the step
    "dt", "sqrt_dt", "bound", "alpha", "e_offset", "upd_cost", "gamma", "psi1", "psi2", "lag_frac", "clip",
    "lo", "hi", "T_end", "ell", "milstein", "n0", "form", "lag_int", "mode", "rule", "sync", "team",
    "n_inst", "q", "r", "m", "N", "D", "nz", "ny", "n_noise", "n_terms", "L", "chunk",
    # per agent
    "gains", "power", "weights",
    # rows: drift/diffusion, nonlinearity terms, read-outs, impulse map, graph, quadratic forms
    "step_ptr", "step_cols", "ca", "cg", "ch", "term_in", "term_code", "term_amp", "term_rate", "term_row",
    "noise_index", "E_ptr", "E_idx", "E_val", "cz", "Y_ptr", "Y_idx", "Y_val", "yc", "M_ptr", "M_idx", "M_val",
    "mc", "agent_of", "snd_ptr", "snd_idx", "in_deg", "H_ptr", "H_idx", "H_val", "qk", "ql", "qv", "ck", "cl", "cv", "cptr",
    # the action layout and the safe modes: gain column (-1: the preset's gains), the PETM's rate gap,
    # the certified gain box; the log reward and terminal term
    "gcol", "gap", "gain_shield", "box_lo", "box_hi", "reward_mode", "wT", "use_q", "lo2", "hi2",
    # the observation layout (petic_env.laws.reward.observation_layout): entries per agent, field offsets
    "od", "o_y", "o_e", "o_weight", "o_since", "o_ratio", "o_pending",
    # the mixed threshold's epsilon; the exogenous terms of a sub-step (additive noise, leader input:
    # KernelPlan.exogenous_rows), has_exo: any of them, has_in: the leader input
    "eps", "has_exo", "has_in", "add_ptr", "add_ch", "add_val", "in_ptr", "in_idx", "in_val", "in_row", "in_amp",
    "in_freq",
)
ENV_STATE_FIELDS = ("S", "kstep", "upd", "alive", "dstep", "hist", "inst", "last_t", "last_W", "psi", "pending",
                    "tot_upd", "tot_msg", "sqint", "nbuf", "npos", "W_cur", "q_prev", "q_first", "phase")

if structs.HAVE_STRUCTREF:
    class EnvPlanType(structs._Unliteral):
        pass

    class EnvPlan(structs.structref.StructRefProxy):
        """Constants of the compiled env step (fields :data:`ENV_PLAN_FIELDS`)."""

    class EnvStateType(structs._Unliteral):
        pass

    class EnvState(structs.structref.StructRefProxy):
        """The core's state arrays the compiled step updates in place (fields :data:`ENV_STATE_FIELDS`)."""

    @njit(cache=True)
    def _new_env_plan(*args):  # noqa: ANN002, ANN202 - cached constructors (structs.define)
        return EnvPlan(*args)

    @njit(cache=True)
    def _new_env_state(*args):  # noqa: ANN002, ANN202
        return EnvState(*args)

    structs.define(EnvPlanType, EnvPlan, ENV_PLAN_FIELDS, _new_env_plan)
    structs.define(EnvStateType, EnvState, ENV_STATE_FIELDS, _new_env_state)


@njit(cache=True, nogil=True)
def _quad_sym(out, yb, qk, ql, qv, p0, p1):  # noqa: ANN001, ANN202
    """``out[j] = y_j^T P y_j`` from the upper-triangle entries ``p0 .. p1`` of ``P``
    (``qv`` = :math:`P_{kl}` on the diagonal, :math:`2P_{kl}` above it); ``yb`` is ``(ny, C)``."""
    C = out.shape[0]
    for j in range(C):
        out[j] = 0.0
    for p in range(p0, p1):
        yk = yb[qk[p]]
        yl = yb[ql[p]]
        v = qv[p]
        for j in range(C):
            out[j] += v * yk[j] * yl[j]


@njit(cache=True, nogil=True)
def _agent_cost(cost, yb, ck, cl, cv, cptr, N, dt, lanes, tmp):  # noqa: ANN001, ANN202
    """``cost[i, j] += tracking_increment(y_i^T P_ii y_i, dt)`` for the lanes with ``lanes[j]`` (entries of agent
    ``i``: ``cptr[i] .. cptr[i + 1]`` of the symmetric triplets)."""
    C = tmp.shape[0]
    for i in range(N):
        _quad_sym(tmp, yb, ck, cl, cv, cptr[i], cptr[i + 1])
        ci = cost[i]
        for j in range(C):
            if lanes[j]:
                ci[j] += reward_law.tracking_increment(tmp[j], dt)


@njit(cache=True, nogil=True)
def _invalid_action(action, mode, lo, hi, lo2, hi2):  # noqa: ANN001, ANN202
    """Index ``b * width + i`` of the first action entry that is not 0/1 (``trigger``: ``MODE_BINARY``) or not in
    ``[lo, hi]`` (two entries per agent, ``impulse``: the second half of a row, the gains, in ``[lo2, hi2]``); -1 if
    none."""
    B, W = action.shape
    binary = MODE_BINARY[mode]
    half = W // MODE_ENTRIES[mode]
    flat = action.reshape(B * W)  # C-contiguous (PeticCore.step_arrays)
    n_bad = 0  # a branch-free pass first (it vectorises); the index only when something is wrong
    if binary:
        for k in range(B * W):
            a = flat[k]
            n_bad += np.int64((a != 0.0) & (a != 1.0))  # NaN counts
    else:
        for b in range(B):
            for i in range(W):
                a = action[b, i]
                low, high = (lo, hi) if i < half else (lo2, hi2)
                n_bad += np.int64(not (low <= a) or not (a <= high))  # NaN counts
    if n_bad == 0:
        return -1
    for b in range(B):
        for i in range(W):
            a = action[b, i]
            low, high = (lo, hi) if i < half else (lo2, hi2)
            ok = (a == 0.0 or a == 1.0) if binary else (low <= a <= high)
            if not ok:
                return b * W + i
    return -1


@njit(cache=True, nogil=True)
def _chunk(b0, C, phase, p, st, action, mask, out_f, out_i, out_b, out_e, gs, W_out):  # noqa: ANN001, ANN202, C901
    """Advance envs ``b0 .. b0 + C`` (``phase`` 0: integrate the ``mask`` envs ``q`` sub-steps after a
    reset; 1: one env step). Every array is indexed by env first, as in :class:`ClosedLoop`, except the
    state ``st.S`` ``(D, B)``. The outputs are documented in :meth:`EnvKernel.__call__`."""
    # every field read once into a local (a structref field read touches the shared reference count)
    D, E_idx, E_ptr, E_val, L, M_idx, M_ptr = p.D, p.E_idx, p.E_ptr, p.E_val, p.L, p.M_idx, p.M_ptr
    # the graph as sparse rows: the senders to each agent, and L + B; a step's cost grows with the edges
    snd_ptr, snd_idx, H_ptr, H_idx, H_val = p.snd_ptr, p.snd_idx, p.H_ptr, p.H_idx, p.H_val
    M_val, N, T_end, Y_idx, Y_ptr, Y_val, agent_of, alpha = p.M_val, p.N, p.T_end, p.Y_idx, p.Y_ptr, p.Y_val, p.agent_of, p.alpha
    bound, ca, cg, ch, ck, cl, clip, cptr = p.bound, p.ca, p.cg, p.ch, p.ck, p.cl, p.clip, p.cptr
    cv, cz, dt, e_offset, ell, gains = p.cv, p.cz, p.dt, p.e_offset, p.ell, p.gains
    gamma, in_deg, lag_frac, lag_int, m, mc, milstein, mode = p.gamma, p.in_deg, p.lag_frac, p.lag_int, p.m, p.mc, p.milstein, p.mode
    n0, n_inst, n_noise, n_terms, noise_index, ny, nz = p.n0, p.n_inst, p.n_noise, p.n_terms, p.noise_index, p.ny, p.nz
    power, psi1, psi2, q, qk, ql, qv, r, form = p.power, p.psi1, p.psi2, p.q, p.qk, p.ql, p.qv, p.r, p.form
    rule, sqrt_dt, step_cols, step_ptr, sync, team, term_amp, term_code = p.rule, p.sqrt_dt, p.step_cols, p.step_ptr, p.sync, p.team, p.term_amp, p.term_code
    term_in, term_rate, term_row, upd_cost, weights, yc = p.term_in, p.term_rate, p.term_row, p.upd_cost, p.weights, p.yc
    S, W_cur, alive, dstep, hist, inst, kstep, last_W = st.S, st.W_cur, st.alive, st.dstep, st.hist, st.inst, st.kstep, st.last_W
    last_t, nbuf, npos, pending, psi, sqint, tot_msg, tot_upd = st.last_t, st.nbuf, st.npos, st.pending, st.psi, st.sqint, st.tot_msg, st.tot_upd
    upd = st.upd
    gcol, gap, gain_shield, box_lo, box_hi, reward_mode, wT, use_q = (p.gcol, p.gap, p.gain_shield, p.box_lo,
                                                                     p.box_hi, p.reward_mode, p.wT, p.use_q)
    q_prev, q_first = st.q_prev, st.q_first
    eps, has_exo, has_in = p.eps, p.has_exo, p.has_in
    add_ptr, add_ch, add_val = p.add_ptr, p.add_ch, p.add_val
    in_ptr, in_idx, in_val, in_row, in_amp, in_freq = p.in_ptr, p.in_idx, p.in_val, p.in_row, p.in_amp, p.in_freq
    lphase = st.phase
    if ell:
        cols = step_cols.reshape((D, 2))
        ca, cg, ch = ca.reshape((D, 2)), cg.reshape((D, 2)), ch.reshape((D, 2))
    else:
        cols = step_cols.reshape((1, step_cols.shape[0]))
        ca, cg, ch = ca.reshape((1, ca.shape[0])), cg.reshape((1, cg.shape[0])), \
            ch.reshape((1, ch.shape[0]))
    # ---------------------------------------------------------------- chunk buffers (rows of C lanes)
    nf = n_terms + 1
    nyz = max(ny, nz)
    n_in = n0 + 1 if has_in else 0  # u_0(t) and t of the lanes, with a leader input only
    work = np.empty((3 * D + nf + n_noise + 6 + nyz + 2 * nz + 4 * N + n_in, C))  # one allocation, rows carved below
    o = 0
    Sl = work[o:o + D]
    o += D
    Nl = work[o:o + D]
    o += D
    Sd = work[o:o + D]
    o += D
    F = work[o:o + nf]
    o += nf
    wb = work[o:o + n_noise]
    o += n_noise
    acc, r1, r2, r3, sq, tmp = work[o], work[o + 1], work[o + 2], work[o + 3], work[o + 4], work[o + 5]
    o += 6
    yb = work[o:o + nyz]
    o += nyz
    zb = work[o:o + nz]
    o += nz
    jump = work[o:o + nz]
    o += nz
    scale = work[o:o + N]
    o += N
    cost1 = work[o:o + N]
    o += N
    cost2 = work[o:o + N]
    o += N
    eff = work[o:o + N]  # |dz_i|^2 of the impulse, per agent
    o += N
    ub = work[o:o + (n0 if has_in else 0)]  # (n0, C) u_0(t_k) of the lanes
    tl = work[o + n0] if has_in else acc    # (C,) t_k of the lanes
    flags = np.zeros((N + 3, C), dtype=np.bool_)
    fire = flags[:N]
    last, lanes, moving = flags[N], flags[N + 1], flags[N + 2]
    used = np.zeros(C, dtype=np.int64)
    ew = np.empty(N)
    yb_ok = False  # yb holds Y S of the current state
    for d in range(D):
        for j in range(C):
            Sl[d, j] = S[d, b0 + j]
    for j in range(C):
        F[nf - 1, j] = 0.0
        for w in range(n_noise):
            wb[w, j] = 0.0
        for i in range(N):
            cost1[i, j] = 0.0
            cost2[i, j] = 0.0
    # ---------------------------------------------------------------- reset: W(y(0), 0)
    if phase == 0:
        spmv(yb, Y_ptr, Y_idx, Y_val, yc, Sl)
        _quad_sym(sq, yb, qk, ql, qv, 0, qk.shape[0])
        yb_ok = True
        for j in range(C):
            if mask[b0 + j]:
                for i in range(N):  # eq. (007): W(y(0)) and psi_1 until the first event
                    last_W[b0 + j, i], psi[b0 + j, i] = trigger_law.initial_reference(sq[j], gamma, psi1)
    # ---------------------------------------------------------------- decision and impulse (00)/(000)
    if phase == 1:
        anyf = False
        for j in range(C):
            b = b0 + j
            W = W_cur[b]  # W(y(t)) of this state, from the observation of the previous call
            fj = False
            asked = False
            for i in range(N):
                ps = psi[b, i]
                if gap != 0.0:  # the safe modes' PETM at their certified rate
                    ps = trigger_law.rescaled_threshold(ps, gap, kstep[b] * dt - last_t[b, i])
                f = trigger_law.fires(rule, W, ps, last_W[b, i], action[b, i], eps)
                fire[i, j] = f
                fj |= f
                asked |= trigger_law.fires(RULE_ACTION, W, ps, last_W[b, i], action[b, i])
            fired_any = False
            for i in range(N):
                if sync and fj:
                    fire[i, j] = True
                fire[i, j] = fire[i, j] and alive[b]
                anyf |= fire[i, j]
                fired_any |= fire[i, j]
            for i in range(N):
                out_i[b, I_SHIELD, i] = rule == RULE_SHIELDED and fired_any and not asked  # the shield alone
                out_i[b, I_REPLACED, i] = 0
        for i in range(N):
            for j in range(C):
                eff[i, j] = 0.0
        if anyf:
            if L:  # delayed state S(t - tau_s), linear interpolation between grid points
                for j in range(C):
                    sl0, sl1 = impulse_law.delay_slots(kstep[b0 + j], lag_int, L)
                    for d in range(D):
                        Sd[d, j] = impulse_law.delayed_state(hist[sl0, b0 + j, d], hist[sl1, b0 + j, d], lag_frac)
            else:
                for d in range(D):
                    for j in range(C):
                        Sd[d, j] = Sl[d, j]
            k_prev = -1
            for j in range(C):
                b = b0 + j
                same = upd_cost == 0.0 and kstep[b] == k_prev  # lock-step envs share e^{-alpha tau_i(t)}
                k_prev = kstep[b]
                in_box = True
                if gain_shield:  # the whole proposed vector in the certified box, or the certified gains
                    for i in range(N):
                        in_box &= impulse_law.gains_in_box(action[b, gcol + i], box_lo[i], box_hi[i])
                for i in range(N):
                    if not same:
                        ew[i] = energy_law.energy_weight(alpha, energy_law.energy_consumption(
                            kstep[b] * dt, e_offset, power[i], upd[b, i], upd_cost))
                    g = action[b, gcol + i] if gcol >= 0 else gains[i]
                    if gain_shield:
                        g = impulse_law.shielded_gains(g, in_box, gains[i])
                        out_i[b, I_REPLACED, i] = fire[i, j] and not in_box
                    scale[i, j] = impulse_law.impulse_scale(g, ew[i])
            spmv(jump, M_ptr, M_idx, M_val, mc, Sd)
            if impulse_law.reads_z(form):  # the reset form reads z(t_s^-) (laws.impulse.FORMS_READING_Z)
                spmv(zb, E_ptr, E_idx, E_val, cz, Sl)
            for jz in range(nz):
                ag = agent_of[jz]
                for j in range(C):
                    v = impulse_law.impulse_jump(jump[jz, j], scale[ag, j], zb[jz, j], form)
                    if fire[ag, j]:
                        Sl[n0 + jz, j] += v
                        eff[ag, j] += reward_law.effort_increment(v)
            for j in range(C):
                b = b0 + j
                for i in range(N):
                    upd[b, i] += fire[i, j]
            if L:
                for j in range(C):
                    slot = kstep[b0 + j] % L
                    for d in range(D):
                        hist[slot, b0 + j, d] = Sl[d, j]
            spmv(yb, Y_ptr, Y_idx, Y_val, yc, Sl)
            _quad_sym(sq, yb, qk, ql, qv, 0, qk.shape[0])
            yb_ok = True
            k_prev = -1
            eg = 1.0
            for j in range(C):
                b = b0 + j
                if kstep[b] != k_prev:  # lock-step envs share e^{gamma t}
                    k_prev = kstep[b]
                    eg = trigger_law.time_weight(gamma, kstep[b] * dt)
                Wp = trigger_law.weighted(eg, sq[j])
                for i in range(N):  # eq. (07): the new reference of the agents that fired, and their clocks
                    nxt = action[b, i] if mode == MODE_THRESHOLD else psi2
                    last_W[b, i], psi[b, i] = trigger_law.reference_after_event(fire[i, j], Wp, nxt, last_W[b, i],
                                                                               psi[b, i])
                    last_t[b, i], pending[b, i] = trigger_law.clock_after_event(fire[i, j], kstep[b] * dt,
                                                                               last_t[b, i], pending[b, i])
        snt = np.zeros((N, C), dtype=np.int64)  # messages sent by each agent: over its out-edges (CSR rows)
        for i in range(N):
            si = snt[i]
            for pp in range(snd_ptr[i], snd_ptr[i + 1]):
                fa = fire[snd_idx[pp]]
                for j in range(C):
                    si[j] += reward_law.sent_to(fa[j], 1)
        for j in range(C):
            b = b0 + j
            for i in range(N):
                out_f[b, F_EFFORT, i] = eff[i, j]
                rec = reward_law.received(np.int64(fire[i, j]), in_deg[i])
                sent = snt[i, j]
                msg = reward_law.messages(sent, rec)
                out_i[b, I_FIRED, i] = fire[i, j]
                out_i[b, I_SENT, i] = sent
                out_i[b, I_RECEIVED, i] = rec
                out_i[b, I_MESSAGES, i] = msg
                tot_upd[b, i] += fire[i, j]
                tot_msg[b, i] += msg
                out_i[b, I_UPDATES, i] = tot_upd[b, i]
                out_i[b, I_TOTAL_MESSAGES, i] = tot_msg[b, i]
                out_b[b, B_FIRED + i] = fire[i, j]
            inst[b] += 1
            last[j] = inst[b] >= n_inst
    # ---------------------------------------------------------------- sub-steps of (03)/(05)
    # A chunk is uniform in a sub-step when every lane moves (phase 1, all alive, no lane past its last
    # full period): the lane bookkeeping then runs branch-free (same values as the per-lane loops).
    chunk_alive = phase == 1
    n_last = 0
    for j in range(C):
        chunk_alive &= alive[b0 + j]
        n_last += last[j]
    r = r
    for s in range(q):
        uniform = chunk_alive and (s < r or n_last == 0)
        any_lane = uniform
        if uniform:
            for j in range(C):
                lanes[j] = True
                moving[j] = True
            for w in range(n_noise):
                for j in range(C):
                    wb[w, j] = nbuf[b0 + j, npos[b0 + j] + used[j], w] * sqrt_dt
            for j in range(C):
                used[j] += 1
        else:
            for j in range(C):
                b = b0 + j
                if phase == 0:
                    act = mask[b]
                else:
                    act = s < r or not last[j]
                lanes[j] = act
                moving[j] = act and alive[b]
                any_lane |= act
                for w in range(n_noise):
                    wb[w, j] = nbuf[b, npos[b] + used[j], w] * sqrt_dt if moving[j] else 0.0
                used[j] += moving[j]
        if not any_lane:
            continue
        nonlinear_rows(Sl, F, term_in, term_code, term_amp, term_rate)
        if ell:
            sde_ell2(Sl, Nl, cols, ca, cg, ch, term_row, F, noise_index, wb, dt, milstein, acc)
        else:
            sde_csr(Sl, Nl, step_ptr, cols[0], ca[0], cg[0], ch[0], term_row, F, noise_index, wb, dt,
                    milstein, acc, r1, r2, r3)
        if has_exo:  # additive noise and leader input (plan constants: nothing without them)
            if has_in:
                for j in range(C):
                    tl[j] = kstep[b0 + j] * dt  # the sub-step's left point t_k
                leader_rows(ub, in_row, in_amp, in_freq, lphase, b0, tl)
            exogenous_rows(Nl, add_ptr, add_ch, add_val, wb, in_ptr, in_idx, in_val, ub, dt, acc)
        n_big = 0
        if uniform:
            for j in range(C):
                n_big += not (acc[j] <= bound)  # NaN counts
        if uniform and n_big == 0:
            for j in range(C):
                kstep[b0 + j] += 1
        else:
            for j in range(C):
                b = b0 + j
                if moving[j] and not (acc[j] <= bound):
                    bad = False
                    for d in range(D):
                        bad |= not sde_law.within_bound(Nl[d, j], bound)
                    if bad:
                        alive[b] = False
                        dstep[b] = kstep[b] + 1
                        moving[j] = False
                        chunk_alive = False
                if not moving[j]:
                    for d in range(D):
                        Nl[d, j] = Sl[d, j]
                else:
                    kstep[b] += 1
        Sl, Nl = Nl, Sl
        if L:
            for j in range(C):
                if moving[j]:
                    slot = kstep[b0 + j] % L
                    for d in range(D):
                        hist[slot, b0 + j, d] = Sl[d, j]
        yb_ok = True
        spmv(yb, Y_ptr, Y_idx, Y_val, yc, Sl)
        if phase == 1:
            _agent_cost(cost1 if s < r else cost2, yb, ck, cl, cv, cptr, N, dt, lanes, tmp)
        # int |y|^2 dt of the episode, also over the first period after a reset
        for j in range(C):
            tmp[j] = 0.0
        for k in range(ny):
            yk = yb[k]
            for j in range(C):
                tmp[j] += yk[j] * yk[j]
        if uniform and chunk_alive:  # int |y|^2 dt of the episode (an evaluation metric)
            for j in range(C):
                sqint[b0 + j] += reward_law.tracking_increment(tmp[j], dt)
        else:
            for j in range(C):
                if lanes[j] and alive[b0 + j]:
                    sqint[b0 + j] += reward_law.tracking_increment(tmp[j], dt)
    for j in range(C):
        npos[b0 + j] += used[j]
    for d in range(D):  # row by row (column by column an env's stores were B entries apart: measured ~1.1x slower)
        for j in range(C):
            S[d, b0 + j] = Sl[d, j]
    # ---------------------------------------------------------------- q_i = y_i^T P_ii y_i (log reward, terminal)
    qq = cost2 if use_q else cost1  # cost2 is free once the tracking sums are taken (rows of N agents)
    if use_q:
        if not yb_ok:
            spmv(yb, Y_ptr, Y_idx, Y_val, yc, Sl)
            yb_ok = True
        for i in range(N):
            for j in range(C):
                cost1[i, j] += cost2[i, j]  # the integrated tracking cost, before cost2 is reused
            _quad_sym(tmp, yb, ck, cl, cv, cptr[i], cptr[i + 1])
            for j in range(C):
                qq[i, j] = tmp[j]
        if phase == 0:
            for j in range(C):
                if mask[b0 + j]:
                    for i in range(N):
                        q_prev[b0 + j, i] = qq[i, j]
                        q_first[b0 + j, i] = qq[i, j]
    # ---------------------------------------------------------------- reward
    if phase == 1:
        if not use_q:
            for i in range(N):
                for j in range(C):
                    cost1[i, j] += cost2[i, j]  # the integrated tracking cost of the step
        log_mode = reward_mode == LOG_REWARD
        for j in range(C):
            b = b0 + j
            end = reward_law.episode_end(last[j], alive[b])
            tot = 0.0
            for i in range(N):
                tr = reward_law.log_increase(q_prev[b, i], qq[i, j]) if log_mode else cost1[i, j]
                out_f[b, F_TRACKING, i] = tr
                rw = reward_law.reward(weights[0], weights[1], weights[2], tr, out_i[b, I_MESSAGES, i],
                                       out_f[b, F_EFFORT, i])
                if use_q:
                    if end:
                        rw = reward_law.with_terminal(rw, wT, reward_law.log_increase(q_first[b, i], qq[i, j]))
                    q_prev[b, i] = qq[i, j]
                rw = reward_law.client_reward(rw, not alive[b])
                out_f[b, F_REWARD, i] = rw
                tot += rw
            for i in range(N):
                out_f[b, F_REWARD, i] = reward_law.agent_reward(out_f[b, F_REWARD, i], tot, team)
            out_e[b, E_REWARD] = tot
            out_e[b, E_T] = kstep[b] * dt
            out_b[b, B_DIVERGED] = not alive[b]
            out_b[b, B_TRUNCATED] = end
    # ---------------------------------------------------------------- observation (and state, t / T)
    od, o_y, o_e = p.od, p.o_y, p.o_e  # the observation layout (laws.reward.observation_layout)
    o_weight, o_since, o_ratio, o_pending = p.o_weight, p.o_since, p.o_ratio, p.o_pending
    if not yb_ok:
        spmv(yb, Y_ptr, Y_idx, Y_val, yc, Sl)
    _quad_sym(sq, yb, qk, ql, qv, 0, qk.shape[0])
    k_prev = -1
    eg = 1.0
    for j in range(C):
        b = b0 + j
        t = kstep[b] * dt
        same = kstep[b] == k_prev  # lock-step envs share e^{gamma t} (and e^{-alpha tau_i} without update costs)
        k_prev = kstep[b]
        if not same:
            eg = trigger_law.time_weight(gamma, t)
        W = trigger_law.weighted(eg, sq[j])
        W_out[b] = W
        W_cur[b] = W
        gs[b, N * od] = t / T_end
        for i in range(N):
            base = i * od
            tau = energy_law.energy_consumption(t, e_offset, power[i], upd[b, i], upd_cost)
            if not (same and upd_cost == 0.0):
                ew[i] = energy_law.energy_weight(alpha, tau)
            wgt = ew[i]
            if phase == 1:
                out_f[b, F_TAU, i] = tau
                out_f[b, F_WEIGHT, i] = wgt
            gs[b, base + o_weight] = reward_law.observation_entry(wgt, clip)
            gs[b, base + o_since] = reward_law.observation_entry(t - last_t[b, i], clip)
            gs[b, base + o_ratio] = reward_law.observation_entry(reward_law.w_ratio(W, last_W[b, i], clip), clip)
            gs[b, base + o_pending] = 1.0 if pending[b, i] else 0.0
    for i in range(N):
        for k in range(m):
            yk = yb[i * m + k]
            for j in range(C):
                tmp[j] = 0.0
            for pp in range(H_ptr[i], H_ptr[i + 1]):  # the row of L + B, its nonzeros in ascending a
                h = H_val[pp]
                ya = yb[H_idx[pp] * m + k]
                for j in range(C):
                    tmp[j] += h * ya[j]
            cy = i * od + o_y + k
            ce = i * od + o_e + k
            for j in range(C):
                gs[b0 + j, cy] = reward_law.observation_entry(yk[j], clip)
                gs[b0 + j, ce] = reward_law.observation_entry(tmp[j], clip)


@njit(cache=True, nogil=True)
def _checked_phase(phase, action, p):  # noqa: ANN001, ANN202
    """``(bad, phase)`` for a driver: ``phase=2`` is a step (phase 1) whose actions the driver checks first,
    ``bad`` the first invalid one's index (the driver then returns it, changing nothing); else ``(-1, phase)``."""
    if phase == 2:
        return _invalid_action(action, p.mode, p.lo, p.hi, p.lo2, p.hi2), 1
    return -1, phase


@njit(cache=True, nogil=True)
def _run_serial(phase, p, st, action, mask, out_f, out_i, out_b, out_e, gs, W_out):  # noqa: ANN001, ANN202
    """Run :func:`_chunk` over chunks of ``p.chunk`` envs; returns -1, or for ``phase=2`` (a step, ``phase=1``,
    after checking the actions) the first invalid action's index, changing nothing."""
    bad, phase = _checked_phase(phase, action, p)
    if bad >= 0:
        return bad
    B = st.S.shape[1]  # S is (D, B)
    chunk = p.chunk
    for ci in range((B + chunk - 1) // chunk):
        b0 = ci * chunk
        _chunk(b0, min(B, b0 + chunk) - b0, phase, p, st, action, mask, out_f, out_i, out_b, out_e, gs, W_out)
    return -1


@njit(cache=True, nogil=True, parallel=True)
def _run_parallel(phase, p, st, action, mask, out_f, out_i, out_b, out_e, gs, W_out):  # noqa: ANN001, ANN202
    """Run :func:`_chunk` over chunks of ``p.chunk`` envs in parallel; returns -1 (``phase=2``: as
    :func:`_run_serial`, the check on the calling thread)."""
    bad, phase = _checked_phase(phase, action, p)
    if bad >= 0:
        return bad
    B = st.S.shape[1]  # S is (D, B)
    chunk = p.chunk
    for ci in prange((B + chunk - 1) // chunk):
        b0 = ci * chunk
        _chunk(b0, min(B, b0 + chunk) - b0, phase, p, st, action, mask, out_f, out_i, out_b, out_e, gs, W_out)
    return -1


@njit(cache=True, nogil=True, parallel=True)
def refill_streams(gens, buf, pos, fill, idx, need, block):  # noqa: ANN001, ANN201
    """:meth:`NoiseStreams.ensure <petic_env.envs.core.NoiseStreams.ensure>` for the envs ``idx``, in
    parallel: env ``b``'s unused increments move to the front of ``buf[b]`` ``(L + q, n_noise)``, then
    blocks of ``block`` rows are drawn from ``gens[b]`` until at least ``need`` are there.

    ``gens`` is a numba typed List of the envs' :class:`numpy.random.Generator`; numba's
    ``standard_normal`` is NumPy's algorithm on the same bit generator state, so the rows equal
    ``gens[b].standard_normal(out=buf[b, rest:rest + block])`` and the Python generator advances alike.
    """
    n_noise = buf.shape[2]
    for k in prange(idx.shape[0]):
        b = idx[k]
        p, f = pos[b], fill[b]
        rest = f - p
        for t in range(rest):  # forward copy: the destination is never ahead of the source
            for w in range(n_noise):
                buf[b, t, w] = buf[b, p + t, w]
        g = gens[b]
        while rest < need:
            for t in range(rest, rest + block):
                for w in range(n_noise):
                    buf[b, t, w] = g.standard_normal()
            rest += block
        pos[b] = 0
        fill[b] = rest


class BufferPool:
    """Output arrays recycled once nothing outside the pool refers to them (CPython reference counts).

    Every step hands out fresh-looking arrays, but a large fresh allocation costs
    a page fault per 4 KiB on first touch (about 1 ms per step for 8192 envs);
    an array (or any view of it) still held by the caller is never reused.
    """

    def __init__(self, depth: int = 4) -> None:
        self.depth = depth
        self._free: dict[tuple, list[np.ndarray]] = {}
        # what sys.getrefcount reports for an array only the pool holds, measured with the loop of get()
        # (3 on CPython 3.10-3.13: the list, the loop variable, the call; an interpreter that counts
        # otherwise gets its own number, or no recycling if it cannot tell a held array from a free one)
        self._unused = self._count_unused([np.empty(1)])
        held = [np.empty(1)]
        keep = held[0]
        self._recycle = self._unused != self._count_unused(held)
        del keep

    @staticmethod
    def _count_unused(arrays: list[np.ndarray]) -> int:
        for a in arrays:
            return sys.getrefcount(a)
        return -1

    def get(self, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        key = (shape, dtype)
        arrays = self._free.setdefault(key, [])
        if self._recycle:
            for a in arrays:
                if sys.getrefcount(a) == self._unused:  # nothing outside the pool holds it
                    return a
        a = np.empty(shape, dtype=dtype)
        if len(arrays) < self.depth:
            arrays.append(a)
        return a


#: where an action mode's gains start in the action row, in units of N (``None``: the preset's gains)
GAIN_COLUMN = {"trigger": None, "threshold": None, "gain": 0, "impulse": 1}


def _gain_column(mode: str, N: int) -> int:
    """The ``p.gcol`` of ``mode`` (-1: the preset's gains); a mode the compiled step does not know (no gain column,
    or no entry in ``laws.ACTION_MODE_ENTRIES``, which the action check reads) raises."""
    if mode not in GAIN_COLUMN or mode not in laws.ACTION_MODE_ENTRIES:
        from petic_env.laws.registry import UnimplementedVariant

        raise UnimplementedVariant("action_mode", mode, "env-numba", GAIN_COLUMN)
    col = GAIN_COLUMN[mode]
    return -1 if col is None else col * N


#: the names of :meth:`StepOutputs.as_dict` (and of the numpy path's step dict)
STEP_RESULTS = (*FLOAT_ROWS[:3], "fired", *INT_ROWS[1:], *ENV_COLUMNS, *FLAG_COLUMNS)


class StepOutputs:
    """The results of one compiled step, by name (:data:`FLOAT_ROWS`, :data:`INT_ROWS`, :data:`ENV_COLUMNS`,
    :data:`FLAG_COLUMNS`): ``(B, N)`` per agent, ``(B,)`` per env; views of the kernel's arrays.

    ``state`` is the ``(B, N obs + 1)`` float32 global state after the step (observations and :math:`t/T`),
    ``W`` the ``(B,)`` :math:`W(y(t))`.
    """

    __slots__ = ("_b", "_e", "_f", "_i", "W", "state")

    def __init__(self, out_f: np.ndarray, out_i: np.ndarray, out_b: np.ndarray, out_e: np.ndarray,
                 state: np.ndarray, W: np.ndarray) -> None:
        self._f, self._i, self._b, self._e, self.state, self.W = out_f, out_i, out_b, out_e, state, W

    # per agent, (B, N)
    reward = property(lambda self: self._f[:, F_REWARD], doc="each agent's reward (the team's with team_reward)")
    effort = property(lambda self: self._f[:, F_EFFORT], doc=":math:`|\\Delta z_i|^2` of the impulse")
    tracking = property(lambda self: self._f[:, F_TRACKING], doc="the tracking cost of the step")
    tau = property(lambda self: self._f[:, F_TAU], doc=":math:`\\tau_i(t)` after the step")
    weight = property(lambda self: self._f[:, F_WEIGHT], doc=":math:`e^{-\\alpha\\tau_i(t)}` after the step")
    fired = property(lambda self: self._b[:, B_FIRED:], doc="whether each agent fired (bool)")
    sent = property(lambda self: self._i[:, I_SENT], doc="messages sent")
    received = property(lambda self: self._i[:, I_RECEIVED], doc="messages received")
    step_messages = property(lambda self: self._i[:, I_MESSAGES], doc="sent + received")
    updates = property(lambda self: self._i[:, I_UPDATES], doc="the episode's updates so far")
    messages = property(lambda self: self._i[:, I_TOTAL_MESSAGES], doc="the episode's messages so far")
    shield_fired = property(lambda self: self._i[:, I_SHIELD].astype(bool), doc="fired by the shield's PETM alone")
    gains_replaced = property(lambda self: self._i[:, I_REPLACED].astype(bool), doc="gains replaced (certified)")
    # per env, (B,)
    env_reward = property(lambda self: self._e[:, E_REWARD], doc="the env's reward: the sum over agents")
    t = property(lambda self: self._e[:, E_T], doc="t after the step")
    truncated = property(lambda self: self._b[:, B_TRUNCATED], doc="the episode ended (horizon or divergence)")
    diverged = property(lambda self: self._b[:, B_DIVERGED], doc="the path diverged")

    def as_dict(self) -> dict[str, np.ndarray]:
        """Every named result (:meth:`PeticCore.step <petic_env.envs.core.PeticCore.step>`'s dict)."""
        return {name: getattr(self, name) for name in STEP_RESULTS}

    def env_lists(self, b: int) -> tuple[dict[str, list], bool, bool]:
        """Env ``b``'s per-agent results as Python lists by name, ``truncated`` and ``diverged``: two
        conversions for a single env's dicts (the ParallelEnv)."""
        rows = dict(zip(FLOAT_ROWS, self._f[b].tolist(), strict=True))
        rows.update(zip(INT_ROWS, self._i[b].tolist(), strict=True))
        return rows, bool(self._b[b, B_TRUNCATED]), bool(self._b[b, B_DIVERGED])


class EnvKernel:
    """The compiled step of ``num_envs`` envs of one :class:`~petic_env.envs.core.EnvStepPlan` (its constants,
    packed once into an :class:`EnvPlan`).

    Parameters
    ----------
    plan
        The step's constants (:func:`~petic_env.envs.core.env_step_plan`); nothing else is read.
    num_envs
        Envs ``B`` (it picks the driver and the chunk size).

    The state arrays are bound by name (:meth:`bind`, the names of
    :meth:`PeticCore.state_arrays <petic_env.envs.core.PeticCore.state_arrays>`) and updated in place.
    """

    def __init__(self, plan: EnvStepPlan, num_envs: int) -> None:
        rows = plan.rows
        B = int(num_envs)
        self.B, self.N, self.q, self.state_dim = B, plan.N, plan.q, plan.state_dim
        low, high = plan.action_low, plan.action_high
        self._mode = plan.mode_code  # MODES[plan.action_mode]
        self._lo, self._hi = float(low[0]), float(high[0])
        self._lo2, self._hi2 = float(low[-1]), float(high[-1])  # impulse: the gains' bounds
        self._run = _run_parallel if B >= PARALLEL_MIN_ENVS else _run_serial
        self._chunk = CHUNK if B >= PARALLEL_MIN_ENVS else max(1, min(B, CHUNK))
        w = plan.weights
        # the plan's arrays are read-only; the compiled code gets writable copies (a read-only array is
        # another numba type, so another compiled version)
        values = {f.name: np.array(v) if isinstance(v := getattr(rows, f.name), np.ndarray) else v
                  for f in dataclasses.fields(rows)}
        values.update(
            dt=float(plan.dt), sqrt_dt=math.sqrt(plan.dt), bound=compiled_bound(plan.divergence_bound),
            gamma=float(plan.gamma), psi1=float(plan.psi1), psi2=float(plan.psi_after), clip=float(OBS_CLIP),
            lo=self._lo, hi=self._hi, lo2=self._lo2, hi2=self._hi2, T_end=float(plan.T),
            milstein=plan.scheme == "milstein", mode=self._mode, rule=int(plan.rule), sync=bool(plan.synchronous),
            team=bool(plan.team_reward), n_inst=int(plan.n_instants), q=int(plan.q), r=int(plan.remainder),
            m=int(plan.m), N=int(plan.N), chunk=int(self._chunk),
            weights=np.array([w.tracking, w.communication, w.effort]),
            in_deg=np.asarray(plan.in_degree, dtype=np.int64).copy(),
            gcol=_gain_column(plan.action_mode, plan.N), gap=float(plan.gamma_gap),
            gain_shield=bool(plan.gain_shield), box_lo=np.array(plan.gain_box[0], float),
            box_hi=np.array(plan.gain_box[1], float), reward_mode=REWARD_MODES.index(plan.reward_mode),
            wT=float(w.terminal), use_q=bool(plan.use_q), od=int(plan.obs_dim),
            **{f"o_{name}": int(start) for name, start in plan.obs_layout})
        self._plan_values = values
        self.step_plan = plan
        self.plan = structs.build(EnvPlan, self._plan_values)
        self._no_hist = np.zeros((1, 1, 1))
        self._scratch: tuple[np.ndarray, ...] | None = None
        self._mask_all = np.ones(B, dtype=bool)
        self._zero_action = np.zeros((B, plan.N))
        self._W_cur = np.zeros(B)
        self._pool = BufferPool() if B >= PARALLEL_MIN_ENVS else None
        self.S_T: np.ndarray | None = None
        self.state: EnvState | None = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["plan"] = state["state"] = None  # structrefs do not pickle: rebuilt from the arrays
        state["_scratch"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        if "_plan_values" not in state or "step_plan" not in state:
            raise ValueError("this env was pickled by an earlier release of petic-env (packed constants); "
                             "create the env again")
        self.__dict__.update(state)
        self._scratch = None
        self.plan = structs.build(EnvPlan, self._plan_values)

    def bind(self, arrays: Mapping[str, np.ndarray | None]) -> np.ndarray:
        """Bind the state arrays named in ``arrays`` (:data:`ENV_STATE_FIELDS` but ``W_cur``; ``hist`` ``None``
        without a delay history) to :attr:`state`, updated in place by every call.

        The kernel holds the state ``S`` as ``(D, B)`` (rows of envs vectorise): unless ``arrays["S"]`` is
        already its ``(B, D)`` view, it is copied into a new ``(D, B)`` array :attr:`S_T`. Returns the
        ``(B, D)`` view of :attr:`S_T`, which the owner must hold as its state from now on."""
        S = arrays["S"]
        if self.S_T is None or S.base is not self.S_T:
            self.S_T = np.array(S.T, order="C")  # (D, B), owning its memory
        values = dict(arrays, S=self.S_T, W_cur=self._W_cur)
        if values["hist"] is None:
            values["hist"] = self._no_hist
        self.state = structs.build(EnvState, values)
        return self.S_T.T

    def __call__(self, phase: int, action: np.ndarray | None, mask: np.ndarray | None, noise: NoiseStreams,
                 scratch: bool = False) -> tuple[int, StepOutputs | None]:
        """Run ``phase`` (0: post-reset integration of ``mask``; 1: a step with the ``(B, N)`` float ``action``)
        on the bound state (:meth:`bind`); ``noise`` is the streams whose buffers are bound (``nbuf``, ``npos``):
        topped up here before the call.

        Returns ``(bad, outputs)``: ``bad`` is -1 or the flat index of the first invalid action (then nothing
        changed and ``outputs`` is ``None``); ``outputs`` the :class:`StepOutputs` of the step, by name. Phase 0
        writes only the global state and ``W``. With ``scratch``, the per-agent and per-env results are this
        kernel's own arrays, overwritten by its next scratch call (for a caller that copies what it keeps);
        ``state`` and ``W`` are fresh.
        """
        B, N, q, state_dim = self.B, self.N, self.q, self.state_dim
        # a step checks its actions before anything changes, the noise buffers included: in the compiled
        # driver when no top-up is due (one call), else here before the top-up
        in_driver = phase == 1 and noise.ready(q)
        if phase == 1 and not in_driver:
            bad = _invalid_action(action, self._mode, self._lo, self._hi, self._lo2, self._hi2)
            if bad >= 0:
                return bad, None
        # the top-up, or (in_driver) only the count of the step's draws: before the call, so that an
        # interrupted step leaves the count low (a top-up too many), never high
        noise.ensure(q)
        if scratch:
            if self._scratch is None:
                self._scratch = (np.empty((B, 5, N)), np.empty((B, OUT_I_ROWS, N), dtype=np.int64),
                                 np.zeros((B, 2 + N), dtype=np.bool_), np.empty((B, 2)))
            out_f, out_i, out_b, out_e = self._scratch
            out_b.fill(False)
            if self._pool is None:
                gs, W = np.empty((B, state_dim), np.float32), np.empty(B)
            else:
                gs, W = self._pool.get((B, state_dim), np.float32), self._pool.get((B,), np.float64)
        elif self._pool is None:  # small outputs: a fresh allocation is cheaper than the pool's bookkeeping
            out_f, out_i = np.empty((B, 5, N)), np.empty((B, OUT_I_ROWS, N), dtype=np.int64)
            out_b, gs, W = np.zeros((B, 2 + N), dtype=np.bool_), np.empty((B, state_dim), np.float32), np.empty(B)
            out_e = np.empty((B, 2))
        else:
            out_f = self._pool.get((B, 5, N), np.float64)
            out_i = self._pool.get((B, OUT_I_ROWS, N), np.int64)
            out_b = self._pool.get((B, 2 + N), np.bool_)
            out_b.fill(False)
            out_e = self._pool.get((B, 2), np.float64)
            gs = self._pool.get((B, state_dim), np.float32)
            W = self._pool.get((B,), np.float64)
        bad = self._run(2 if in_driver else phase, self.plan, self.state,
                        self._zero_action if action is None else action,
                        self._mask_all if mask is None else mask, out_f, out_i, out_b, out_e, gs, W)
        if bad >= 0:  # the driver found an invalid action and changed nothing: neither did ensure()'s count
            noise.uncount(q)
            return bad, None
        return bad, StepOutputs(out_f, out_i, out_b, out_e, gs, W)
