"""Compiled env step: one numba call per :meth:`PeticCore.step <petic_env.envs.core.PeticCore.step>`.

The numpy path of :class:`~petic_env.envs.core.PeticCore` issues a few dozen
numpy calls per env step on arrays of a few dozen entries; at about a
microsecond each they, not the arithmetic, set the speed of a single env.
:class:`EnvKernel` does the whole step (the PETM decision, the impulse
(00)/(000), the :math:`\\Delta/dt` Euler-Maruyama or Milstein sub-steps of
(03)/(05), the divergence rule, the reward and the observation) in one
compiled call, on the state arrays of the core's
:class:`~petic_env.simulate.ClosedLoop` (updated in place), with the same
Wiener increments (the core's :class:`~petic_env.envs.core.NoiseStreams`).

It reuses the structured helpers of :mod:`petic_env.kernels`: drift,
diffusion and the impulse map as sparse rows, the state of a chunk of envs
held as ``(D, C)`` so that loops over envs vectorise, and the branch-free
sine. Chunks of envs run in parallel threads (numba ``prange``) when the
batch is large.

Results equal the numpy path to floating-point tolerance (summation order
and the polynomial sine differ in the last bits; ``tests/test_envs_kernel.py``).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from petic_env.kernels import (
    HAVE_NUMBA,
    KernelPlan,
    _csr,
    _nonlinear,
    _sde_csr,
    _sde_ell2,
    _spmv,
    _step_pattern,
    njit,
    prange,
)

if TYPE_CHECKING:  # pragma: no cover
    from petic_env.envs.core import PeticCore

__all__ = ["HAVE_NUMBA", "EnvKernel"]

# order of the packed constants (see EnvKernel.__init__)
_F_ARRAYS = ("ca", "cg", "ch", "sin_amp", "sin_freq", "tanh_amp", "tanh_freq", "E_val", "cz", "Y_val", "yc",
             "M_val", "mc", "gains", "power", "P_diag", "P_full", "P_ii", "H")
_I_ARRAYS = ("ptr", "cols", "sin_in", "tanh_in", "fidx", "noise_index", "E_ptr", "E_idx", "Y_ptr", "Y_idx",
             "M_ptr", "M_idx", "agent_of", "neighbours", "in_degree")
PARALLEL_MIN_ENVS = 256  # below this a single thread is faster than starting the pool
CHUNK = 64               # envs per chunk: a (D, CHUNK) float64 block stays in L1


@njit(cache=True, nogil=True)
def _quad_rows(out, yb, ny, P_diag, P_full, P_is_diag):
    """``out[j] = y_j^T P y_j`` for ``yb`` of shape ``(ny, C)`` (eq. of :math:`W`, section III-A)."""
    C = out.shape[0]
    for j in range(C):
        out[j] = 0.0
    if P_is_diag:
        for k in range(ny):
            pk = P_diag[k]
            for j in range(C):
                out[j] += pk * yb[k, j] * yb[k, j]
    else:
        for k in range(ny):
            for l in range(ny):
                pkl = P_full[k, l]
                if pkl != 0.0:
                    for j in range(C):
                        out[j] += yb[k, j] * pkl * yb[l, j]


@njit(cache=True, nogil=True)
def _agent_cost(cost, yb, P_ii, N, m, C, dt, lanes):
    """``cost[i, j] += (y_i^T P_ii y_i) dt`` for the lanes ``j`` with ``lanes[j]``."""
    for i in range(N):
        for j in range(C):
            if lanes[j]:
                acc = 0.0
                for k in range(m):
                    yk = yb[i * m + k, j]
                    for l in range(m):
                        acc += yk * P_ii[i, k, l] * yb[i * m + l, j]
                cost[i, j] += acc * dt


@njit(cache=True, nogil=True)
def _chunk(b0, C, phase, S, kstep, upd, alive, dstep, hist, inst, last_t, last_W, psi, pending,  # noqa: C901
           tot_upd, tot_msg, sqint, action, mask, nbuf, npos, out_f, out_i, out_b, obs, W_out,
           fc, ic, fb, foff, ib, ioff):
    """Advance envs ``b0 .. b0 + C`` (``phase`` 0: integrate the ``mask`` envs ``q`` sub-steps after a
    reset; 1: one env step). Every array is indexed by env first, as in :class:`ClosedLoop`."""
    # ---------------------------------------------------------------- constants
    dt, sqrt_dt, bound, alpha, e_off = fc[0], fc[1], fc[2], fc[3], fc[4]
    upd_cost, gamma, psi2, lag_frac = fc[5], fc[6], fc[8], fc[9]
    wy, wc, wu, clip = fc[10], fc[11], fc[12], fc[13]
    ell, milstein, n0, reset_form, P_is_diag, lag_int = ic[0], ic[1] != 0, ic[2], ic[3], ic[4], ic[5]
    mode, sync, team, n_inst, q, r = ic[6], ic[7], ic[8], ic[9], ic[10], ic[11]
    m, N, D, nz, ny, n_noise = ic[12], ic[13], ic[14], ic[15], ic[16], ic[17]
    n_sin, n_tanh, L = ic[18], ic[19], ic[20]
    ca_f, cg_f, ch_f = fb[foff[0]:foff[1]], fb[foff[1]:foff[2]], fb[foff[2]:foff[3]]
    sin_amp, sin_freq = fb[foff[3]:foff[4]], fb[foff[4]:foff[5]]
    tanh_amp, tanh_freq = fb[foff[5]:foff[6]], fb[foff[6]:foff[7]]
    E_val, cz = fb[foff[7]:foff[8]], fb[foff[8]:foff[9]]
    Y_val, yc = fb[foff[9]:foff[10]], fb[foff[10]:foff[11]]
    M_val, mc = fb[foff[11]:foff[12]], fb[foff[12]:foff[13]]
    gains, power, P_diag = fb[foff[13]:foff[14]], fb[foff[14]:foff[15]], fb[foff[15]:foff[16]]
    P_full = fb[foff[16]:foff[17]].reshape((ny, ny))
    P_ii = fb[foff[17]:foff[18]].reshape((N, m, m))
    H = fb[foff[18]:foff[19]].reshape((N, N))
    ptr, cols_f = ib[ioff[0]:ioff[1]], ib[ioff[1]:ioff[2]]
    sin_in, tanh_in = ib[ioff[2]:ioff[3]], ib[ioff[3]:ioff[4]]
    fidx, noise_index = ib[ioff[4]:ioff[5]], ib[ioff[5]:ioff[6]]
    E_ptr, E_idx = ib[ioff[6]:ioff[7]], ib[ioff[7]:ioff[8]]
    Y_ptr, Y_idx = ib[ioff[8]:ioff[9]], ib[ioff[9]:ioff[10]]
    M_ptr, M_idx = ib[ioff[10]:ioff[11]], ib[ioff[11]:ioff[12]]
    agent_of = ib[ioff[12]:ioff[13]]
    nbr = ib[ioff[13]:ioff[14]].reshape((N, N))
    in_deg = ib[ioff[14]:ioff[15]]
    if ell:
        cols = cols_f.reshape((D, 2))
        ca, cg, ch = ca_f.reshape((D, 2)), cg_f.reshape((D, 2)), ch_f.reshape((D, 2))
    else:
        cols = cols_f.reshape((1, cols_f.shape[0]))
        ca, cg, ch = ca_f.reshape((1, ca_f.shape[0])), cg_f.reshape((1, cg_f.shape[0])), \
            ch_f.reshape((1, ch_f.shape[0]))
    # ---------------------------------------------------------------- chunk buffers (D, C)
    Sl = np.empty((D, C))
    Nl = np.empty((D, C))
    for d in range(D):
        for j in range(C):
            Sl[d, j] = S[b0 + j, d]
    F = np.zeros((n_sin + n_tanh + 1, C))
    wb = np.zeros((n_noise, C))
    acc = np.empty(C)
    r1 = np.empty(C)
    r2 = np.empty(C)
    r3 = np.empty(C)
    yb = np.empty((max(ny, nz), C))
    zb = np.empty((nz, C))
    jump = np.empty((nz, C))
    Sd = np.empty((D, C))
    sq = np.empty(C)
    tm = np.empty(C)
    fire = np.zeros((N, C), dtype=np.bool_)
    scale = np.empty((N, C))
    cost1 = np.zeros((N, C))
    cost2 = np.zeros((N, C))
    last = np.zeros(C, dtype=np.bool_)
    lanes = np.zeros(C, dtype=np.bool_)
    moving = np.zeros(C, dtype=np.bool_)
    used = np.zeros(C, dtype=np.int64)
    # ---------------------------------------------------------------- reset: W(y(0), 0)
    if phase == 0:
        _spmv(yb, Y_ptr, Y_idx, Y_val, yc, Sl)
        _quad_rows(sq, yb, ny, P_diag, P_full, P_is_diag)
        for j in range(C):
            if mask[b0 + j]:
                for i in range(N):
                    last_W[b0 + j, i] = sq[j]  # e^{gamma 0} = 1
    # ---------------------------------------------------------------- decision and impulse (00)/(000)
    if phase == 1:
        for j in range(C):
            tm[j] = kstep[b0 + j] * dt
        _spmv(yb, Y_ptr, Y_idx, Y_val, yc, Sl)
        _quad_rows(sq, yb, ny, P_diag, P_full, P_is_diag)
        anyf = False
        for j in range(C):
            b = b0 + j
            W = math.exp(gamma * tm[j]) * sq[j]
            fj = False
            for i in range(N):
                if mode == 0:
                    f = action[b, i] != 0.0
                else:
                    f = W > psi[b, i] * last_W[b, i]
                fire[i, j] = f
                fj |= f
            for i in range(N):
                if sync and fj:
                    fire[i, j] = True
                fire[i, j] = fire[i, j] and alive[b]
                anyf |= fire[i, j]
        for i in range(N):
            for j in range(C):
                out_f[b0 + j, 1, i] = 0.0
        if anyf:
            if L:  # delayed state S(t - tau_s), linear interpolation between grid points
                for j in range(C):
                    k0 = max(kstep[b0 + j] - lag_int, 0)
                    sl0 = k0 % L
                    sl1 = max(k0 - 1, 0) % L
                    for d in range(D):
                        v = hist[sl0, b0 + j, d]
                        if lag_frac:
                            v = (1.0 - lag_frac) * v + lag_frac * hist[sl1, b0 + j, d]
                        Sd[d, j] = v
            else:
                for d in range(D):
                    for j in range(C):
                        Sd[d, j] = Sl[d, j]
            for i in range(N):
                for j in range(C):
                    b = b0 + j
                    tau = e_off + power[i] * tm[j] + upd_cost * upd[b, i]
                    g = action[b, i] if mode == 2 else gains[i]
                    scale[i, j] = g * math.exp(-alpha * tau)
            _spmv(jump, M_ptr, M_idx, M_val, mc, Sd)
            if reset_form:
                _spmv(zb, E_ptr, E_idx, E_val, cz, Sl)
            for jz in range(nz):
                ag = agent_of[jz]
                for j in range(C):
                    v = jump[jz, j] * scale[ag, j]
                    if reset_form:
                        v -= zb[jz, j]
                    if fire[ag, j]:
                        Sl[n0 + jz, j] += v
                        out_f[b0 + j, 1, ag] += v * v
            for j in range(C):
                b = b0 + j
                for i in range(N):
                    upd[b, i] += fire[i, j]
            if L:
                for j in range(C):
                    slot = kstep[b0 + j] % L
                    for d in range(D):
                        hist[slot, b0 + j, d] = Sl[d, j]
            _spmv(yb, Y_ptr, Y_idx, Y_val, yc, Sl)
            _quad_rows(sq, yb, ny, P_diag, P_full, P_is_diag)
            for j in range(C):
                b = b0 + j
                Wp = math.exp(gamma * tm[j]) * sq[j]
                for i in range(N):
                    if fire[i, j]:
                        last_W[b, i] = Wp
                        psi[b, i] = action[b, i] if mode == 1 else psi2
                        last_t[b, i] = tm[j]
                        pending[b, i] = False
        for j in range(C):
            b = b0 + j
            for i in range(N):
                rec = in_deg[i] if fire[i, j] else 0
                sent = 0
                for a in range(N):
                    if fire[a, j]:
                        sent += nbr[a, i]
                out_i[b, 0, i] = fire[i, j]
                out_i[b, 1, i] = sent
                out_i[b, 2, i] = rec
                tot_upd[b, i] += fire[i, j]
                tot_msg[b, i] += sent + rec
            inst[b] += 1
            last[j] = inst[b] >= n_inst
    # ---------------------------------------------------------------- sub-steps of (03)/(05)
    n_sub = q
    for s in range(n_sub):
        any_lane = False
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
        _nonlinear(Sl, F[:n_sin], sin_in, sin_amp, sin_freq, True)
        _nonlinear(Sl, F[n_sin:n_sin + n_tanh], tanh_in, tanh_amp, tanh_freq, False)
        if ell:
            _sde_ell2(Sl, Nl, cols, ca, cg, ch, fidx, F, noise_index, wb, dt, milstein, acc)
        else:
            _sde_csr(Sl, Nl, ptr, cols[0], ca[0], cg[0], ch[0], fidx, F, noise_index, wb, dt, milstein,
                     acc, r1, r2, r3)
        for j in range(C):
            b = b0 + j
            if moving[j] and not (acc[j] <= bound):
                bad = False
                for d in range(D):
                    bad |= not (abs(Nl[d, j]) <= bound)
                if bad:
                    alive[b] = False
                    dstep[b] = kstep[b] + 1
                    moving[j] = False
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
        _spmv(yb, Y_ptr, Y_idx, Y_val, yc, Sl)
        if phase == 1:
            _agent_cost(cost1 if s < r else cost2, yb, P_ii, N, m, C, dt, lanes)
        # int |y|^2 dt of the episode, also over the first period after a reset
        for j in range(C):
            if lanes[j] and alive[b0 + j]:
                a2 = 0.0
                for k in range(ny):
                    a2 += yb[k, j] * yb[k, j]
                sqint[b0 + j] += a2 * dt
    for j in range(C):
        npos[b0 + j] += used[j]
        for d in range(D):
            S[b0 + j, d] = Sl[d, j]
    # ---------------------------------------------------------------- reward
    if phase == 1:
        for j in range(C):
            b = b0 + j
            tot = 0.0
            for i in range(N):
                tr = cost1[i, j] + cost2[i, j]
                out_f[b, 2, i] = tr
                rw = -(wy * tr + wc * (out_i[b, 1, i] + out_i[b, 2, i]) + wu * out_f[b, 1, i])
                out_f[b, 0, i] = rw
                tot += rw
            if team:
                for i in range(N):
                    out_f[b, 0, i] = tot
            out_b[b, 1] = not alive[b]
            out_b[b, 0] = last[j] or not alive[b]
    # ---------------------------------------------------------------- observation
    _spmv(yb, Y_ptr, Y_idx, Y_val, yc, Sl)
    _quad_rows(sq, yb, ny, P_diag, P_full, P_is_diag)
    for j in range(C):
        b = b0 + j
        t = kstep[b] * dt
        W = math.exp(gamma * t) * sq[j]
        W_out[b] = W
        for i in range(N):
            o = obs[b, i]
            for k in range(m):
                o[k] = min(max(yb[i * m + k, j], -clip), clip)
                e = 0.0
                for a in range(N):
                    h = H[i, a]
                    if h != 0.0:
                        e += h * yb[a * m + k, j]
                o[m + k] = min(max(e, -clip), clip)
            tau = e_off + power[i] * t + upd_cost * upd[b, i]
            o[2 * m] = math.exp(-alpha * tau)
            o[2 * m + 1] = min(max(t - last_t[b, i], -clip), clip)
            ratio = W / last_W[b, i] if last_W[b, i] != 0.0 else (math.nan if W == 0.0 else math.inf)
            if math.isnan(ratio):
                ratio = 1.0
            elif math.isinf(ratio):
                ratio = clip
            o[2 * m + 2] = min(max(ratio, -clip), clip)
            o[2 * m + 3] = 1.0 if pending[b, i] else 0.0


@njit(cache=True, nogil=True)
def _run_serial(phase, S, kstep, upd, alive, dstep, hist, inst, last_t, last_W, psi, pending, tot_upd,
                tot_msg, sqint, action, mask, nbuf, npos, out_f, out_i, out_b, obs, W_out, fc, ic, fb, foff,
                ib, ioff, chunk):
    B = S.shape[0]
    for ci in range((B + chunk - 1) // chunk):
        b0 = ci * chunk
        _chunk(b0, min(B, b0 + chunk) - b0, phase, S, kstep, upd, alive, dstep, hist, inst, last_t, last_W,
               psi, pending, tot_upd, tot_msg, sqint, action, mask, nbuf, npos, out_f, out_i, out_b, obs,
               W_out, fc, ic, fb, foff, ib, ioff)


@njit(cache=True, nogil=True, parallel=True)
def _run_parallel(phase, S, kstep, upd, alive, dstep, hist, inst, last_t, last_W, psi, pending, tot_upd,
                  tot_msg, sqint, action, mask, nbuf, npos, out_f, out_i, out_b, obs, W_out, fc, ic, fb, foff,
                  ib, ioff, chunk):
    B = S.shape[0]
    for ci in prange((B + chunk - 1) // chunk):
        b0 = ci * chunk
        _chunk(b0, min(B, b0 + chunk) - b0, phase, S, kstep, upd, alive, dstep, hist, inst, last_t, last_W,
               psi, pending, tot_upd, tot_msg, sqint, action, mask, nbuf, npos, out_f, out_i, out_b, obs,
               W_out, fc, ic, fb, foff, ib, ioff)


def _pack(arrays: list[np.ndarray], dtype: type) -> tuple[np.ndarray, np.ndarray]:
    """One contiguous blob and the offsets of each (flattened) array in it."""
    flat = [np.ascontiguousarray(a, dtype=dtype).ravel() for a in arrays]
    off = np.concatenate([[0], np.cumsum([f.size for f in flat])]).astype(np.int64)
    blob = np.concatenate(flat) if flat else np.zeros(0, dtype)
    return (blob if blob.size else np.zeros(1, dtype)), off


class EnvKernel:
    """The compiled step of one :class:`~petic_env.envs.core.PeticCore` (its constants, packed once).

    Parameters
    ----------
    core
        The core whose :class:`~petic_env.simulate.ClosedLoop`, episode state and
        noise streams the kernel updates in place.
    """

    def __init__(self, core: PeticCore) -> None:
        cfg, sc, c = core.config, core.scenario, core.controller
        plan = KernelPlan.build(sc, c, model=cfg.model)
        ell, ptr, cols, (ca, cg, ch) = _step_pattern(plan, np.float64)
        si, so, sa, sf = plan.sin_terms
        ti, to, ta, tf = plan.tanh_terms
        n_terms = len(si) + len(ti)
        D = plan.D
        fidx = np.full(D, n_terms, dtype=np.int64)
        fidx[so] = np.arange(len(si))
        fidx[to] = len(si) + np.arange(len(ti))
        E_ptr, E_idx, E_val = _csr(plan.E, np.float64)
        Y_ptr, Y_idx, Y_val = _csr(plan.Y, np.float64)
        M_ptr, M_idx, M_val = _csr(plan.M, np.float64)
        ny = plan.Y.shape[0]
        f = dict(ca=ca, cg=cg, ch=ch, sin_amp=sa, sin_freq=sf, tanh_amp=ta, tanh_freq=tf, E_val=E_val, cz=plan.c,
                 Y_val=Y_val, yc=plan.yc, M_val=M_val, mc=plan.mc, gains=plan.gains, power=plan.power,
                 P_diag=plan.P_diag if plan.P_diag is not None else np.ones(ny), P_full=core.P,
                 P_ii=core.P_ii, H=core._H)
        i = dict(ptr=ptr, cols=cols, sin_in=si, tanh_in=ti, fidx=fidx, noise_index=plan.noise_index,
                 E_ptr=E_ptr, E_idx=E_idx, Y_ptr=Y_ptr, Y_idx=Y_idx, M_ptr=M_ptr, M_idx=M_idx,
                 agent_of=plan.agent_of, neighbours=core.neighbours, in_degree=core.in_degree)
        self.fb, self.foff = _pack([f[k] for k in _F_ARRAYS], np.float64)
        self.ib, self.ioff = _pack([i[k] for k in _I_ARRAYS], np.int64)
        r = core.n_steps - core.n_instants * core.q
        self.fc = np.array([sc.dt, math.sqrt(sc.dt), cfg.divergence_bound, plan.alpha, plan.offset,
                            plan.update_cost, plan.gamma, plan.psi1, plan.psi2, plan.lag_frac,
                            cfg.tracking_weight, cfg.communication_weight, cfg.effort_weight, _obs_clip()])
        mode = {"trigger": 0, "threshold": 1, "gain": 2}[cfg.action_mode]
        self.ic = np.array([int(ell), int(cfg.scheme == "milstein"), plan.model.n0, int(plan.reset_form),
                            int(plan.P_diag is not None), plan.lag_int, mode,
                            int(cfg.coordination == "synchronous"), int(cfg.team_reward), core.n_instants,
                            core.q, r, core.m, core.N, D, plan.E.shape[0], ny, plan.model.n_noise,
                            len(si), len(ti), plan.hist_len], dtype=np.int64)
        B = core.B
        self._run = _run_parallel if B >= PARALLEL_MIN_ENVS else _run_serial
        self._chunk = CHUNK if B >= PARALLEL_MIN_ENVS else max(1, min(B, CHUNK))
        self._no_hist = np.zeros((1, 1, 1))
        self._mask_all = np.ones(B, dtype=bool)
        self._zero_action = np.zeros((B, core.N))

    def __call__(self, core: PeticCore, phase: int, action: np.ndarray | None, mask: np.ndarray | None,
                 obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Run ``phase`` (0: post-reset integration of ``mask``; 1: a step with the ``(B, N)`` float ``action``).

        Returns ``out_f`` ``(B, 3, N)`` (reward, effort, tracking), ``out_i`` ``(B, 3, N)`` (fired,
        sent, received), ``out_b`` ``(B, 2)`` (truncated, diverged) and ``W`` ``(B,)``; ``obs``
        ``(B, N, obs_dim)`` float32 is filled in place.
        """
        loop, noise, B, N = core.loop, core.noise, core.B, core.N
        noise.ensure(core.q)
        out_f = np.empty((B, 3, N))
        out_i = np.empty((B, 3, N), dtype=np.int64)
        out_b = np.zeros((B, 2), dtype=np.bool_)
        W = np.empty(B)
        self._run(phase, loop.S, loop.k, loop.updates, loop.alive, loop.diverged_step,
                  loop._hist if loop._hist_len else self._no_hist, core.instant, core.last_update_t,
                  core.last_W, core.psi, core.pending, core.total_updates, core.total_messages,
                  core.square_integral, self._zero_action if action is None else action,
                  self._mask_all if mask is None else mask, noise.buf, noise.pos, out_f, out_i, out_b, obs, W,
                  self.fc, self.ic, self.fb, self.foff, self.ib, self.ioff, self._chunk)
        return out_f, out_i, out_b, W


def _obs_clip() -> float:
    from petic_env.envs.core import OBS_CLIP

    return OBS_CLIP
