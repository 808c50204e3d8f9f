"""The compiled engine of :func:`petic_env.simulate.simulate` (``engine="fast"``, the default).

One numba call advances a block of steps for every path: the paths are split into cache-resident
chunks of ``chunk`` paths held as ``(D, C)`` rows (:mod:`petic_env.engines.rows`), chunks run in
parallel threads (``prange``), and each chunk, for each step,

1. takes one SDE step (:mod:`petic_env.laws.sde`, nonlinearity terms from the registry of
   :mod:`petic_env.laws.nonlinearity`) and applies the divergence rule;
2. at a sampling instant asks the firing rule (:func:`petic_env.laws.trigger.fires`: the PETM
   (007)/(07), fixed-period or none) and applies the impulse (00) or (000)/(15)
   (:mod:`petic_env.laws.impulse`, energy weights of :mod:`petic_env.laws.topology`);
3. on the recording grid adds :math:`|y|^2` of its live paths to per-chunk sums (combined by Chan's
   formula) and copies the kept paths' states.

The constants travel in one :class:`SimPlan`, the state in one :class:`SimState` (named fields,
:mod:`petic_env.engines.structs`). The increments are :func:`simulate`'s stream
(:mod:`petic_env.engines.noise`), so results equal the reference engine's to round-off and trigger
events exactly (``tests/test_engines.py``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from petic_env.dynamics import draw_phases
from petic_env.engines import structs
from petic_env.engines.noise import block_steps as noise_block_steps
from petic_env.engines.noise import noise_blocks, prefetch
from petic_env.engines.plan import KernelPlan, csr, step_pattern
from petic_env.engines.rows import (
    compiled_bound,
    count_bad,
    exogenous_rows,
    leader_rows,
    njit,
    nonlinear_rows,
    prange,
    quad,
    sde_csr,
    sde_ell2,
    spmv,
)
from petic_env.laws import impulse as impulse_law
from petic_env.laws import sde as sde_law
from petic_env.laws import topology as energy_law
from petic_env.laws import trigger as trigger_law
from petic_env.laws.registry import FAST_IMPLEMENTS, check_implements

__all__ = ["IMPLEMENTS", "BlockOutput", "SimPlan", "SimState", "run_fast"]

#: What this engine implements, per registry: :data:`petic_env.laws.registry.FAST_IMPLEMENTS` (the table of
#: every engine's declaration, which says what of this module's code each entry describes), checked by
#: :func:`make_sim_plan` before any step.
IMPLEMENTS: dict[str, frozenset[str]] = FAST_IMPLEMENTS

SIM_PLAN_FIELDS = (
    "dt", "sqrt_dt", "bound", "q", "rec_every", "n_steps", "rule", "milstein", "ell",
    "step_ptr", "step_cols", "ca", "cg", "ch",
    "term_in", "term_code", "term_amp", "term_rate", "term_row", "noise_index",
    "E_ptr", "E_idx", "E_val", "cz", "Y_ptr", "Y_idx", "Y_val", "yc", "M_ptr", "M_idx", "M_val", "mc",
    "agent_of", "n0", "gains", "alpha", "e_offset", "power", "upd_cost", "form",
    "P_diag", "P_full", "P_is_diag", "gamma", "psi2", "lag_int", "lag_frac", "hist_len", "keep", "chunk",
    # the mixed threshold's epsilon; the exogenous terms (additive noise, leader input), has_exo: any of them
    "eps", "has_exo", "has_in", "add_ptr", "add_ch", "add_val", "in_ptr", "in_idx", "in_val", "in_row", "in_amp",
    "in_freq",
)
SIM_STATE_FIELDS = ("S", "alive", "dstep", "hist", "updates", "n_fired", "last_W", "psi", "fired_keep",
                    "rec_sum", "rec_sq", "rec_n", "traj", "phase")

if structs.HAVE_STRUCTREF:
    class SimPlanType(structs._Unliteral):
        pass

    class SimPlan(structs.structref.StructRefProxy):
        """Constants of :func:`_run_block` (fields :data:`SIM_PLAN_FIELDS`; :func:`make_sim_plan`)."""

    class SimStateType(structs._Unliteral):
        pass

    class SimState(structs.structref.StructRefProxy):
        """State of :func:`_run_block`, updated in place (fields :data:`SIM_STATE_FIELDS`)."""

    @njit(cache=True)
    def _new_sim_plan(*args):  # noqa: ANN002, ANN202 - cached constructors (structs.define)
        return SimPlan(*args)

    @njit(cache=True)
    def _new_sim_state(*args):  # noqa: ANN002, ANN202
        return SimState(*args)

    structs.define(SimPlanType, SimPlan, SIM_PLAN_FIELDS, _new_sim_plan)
    structs.define(SimStateType, SimState, SIM_STATE_FIELDS, _new_sim_state)


def n_record(n_steps: int, rec_every: int) -> int:
    """Points of the recording grid: ``t = 0``, every ``rec_every`` steps, and the last step."""
    return 1 + n_steps // rec_every + (1 if n_steps % rec_every else 0)


def make_sim_plan(plan: KernelPlan, *, rule: str, scheme: str, n_steps: int, rec_every: int, bound: float,
                  keep: int, chunk: int) -> SimPlan:
    """The :class:`SimPlan` of ``plan`` for one run.

    Raises
    ------
    UnimplementedVariant
        When ``rule``, ``scheme``, the plan's impulse form or a nonlinearity kind is not in :data:`IMPLEMENTS`
        (:func:`petic_env.laws.registry.check_implements`): unknown codes never reach :func:`_run_block`.
    """
    check_implements("fast", IMPLEMENTS, nonlinearity=plan.kinds, trigger=rule, impulse_form=plan.impulse_form,
                     scheme=scheme, **(plan.features or {}))
    milstein = sde_law.scheme_code(scheme) == sde_law.SCHEME_CODES["milstein"]
    ell, ptr, cols, (ca, cg, ch) = step_pattern(plan)
    E_ptr, E_idx, E_val = csr(plan.E)
    Y_ptr, Y_idx, Y_val = csr(plan.Y)
    M_ptr, M_idx, M_val = csr(plan.M)
    ti, _, ta, tr, tc = plan.terms
    ny = plan.Y.shape[0]
    # writable arrays only: a read-only one (a frozen leader input's) would type, and compile, _run_block apart
    exo = {k: v if v.flags.writeable else v.copy() for k, v in plan.exogenous_rows().items()}
    return structs.build(SimPlan, dict(
        dt=float(plan.dt), sqrt_dt=math.sqrt(plan.dt), bound=compiled_bound(bound), q=int(plan.q), rec_every=int(rec_every),
        n_steps=int(n_steps), rule=trigger_law.rule_code(rule), milstein=bool(milstein), ell=bool(ell),
        step_ptr=ptr, step_cols=np.ascontiguousarray(cols.ravel()), ca=np.ascontiguousarray(ca.ravel()),
        cg=np.ascontiguousarray(cg.ravel()), ch=np.ascontiguousarray(ch.ravel()),
        term_in=ti, term_code=tc, term_amp=ta, term_rate=tr, term_row=plan.term_row(),
        noise_index=plan.noise_index, E_ptr=E_ptr, E_idx=E_idx, E_val=E_val, cz=np.asarray(plan.c, float),
        Y_ptr=Y_ptr, Y_idx=Y_idx, Y_val=Y_val, yc=np.asarray(plan.yc, float), M_ptr=M_ptr, M_idx=M_idx,
        M_val=M_val, mc=np.asarray(plan.mc, float), agent_of=plan.agent_of, n0=int(plan.model.n0),
        gains=plan.gains, alpha=float(plan.alpha), e_offset=float(plan.offset), power=np.asarray(plan.power, float),
        upd_cost=float(plan.update_cost), form=int(plan.form),
        P_diag=plan.P_diag if plan.P_diag is not None else np.ones(ny), P_full=np.ascontiguousarray(plan.P),
        P_is_diag=plan.P_diag is not None, gamma=float(plan.gamma), psi2=float(plan.psi2),
        lag_int=int(plan.lag_int), lag_frac=float(plan.lag_frac), hist_len=int(plan.hist_len), keep=int(keep),
        chunk=int(chunk), eps=float(plan.eps), has_exo=bool(plan.n_add or plan.leader_input is not None),
        has_in=plan.leader_input is not None, **exo))


@njit(parallel=True, nogil=True, cache=True)
def _run_block(p, st, dW, k_start, n_block):  # noqa: ANN001, ANN202, C901
    """Advance every path ``n_block`` steps from step ``k_start`` with the increments ``dW``
    ``(n_block, n_noise, B)``; ``p`` a :class:`SimPlan`, ``st`` a :class:`SimState` (updated in place).

    Every field is read once into a local before the parallel loop (a structref field read inside it would
    touch the shared reference count from every thread)."""
    S, alive, dstep, hist, updates, n_fired = st.S, st.alive, st.dstep, st.hist, st.updates, st.n_fired
    last_W, psi, fired_keep, rec_sum, rec_sq, rec_n, traj = (st.last_W, st.psi, st.fired_keep, st.rec_sum,
                                                             st.rec_sq, st.rec_n, st.traj)
    Y_ptr = p.Y_ptr
    Y_idx = p.Y_idx
    Y_val = p.Y_val
    yc = p.yc
    P_full = p.P_full
    P_diag = p.P_diag
    P_is_diag = p.P_is_diag
    lag_frac = p.lag_frac
    gains = p.gains
    term_row = p.term_row
    term_in = p.term_in
    term_code = p.term_code
    term_amp = p.term_amp
    term_rate = p.term_rate
    step_cols = p.step_cols
    step_ptr = p.step_ptr
    ca = p.ca
    cg = p.cg
    ch = p.ch
    noise_index = p.noise_index
    form = p.form
    power = p.power
    milstein = p.milstein
    e_offset = p.e_offset
    alpha = p.alpha
    upd_cost = p.upd_cost
    E_ptr = p.E_ptr
    E_idx = p.E_idx
    E_val = p.E_val
    cz = p.cz
    M_ptr = p.M_ptr
    M_idx = p.M_idx
    M_val = p.M_val
    mc = p.mc
    agent_of = p.agent_of
    rule = p.rule
    reads_w = trigger_law.reads_W(rule)  # the rule reads W(y(t)) (laws.trigger.RULES_READING_W)
    ell = p.ell
    n0 = p.n0
    psi2 = p.psi2
    gamma = p.gamma
    lag_int = p.lag_int
    eps = p.eps
    has_exo = p.has_exo
    has_in = p.has_in
    add_ptr, add_ch, add_val = p.add_ptr, p.add_ch, p.add_val
    in_ptr, in_idx, in_val, in_row, in_amp, in_freq = p.in_ptr, p.in_idx, p.in_val, p.in_row, p.in_amp, p.in_freq
    phase = st.phase

    D, B = S.shape
    nz = E_ptr.shape[0] - 1
    ny = Y_ptr.shape[0] - 1
    N = gains.shape[0]
    n_noise = dW.shape[1]
    L = p.hist_len
    chunk = p.chunk
    n_chunks = (B + chunk - 1) // chunk
    n_samples = fired_keep.shape[0]
    n_terms = term_in.shape[0]
    keep = p.keep
    dt, sqrt_dt, bound, q, rec_every, n_steps = p.dt, p.sqrt_dt, p.bound, p.q, p.rec_every, p.n_steps
    ones_y = np.ones(ny)
    if ell:  # the two-entry rows as (D, 2)
        cols2, ca2, cg2, ch2 = step_cols.reshape((D, 2)), ca.reshape((D, 2)), cg.reshape((D, 2)), ch.reshape((D, 2))
    else:
        cols2, ca2, cg2, ch2 = (step_cols.reshape((1, -1)), ca.reshape((1, -1)), cg.reshape((1, -1)),
                                ch.reshape((1, -1)))
    for ci in prange(n_chunks):
        b0 = ci * chunk
        C = min(B, b0 + chunk) - b0
        Sl = np.empty((D, C))
        Nl = np.empty((D, C))
        for d in range(D):
            for j in range(C):
                Sl[d, j] = S[d, b0 + j]
        F = np.zeros((n_terms + 1, C))
        wb = np.empty((n_noise, C))
        acc = np.empty(C)
        r1 = np.empty(C)
        r2 = np.empty(C)
        r3 = np.empty(C)
        buf = np.empty((max(nz, ny), C))
        jump = np.empty((nz, C))
        Sd = np.empty((D, C))
        sq = np.empty(C)
        fire = np.zeros(C, dtype=np.bool_)
        scale = np.empty((N, C))
        ub = np.zeros((n0 if has_in else 0, C))  # u_0(t) of the lanes (the leader input)
        tl = np.empty(C)
        n_alive = 0
        for j in range(C):
            n_alive += alive[b0 + j]
        for kk in range(n_block):
            step = k_start + kk + 1
            if n_alive:
                # ---- SDE step (03)/(05) or (01)-(02)
                for r in range(n_noise):
                    src = dW[kk, r]
                    dst = wb[r]
                    for j in range(C):
                        dst[j] = src[b0 + j] * sqrt_dt
                nonlinear_rows(Sl, F, term_in, term_code, term_amp, term_rate)
                if ell:
                    sde_ell2(Sl, Nl, cols2, ca2, cg2, ch2, term_row, F, noise_index, wb, dt, milstein, acc)
                else:
                    sde_csr(Sl, Nl, step_ptr, step_cols, ca, cg, ch, term_row, F, noise_index, wb,
                            dt, milstein, acc, r1, r2, r3)
                if has_exo:  # additive noise and leader input (plan constants: nothing without them)
                    if has_in:
                        for j in range(C):
                            tl[j] = (step - 1) * dt  # the step's left point t_k
                        leader_rows(ub, in_row, in_amp, in_freq, phase, b0, tl)
                    exogenous_rows(Nl, add_ptr, add_ch, add_val, wb, in_ptr, in_idx, in_val, ub, dt, acc)
                # ---- divergence: a path beyond the bound (or non-finite) is stopped at its last state
                if count_bad(acc, bound):
                    for j in range(C):
                        bad = not alive[b0 + j]  # stopped earlier: stays frozen
                        if not bad and not (acc[j] <= bound):
                            for d in range(D):
                                bad |= not sde_law.within_bound(Nl[d, j], bound)
                            if bad:
                                alive[b0 + j] = False
                                dstep[b0 + j] = step
                                n_alive -= 1
                        if bad:
                            for d in range(D):
                                Nl[d, j] = Sl[d, j]
                elif n_alive < C:  # frozen paths keep their state
                    for j in range(C):
                        if not alive[b0 + j]:
                            for d in range(D):
                                Nl[d, j] = Sl[d, j]
                Sl, Nl = Nl, Sl
                if L:
                    slot = step % L
                    for d in range(D):
                        for j in range(C):
                            if alive[b0 + j]:
                                hist[slot, d, b0 + j] = Sl[d, j]
            # ---- sampling instant: the firing rule and the impulse (00)/(000)
            if rule != 3 and step % q == 0:
                s = step // q - 1
                tm = step * dt
                ew = trigger_law.time_weight(gamma, tm)  # every path is at t = tm
                anyf = False
                if n_alive:
                    if reads_w:  # the PETM needs W(y(t)) (laws.trigger.RULES_READING_W)
                        spmv(buf, Y_ptr, Y_idx, Y_val, yc, Sl)
                        quad(sq, buf, ny, P_diag, P_full, P_is_diag)
                    for j in range(C):
                        W = trigger_law.weighted(ew, sq[j]) if reads_w else 0.0
                        fire[j] = alive[b0 + j] and trigger_law.fires(rule, W, psi[b0 + j], last_W[b0 + j], 1.0, eps)
                        anyf |= fire[j]
                if anyf:
                    if L:  # delayed state S(t - tau_s) from the ring buffer, linear interpolation
                        sl0, sl1 = impulse_law.delay_slots(step, lag_int, L)
                        for d in range(D):
                            for j in range(C):
                                v = impulse_law.delayed_state(hist[sl0, d, b0 + j], hist[sl1, d, b0 + j], lag_frac)
                                Sd[d, j] = v
                    else:
                        for d in range(D):
                            for j in range(C):
                                Sd[d, j] = Sl[d, j]
                    for i in range(N):
                        if upd_cost == 0.0:  # tau_i(t) is the same on every path: one exp per agent
                            si_ = impulse_law.impulse_scale(gains[i], energy_law.energy_weight(
                                alpha, energy_law.energy_consumption(tm, e_offset, power[i], 0.0, 0.0)))
                            for j in range(C):
                                scale[i, j] = si_
                        else:
                            for j in range(C):
                                tau = energy_law.energy_consumption(tm, e_offset, power[i],
                                                                    updates[i, b0 + j], upd_cost)
                                scale[i, j] = impulse_law.impulse_scale(gains[i],
                                                                        energy_law.energy_weight(alpha, tau))
                    spmv(jump, M_ptr, M_idx, M_val, mc, Sd)
                    if impulse_law.reads_z(form):  # the reset form reads z(t_s^-) (laws.impulse.FORMS_READING_Z)
                        spmv(buf, E_ptr, E_idx, E_val, cz, Sl)
                    for jz in range(nz):
                        ag = agent_of[jz]
                        row = Sl[n0 + jz]
                        jr = jump[jz]
                        sc = scale[ag]
                        zb = buf[jz]
                        for j in range(C):
                            v = impulse_law.impulse_jump(jr[j], sc[j], zb[j], form)
                            if fire[j]:
                                row[j] = row[j] + v
                    for j in range(C):
                        n_fired[b0 + j] += fire[j]
                        for i in range(N):
                            updates[i, b0 + j] += fire[j]
                    if L:
                        slot = step % L
                        for d in range(D):
                            for j in range(C):
                                hist[slot, d, b0 + j] = Sl[d, j]
                    if rule == 1:  # the PETM's new reference W(y(t_s^+)) and psi_2 (07)
                        spmv(buf, Y_ptr, Y_idx, Y_val, yc, Sl)
                        quad(sq, buf, ny, P_diag, P_full, P_is_diag)
                        for j in range(C):  # eq. (07)
                            last_W[b0 + j], psi[b0 + j] = trigger_law.reference_after_event(
                                fire[j], trigger_law.weighted(ew, sq[j]), psi2, last_W[b0 + j], psi[b0 + j])
                if s < n_samples:
                    for j in range(C):
                        if b0 + j < keep:
                            fired_keep[s, b0 + j] = fire[j] and anyf
            # ---- recording: |y|^2 over live paths, and the kept paths' states
            if step % rec_every == 0 or step == n_steps:
                ri = step // rec_every if step % rec_every == 0 else n_steps // rec_every + 1
                if n_alive:
                    spmv(buf, Y_ptr, Y_idx, Y_val, yc, Sl)
                    quad(sq, buf, ny, ones_y, P_full, True)
                    ssum, ssq, cnt = 0.0, 0.0, 0
                    for j in range(C):
                        if alive[b0 + j]:
                            ssum += sq[j]
                            cnt += 1
                    if cnt:  # two-pass within the chunk; chunks are combined by Chan's formula
                        mu = ssum / cnt
                        for j in range(C):
                            if alive[b0 + j]:
                                ssq += (sq[j] - mu) * (sq[j] - mu)
                    rec_sum[ci, ri] = ssum
                    rec_sq[ci, ri] = ssq
                    rec_n[ci, ri] = cnt
                for j in range(min(C, keep - b0)):
                    for d in range(D):
                        traj[ri, b0 + j, d] = Sl[d, j]
        for d in range(D):
            for j in range(C):
                S[d, b0 + j] = Sl[d, j]


@dataclass
class BlockOutput:
    """What :func:`run_fast` (and the other engines) return for one block of paths."""

    alive: np.ndarray        # (B,)
    dstep: np.ndarray        # (B,) step of divergence, -1
    updates: np.ndarray      # (B, N) impulses per follower
    n_fired: np.ndarray      # (B,) impulse instants
    fired_keep: np.ndarray   # (K, S) impulse flags of the kept paths
    rsum: np.ndarray         # (T,) sum of |y|^2 over live paths
    rM2: np.ndarray          # (T,) centred sum of squares
    rn: np.ndarray           # (T,) live paths
    traj: np.ndarray         # (K, T, D) kept paths' stacked states


def combine(rsum: np.ndarray, rM2: np.ndarray, rn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-chunk sums and centred sums of squares ``(n_chunks, T)`` -> totals ``sum, M2, n`` (Chan et al.)."""
    n = rn.sum(axis=0)
    tot = rsum.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, tot / np.maximum(n, 1), 0.0)
        mc = np.where(rn > 0, rsum / np.maximum(rn, 1), 0.0)
    M2 = (rM2 + rn * (mc - mean) ** 2).sum(axis=0)
    return tot, M2, n


def _scheme_name(scheme: str | None, milstein: bool | None) -> str:
    """The scheme of ``scheme=`` or of the boolean ``milstein=`` (exactly one of them)."""
    if (scheme is None) == (milstein is None):
        from petic_env.errors import ConfigError

        raise ConfigError("scheme", f"give scheme= (one of {sde_law.SCHEMES}) or milstein=, not both or neither")
    return scheme if scheme is not None else ("milstein" if milstein else "euler")


def run_fast(plan: KernelPlan, rng: np.random.Generator, B: int, n_steps: int, *, rule: str,
             scheme: str | None = None, milstein: bool | None = None,
             rec_every: int, bound: float, keep: int, chunk: int = 256, block_steps: int | None = None,
             threads: int | None = None, prefetch_noise: bool = True,
             progress: Callable[[int], None] | None = None) -> BlockOutput:
    """Run ``B`` paths for ``n_steps`` steps with the compiled kernel; the increments from ``rng``.

    ``scheme``: a name of :data:`petic_env.laws.sde.SCHEMES` (``milstein=``: the older boolean spelling,
    ``True`` for ``"milstein"``; give one of the two).
    ``progress(steps)`` is called after each kernel call with the steps it advanced (every path).

    Raises
    ------
    UnimplementedVariant
        For a variant this engine does not implement (:data:`IMPLEMENTS`), before any step.
    """
    scheme = _scheme_name(scheme, milstein)
    kernel = _run_block
    import numba

    D, N = plan.D, plan.N
    n_noise = plan.model.n_noise
    nthreads = numba.get_num_threads() if threads is None else int(threads)
    chunk = max(1, min(int(chunk), -(-B // max(1, nthreads))))
    n_chunks = -(-B // chunk)
    n_rec = n_record(n_steps, rec_every)
    K = min(int(keep), B)
    p = make_sim_plan(plan, rule=rule, scheme=scheme, n_steps=n_steps, rec_every=rec_every, bound=bound,
                      keep=K, chunk=chunk)
    S = np.array(np.broadcast_to(plan.model.initial_state[:, None], (D, B)), order="C")
    L = plan.hist_len
    y0 = plan.model.initial_state @ plan.Y.T - plan.yc
    W0, psi0 = trigger_law.initial_reference(y0 @ plan.P @ y0, plan.gamma, plan.psi1)  # eq. (007)
    a = dict(
        S=S, alive=np.ones(B, dtype=np.bool_), dstep=np.full(B, -1, dtype=np.int64),
        hist=np.repeat(S[None], L, axis=0) if L else np.zeros((1, 1, 1)),
        updates=np.zeros((N, B), dtype=np.int64), n_fired=np.zeros(B, dtype=np.int64),
        last_W=np.full(B, float(W0)), psi=np.full(B, float(psi0)), fired_keep=np.zeros((max(n_steps // plan.q, 1), max(K, 1)), dtype=np.bool_),
        rec_sum=np.zeros((n_chunks, n_rec)), rec_sq=np.zeros((n_chunks, n_rec)),
        rec_n=np.zeros((n_chunks, n_rec), dtype=np.int64), traj=np.zeros((n_rec, max(K, 1), D)))
    a["traj"][0, :K] = plan.model.initial_state
    sq0 = float(plan.virtual_sq(plan.model.initial_state[None])[0])  # t = 0: identical paths, variance 0
    a["rec_n"][:, 0] = [min(B, (ci + 1) * chunk) - ci * chunk for ci in range(n_chunks)]
    a["rec_sum"][:, 0] = a["rec_n"][:, 0] * sq0
    a["phase"] = np.ascontiguousarray(draw_phases(plan.leader_input, rng, B))  # (B, K), before any increment
    st = structs.build(SimState, a)  # shares the arrays of ``a`` (the kernel writes into them)
    if block_steps is None:  # about 4 MB of increments per kernel call
        block_steps = noise_block_steps(B, n_noise, n_steps)
    old = numba.get_num_threads()
    if threads:
        numba.set_num_threads(int(threads))
    try:
        k = 0
        blocks = noise_blocks(rng, B, n_noise, n_steps, block_steps)
        for dW in prefetch(blocks, prefetch_noise and n_steps > block_steps):
            kernel(p, st, dW, k, dW.shape[0])
            k += dW.shape[0]
            if progress is not None:
                progress(dW.shape[0])
    finally:
        if threads:
            numba.set_num_threads(old)
    rsum, rM2, rn = combine(a["rec_sum"], a["rec_sq"], a["rec_n"])
    n_samples = n_steps // plan.q
    return BlockOutput(alive=a["alive"], dstep=a["dstep"], updates=a["updates"].T.copy(), n_fired=a["n_fired"],
                       fired_keep=a["fired_keep"][:n_samples, :K].T.copy(), rsum=rsum, rM2=rM2, rn=rn,
                       traj=a["traj"][:, :K].transpose(1, 0, 2).copy())
