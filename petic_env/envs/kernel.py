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

The PETM test (007)/(07) is :math:`W(y(t)) > \\psi W(y(t_s^i))` with
:math:`W = e^{\\gamma t} y^T P y`. Three drivers, by batch size:

* up to ``SCALAR_MAX_ENVS`` envs: :func:`_env1`, one env at a time with
  scalar loops;
* more: :func:`_chunk` over chunks of ``CHUNK`` envs, reusing the structured
  helpers of :mod:`petic_env.kernels` (drift, diffusion and the impulse map
  as sparse rows, the branch-free sine) on rows of envs, so the loops over
  envs vectorise;
* from ``PARALLEL_MIN_ENVS`` envs: the same chunks in parallel threads
  (numba ``prange``).

The kernel holds the state as ``(D, B)`` and ``ClosedLoop.S`` is its
``(B, D)`` view.

On full chunks of at least ``FUSED_MIN_CHUNK`` envs the sub-steps, the products of
the virtual state and the quadratic forms (:math:`y = Y S` (04), :math:`y^T P y`
of (07), the agents' tracking costs), the impulse, the y/e observations, the
infos and the rewards run as lane loops generated for the scenario
(:mod:`petic_env.envs.fused`, called through their addresses in ``ic``), with
bitwise the same results as the code they replace (kept for partial chunks,
small batches and ``use_fused=False``).

Results equal the numpy path to floating-point tolerance (summation order
and the polynomial sine differ in the last bits; ``tests/test_envs_kernel.py``).

With ``EnvConfig(precision="float32")`` the array constants of the vector
loops (``fb``) are float32, so numba compiles the same functions with float32
work arrays: each step runs in single precision from the float64 state, with
subnormals flushed to zero (:mod:`petic_env.fpenv`); the scalars and
per-agent constants (``fc``: time step, thresholds, bounds, gains, energy
rates) stay float64 (accuracy contract and tests in ``docs/environments.md``).
"""

from __future__ import annotations

import math
import sys
import warnings
from typing import TYPE_CHECKING

import numpy as np

from petic_env.envs import fused
from petic_env.envs.core import OBS_CLIP, OBS_TINY
from petic_env.envs.fused import call_lanes
from petic_env.fpenv import HAVE_FTZ, flush_begin, flush_end, read_csr, write_csr
from petic_env.kernels import (
    _SIN_MAX,
    HAVE_NUMBA,
    KernelPlan,
    _csr,
    _nonlinear,
    _sde_csr,
    _sde_ell2,
    _sin_poly,
    _spmv,
    _step_pattern,
    njit,
    prange,
)

if TYPE_CHECKING:  # pragma: no cover
    from petic_env.envs.core import PeticCore

__all__ = ["HAVE_NUMBA", "BufferPool", "EnvKernel", "refill_streams"]

# order of the packed constants (see EnvKernel.__init__)
# fb, in the working precision (float64, or float32 with precision="float32"): what the vector loops use;
# fc, always float64: the scalars, then the per-agent gains and energy rates (per-env scalar code), so
# time, thresholds, bounds and gains stay exact whatever the precision
_F_ARRAYS = ("ca", "cg", "ch", "sin_amp", "sin_freq", "tanh_amp", "tanh_freq", "E_val", "cz", "Y_val", "yc",
             "M_val", "mc", "dtw", "H", "qv", "cv")
N_SCALARS = 17  # fc[:17]; fc[17:17 + N] gains, fc[17 + N:17 + 2N] energy rates
_I_ARRAYS = ("ptr", "cols", "sin_in", "tanh_in", "fidx", "noise_index", "E_ptr", "E_idx", "Y_ptr", "Y_idx",
             "M_ptr", "M_idx", "agent_of", "neighbours", "in_degree", "qk", "ql", "ck", "cl", "cptr")
PARALLEL_MIN_ENVS = 256  # below this a single thread is faster than starting the pool
SCALAR_MAX_ENVS = 2       # up to this many envs, one at a time with scalar loops (measured: 1-2 faster, 4 slower)
IC_SIZE = 32             # entries of the packed integer constants ``ic`` (22: lane loops on, 23: their chunk, 24-31)
CHUNK = 128              # envs per chunk (64-512 measured on the UAV-UGV scenario: 128-256 best)
FUSED_MIN_CHUNK = 16     # chunk widths from which the generated lane loops are used (one compile per width)
FUSED_MAX_ROWS = 64      # lane loops only while D and N m are at most this (each env's values fit the registers
                         # and L1; larger scenarios use the row code, and the generated source stays small)


@njit(cache=True, nogil=True, inline="always")
def _obs_entry(x, clip):
    """One float32 observation entry: ``x`` clipped to ``[-clip, clip]``, and a magnitude below
    float32's smallest normal number (``OBS_TINY``) made a zero of the same sign, as
    :meth:`PeticCore.observations <petic_env.envs.core.PeticCore.observations>` does."""
    v = min(max(x, -clip), clip)
    return v if abs(v) >= OBS_TINY else 0.0 * v


@njit(cache=True, nogil=True)
def _quad_sym(out, yb, qk, ql, qv, p0, p1):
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
def _agent_cost(cost, yb, ck, cl, cv, cptr, N, dt, lanes, tmp):
    """``cost[i, j] += (y_i^T P_ii y_i) dt`` for the lanes with ``lanes[j]`` (entries of agent ``i``:
    ``cptr[i] .. cptr[i + 1]`` of the symmetric triplets)."""
    C = tmp.shape[0]
    for i in range(N):
        _quad_sym(tmp, yb, ck, cl, cv, cptr[i], cptr[i + 1])
        ci = cost[i]
        for j in range(C):
            if lanes[j]:
                ci[j] += tmp[j] * dt


@njit(cache=True, nogil=True)
def _invalid_action(action, mode, lo, hi):
    """Index ``b * N + i`` of the first action that is not 0/1 (``trigger``) or not in ``[lo, hi]``; -1 if none."""
    B, N = action.shape
    flat = action.reshape(B * N)  # C-contiguous (PeticCore.step_arrays)
    n_bad = 0  # a branch-free pass first (it vectorises); the index only when something is wrong
    if mode == 0:
        for k in range(B * N):
            a = flat[k]
            n_bad += np.int64((a != 0.0) & (a != 1.0))  # NaN counts
    else:
        for k in range(B * N):
            a = flat[k]
            n_bad += np.int64(not (lo <= a) or not (a <= hi))  # NaN counts
    if n_bad == 0:
        return -1
    for b in range(B):
        for i in range(N):
            a = action[b, i]
            ok = (a == 0.0 or a == 1.0) if mode == 0 else (lo <= a <= hi)
            if not ok:
                return b * N + i
    return -1


@njit(cache=True, nogil=True, inline="always")
def _constants(fc, ic, fb, foff, ib, ioff):
    """The scalars and arrays packed by :class:`EnvKernel` (``fc``/``ic`` and the blobs ``fb``/``ib`` with
    their offsets, in the order of ``_F_ARRAYS``/``_I_ARRAYS``), for :func:`_chunk` and :func:`_env1`."""
    N = ic[13]
    return (fc[0], fc[1], fc[2], fc[3], fc[4], fc[5], fc[6], fc[8], fc[9], fc[10], fc[11], fc[12], fc[13], fc[16],
            ic[0], ic[1] != 0, ic[2], ic[3], ic[5], ic[6], ic[7], ic[8], ic[9], ic[10], ic[11],
            ic[12], N, ic[14], ic[15], ic[16], ic[17], ic[18], ic[19], ic[20],
            fb[foff[0]:foff[1]], fb[foff[1]:foff[2]], fb[foff[2]:foff[3]], fb[foff[3]:foff[4]],
            fb[foff[4]:foff[5]], fb[foff[5]:foff[6]], fb[foff[6]:foff[7]], fb[foff[7]:foff[8]],
            fb[foff[8]:foff[9]], fb[foff[9]:foff[10]], fb[foff[10]:foff[11]], fb[foff[11]:foff[12]],
            fb[foff[12]:foff[13]], fc[N_SCALARS:N_SCALARS + N], fc[N_SCALARS + N:N_SCALARS + 2 * N],
            fb[foff[14]:foff[15]].reshape((N, N)),
            ib[ioff[0]:ioff[1]], ib[ioff[1]:ioff[2]], ib[ioff[2]:ioff[3]], ib[ioff[3]:ioff[4]],
            ib[ioff[4]:ioff[5]], ib[ioff[5]:ioff[6]], ib[ioff[6]:ioff[7]], ib[ioff[7]:ioff[8]],
            ib[ioff[8]:ioff[9]], ib[ioff[9]:ioff[10]], ib[ioff[10]:ioff[11]], ib[ioff[11]:ioff[12]],
            ib[ioff[12]:ioff[13]], ib[ioff[13]:ioff[14]].reshape((N, N)), ib[ioff[14]:ioff[15]],
            fb[foff[15]:foff[16]], fb[foff[16]:foff[17]], ib[ioff[15]:ioff[16]], ib[ioff[16]:ioff[17]],
            ib[ioff[17]:ioff[18]], ib[ioff[18]:ioff[19]], ib[ioff[19]:ioff[20]], fb[foff[13]:foff[14]])


@njit(cache=True, nogil=True)
def _chunk(b0, C, phase, S, kstep, upd, alive, dstep, hist, inst, last_t, last_W, psi, pending,  # noqa: C901
           tot_upd, tot_msg, sqint, action, mask, nbuf, npos, out_f, out_i, out_b, out_e, gs, W_out,
           W_prev, fc, ic, fb, foff, ib, ioff):
    """Advance envs ``b0 .. b0 + C`` (``phase`` 0: integrate the ``mask`` envs ``q`` sub-steps after a
    reset; 1: one env step). Every array is indexed by env first, as in :class:`ClosedLoop`."""
    # ---------------------------------------------------------------- constants
    (dt, sqrt_dt, bound, alpha, e_off, upd_cost, gamma, psi2, lag_frac, wy, wc, wu, clip, T_end, ell, milstein,
     n0, reset_form, lag_int, mode, sync, team, n_inst, q, r, m, N, D, nz, ny, n_noise, n_sin, n_tanh, L, ca_f,
     cg_f, ch_f, sin_amp, sin_freq, tanh_amp, tanh_freq, E_val, cz, Y_val, yc, M_val, mc, gains, power, H, ptr,
     cols_f, sin_in, tanh_in, fidx, noise_index, E_ptr, E_idx, Y_ptr, Y_idx, M_ptr, M_idx, agent_of, nbr, in_deg,
     qv, cv, qk, ql, ck, cl, cptr, dtw) = _constants(fc, ic, fb, foff, ib, ioff)
    dt_w, sqrt_dt_w = dtw[0], dtw[1]  # dt and sqrt(dt) in the working precision (the vector loops)
    fz = ic[22] != 0 and C == ic[23]  # generated lane loops (petic_env.envs.fused) for this chunk width
    f_post, f_yw, f_qw, f_imp, f_ye, f_inf, f_rew, f_sub = ic[24], ic[25], ic[26], ic[27], ic[28], ic[29], \
        ic[30], ic[31]
    if ell:
        cols = cols_f.reshape((D, 2))
        ca, cg, ch = ca_f.reshape((D, 2)), cg_f.reshape((D, 2)), ch_f.reshape((D, 2))
    else:
        cols = cols_f.reshape((1, cols_f.shape[0]))
        ca, cg, ch = ca_f.reshape((1, ca_f.shape[0])), cg_f.reshape((1, cg_f.shape[0])), \
            ch_f.reshape((1, ch_f.shape[0]))
    # ---------------------------------------------------------------- chunk buffers (rows of C lanes)
    nf = n_sin + n_tanh + 1
    nyz = max(ny, nz)
    # one allocation, rows carved below; in the arithmetic's precision (fb's dtype: float64 or float32)
    work = np.empty((3 * D + nf + n_noise + 6 + nyz + 2 * nz + 4 * N, C), fb.dtype)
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
    flags = np.zeros((N + 3, C), dtype=np.bool_)
    fire = flags[:N]
    last, lanes, moving = flags[N], flags[N + 1], flags[N + 2]
    used = np.zeros(C, dtype=np.int64)
    ew = np.empty(N)
    pp = np.empty(8, dtype=np.int64)  # addresses for the generated lane loops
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
        if fz:
            call_lanes(f_yw, Sl.ctypes.data, yb.ctypes.data, sq.ctypes.data, 0, 0)
        else:
            _spmv(yb, Y_ptr, Y_idx, Y_val, yc, Sl)
            _quad_sym(sq, yb, qk, ql, qv, 0, qk.shape[0])
        yb_ok = True
        for j in range(C):
            if mask[b0 + j]:
                for i in range(N):
                    last_W[b0 + j, i] = sq[j]  # e^{gamma 0} = 1
    # ---------------------------------------------------------------- decision and impulse (00)/(000)
    if phase == 1:
        anyf = False
        for j in range(C):
            b = b0 + j
            W = W_prev[b]  # W(y(t)) of this state, from the observation of the previous call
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
                eff[i, j] = 0.0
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
            k_prev = -1
            for j in range(C):
                b = b0 + j
                same = upd_cost == 0.0 and kstep[b] == k_prev  # lock-step envs share e^{-alpha tau_i(t)}
                k_prev = kstep[b]
                for i in range(N):
                    if not same:
                        ew[i] = math.exp(-alpha * (e_off + power[i] * (kstep[b] * dt) + upd_cost * upd[b, i]))
                    g = action[b, i] if mode == 2 else gains[i]
                    scale[i, j] = g * ew[i]
            if fz:  # the jumps, the reset form's -z and |dz_i|^2 in one lane loop
                call_lanes(f_imp, Sl.ctypes.data, Sd.ctypes.data, scale.ctypes.data, flags.ctypes.data,
                           eff.ctypes.data)
            else:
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
                            eff[ag, j] += v * v
            for j in range(C):
                b = b0 + j
                for i in range(N):
                    upd[b, i] += fire[i, j]
            if L:
                for j in range(C):
                    slot = kstep[b0 + j] % L
                    for d in range(D):
                        hist[slot, b0 + j, d] = Sl[d, j]
            if fz:
                call_lanes(f_yw, Sl.ctypes.data, yb.ctypes.data, sq.ctypes.data, 0, 0)
            else:
                _spmv(yb, Y_ptr, Y_idx, Y_val, yc, Sl)
                _quad_sym(sq, yb, qk, ql, qv, 0, qk.shape[0])
            yb_ok = True
            k_prev = -1
            eg = 1.0
            for j in range(C):
                b = b0 + j
                if kstep[b] != k_prev:
                    k_prev = kstep[b]
                    eg = math.exp(gamma * (kstep[b] * dt))
                Wp = eg * sq[j]
                for i in range(N):
                    if fire[i, j]:
                        last_W[b, i] = Wp
                        psi[b, i] = action[b, i] if mode == 1 else psi2
                        last_t[b, i] = kstep[b] * dt
                        pending[b, i] = False
        if fz:  # the infos of every lane in one loop (the lanes' rows of the outputs from b0 on)
            pp[0], pp[1], pp[2] = flags.ctypes.data, eff.ctypes.data, out_f[b0:].ctypes.data
            pp[3], pp[4], pp[5] = out_i[b0:].ctypes.data, out_b[b0:].ctypes.data, tot_upd[b0:].ctypes.data
            pp[6] = tot_msg[b0:].ctypes.data
            call_lanes(f_inf, pp.ctypes.data, 0, 0, 0, 0)
        for j in range(C):
            b = b0 + j
            for i in range(N if not fz else 0):
                out_f[b, 1, i] = eff[i, j]
                rec = in_deg[i] if fire[i, j] else 0
                sent = 0
                for a in range(N):
                    if fire[a, j]:
                        sent += nbr[a, i]
                out_i[b, 0, i] = fire[i, j]
                out_i[b, 1, i] = sent
                out_i[b, 2, i] = rec
                out_i[b, 3, i] = sent + rec
                tot_upd[b, i] += fire[i, j]
                tot_msg[b, i] += sent + rec
                out_i[b, 4, i] = tot_upd[b, i]
                out_i[b, 5, i] = tot_msg[b, i]
                out_b[b, 2 + i] = fire[i, j]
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
    n_sub = q
    for s in range(n_sub):
        uniform = chunk_alive and (s < r or n_last == 0)
        any_lane = uniform
        if uniform:
            for j in range(C):
                lanes[j] = True
                moving[j] = True
            for w in range(n_noise):
                for j in range(C):
                    wb[w, j] = nbuf[b0 + j, npos[b0 + j] + used[j], w] * sqrt_dt_w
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
                    wb[w, j] = nbuf[b, npos[b] + used[j], w] * sqrt_dt_w if moving[j] else 0.0
                used[j] += moving[j]
        if not any_lane:
            continue
        redo = True
        if fz:  # the sine terms and the step in one lane loop; redone below if a sine argument is beyond 1e5
            call_lanes(f_sub, Sl.ctypes.data, Nl.ctypes.data, wb.ctypes.data, acc.ctypes.data, pp[7:].ctypes.data)
            redo = pp[7] != 0
        if redo:
            _nonlinear(Sl, F[:n_sin], sin_in, sin_amp, sin_freq, True)
            _nonlinear(Sl, F[n_sin:n_sin + n_tanh], tanh_in, tanh_amp, tanh_freq, False)
            if ell:
                _sde_ell2(Sl, Nl, cols, ca, cg, ch, fidx, F, noise_index, wb, dt_w, milstein, acc)
            else:
                _sde_csr(Sl, Nl, ptr, cols[0], ca[0], cg[0], ch[0], fidx, F, noise_index, wb, dt_w, milstein,
                         acc, r1, r2, r3)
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
                        bad |= not (abs(Nl[d, j]) <= bound)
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
        if fz and uniform and phase == 1:  # every lane moves: y, the agents' costs and |y|^2 in one loop
            call_lanes(f_post, Sl.ctypes.data, yb.ctypes.data, (cost1 if s < r else cost2).ctypes.data,
                       tmp.ctypes.data, 0)
        else:
            _spmv(yb, Y_ptr, Y_idx, Y_val, yc, Sl)
            if phase == 1:
                _agent_cost(cost1 if s < r else cost2, yb, ck, cl, cv, cptr, N, dt_w, lanes, tmp)
            # int |y|^2 dt of the episode, also over the first period after a reset
            for j in range(C):
                tmp[j] = 0.0
            for k in range(ny):
                yk = yb[k]
                for j in range(C):
                    tmp[j] += yk[j] * yk[j]
        if uniform and chunk_alive:
            for j in range(C):
                sqint[b0 + j] += tmp[j] * dt
        else:
            for j in range(C):
                if lanes[j] and alive[b0 + j]:
                    sqint[b0 + j] += tmp[j] * dt
    for j in range(C):
        npos[b0 + j] += used[j]
    for d in range(D):  # row by row (column by column an env's stores were B entries apart: measured ~1.1x slower)
        for j in range(C):
            S[d, b0 + j] = Sl[d, j]
    # ---------------------------------------------------------------- reward
    if phase == 1:
        if fz:  # rewards and the env's reward of every lane in one loop
            pp[0], pp[1], pp[2] = cost1.ctypes.data, cost2.ctypes.data, out_f[b0:].ctypes.data
            pp[3], pp[4], pp[5] = out_i[b0:].ctypes.data, out_e[b0:].ctypes.data, fc[10:13].ctypes.data  # w_y, w_c, w_u
            call_lanes(f_rew, pp.ctypes.data, 0, 0, 0, 0)
        for j in range(C):
            b = b0 + j
            if fz:
                out_e[b, 1] = kstep[b] * dt
                out_b[b, 1] = not alive[b]
                out_b[b, 0] = last[j] or not alive[b]
                continue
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
            out_e[b, 0] = tot
            out_e[b, 1] = kstep[b] * dt
            out_b[b, 1] = not alive[b]
            out_b[b, 0] = last[j] or not alive[b]
    # ---------------------------------------------------------------- observation (and state, t / T)
    od = 2 * m + 4
    if fz:
        if yb_ok:  # Y S of this state is left over from the last sub-step or the impulse
            call_lanes(f_qw, yb.ctypes.data, sq.ctypes.data, 0, 0, 0)
        else:
            call_lanes(f_yw, Sl.ctypes.data, yb.ctypes.data, sq.ctypes.data, 0, 0)
    else:
        if not yb_ok:
            _spmv(yb, Y_ptr, Y_idx, Y_val, yc, Sl)
        _quad_sym(sq, yb, qk, ql, qv, 0, qk.shape[0])
    k_prev = -1
    eg = 1.0
    for j in range(C):
        b = b0 + j
        t = kstep[b] * dt
        same = kstep[b] == k_prev  # lock-step envs share e^{gamma t} (and e^{-alpha tau_i} without update costs)
        k_prev = kstep[b]
        if not same:
            eg = math.exp(gamma * t)
        W = eg * sq[j]
        W_out[b] = W
        gs[b, N * od] = t / T_end
        for i in range(N):
            base = i * od
            tau = e_off + power[i] * t + upd_cost * upd[b, i]
            if not (same and upd_cost == 0.0):
                ew[i] = math.exp(-alpha * tau)
            wgt = ew[i]
            if phase == 1:
                out_f[b, 3, i] = tau
                out_f[b, 4, i] = wgt
            gs[b, base + 2 * m] = _obs_entry(wgt, clip)
            gs[b, base + 2 * m + 1] = _obs_entry(t - last_t[b, i], clip)
            ratio = W / last_W[b, i] if last_W[b, i] != 0.0 else (math.nan if W == 0.0 else math.inf)
            if math.isnan(ratio):
                ratio = 1.0
            elif math.isinf(ratio):
                ratio = clip
            gs[b, base + 2 * m + 2] = _obs_entry(ratio, clip)
            gs[b, base + 2 * m + 3] = 1.0 if pending[b, i] else 0.0
    if fz:  # y_i and the consensus errors e_i = sum_a H_ia y_a written lane by lane
        call_lanes(f_ye, yb.ctypes.data, gs[b0:].ctypes.data, 0, 0, 0)
    for i in range(N if not fz else 0):
        for k in range(m):
            yk = yb[i * m + k]
            for j in range(C):
                tmp[j] = 0.0
            for a in range(N):
                h = H[i, a]
                if h != 0.0:
                    ya = yb[a * m + k]
                    for j in range(C):
                        tmp[j] += h * ya[j]
            cy = i * od + k
            ce = cy + m
            for j in range(C):
                gs[b0 + j, cy] = _obs_entry(yk[j], clip)
                gs[b0 + j, ce] = _obs_entry(tmp[j], clip)


# ---------------------------------------------------------------------- one env, scalar loops
# For a handful of envs the (D, C) loops above spend their time in loop set-up (C = 1);
# _env1 does the same step on one env with plain scalar loops (same operations, same order
# of the per-env sums as _chunk).

@njit(cache=True, nogil=True, inline="always")
def _spmv1(out, ptr, cols, vals, shift, x):
    for k in range(ptr.shape[0] - 1):
        o = -shift[k]
        for p in range(ptr[k], ptr[k + 1]):
            o += vals[p] * x[cols[p]]
        out[k] = o


@njit(cache=True, nogil=True, inline="always")
def _quad1(y, qk, ql, qv, p0, p1):
    """:func:`_quad_sym` for one env."""
    out = 0.0
    for p in range(p0, p1):
        out += qv[p] * y[qk[p]] * y[ql[p]]
    return out


@njit(cache=True, nogil=True)
def _env1(b, phase, S, kstep, upd, alive, dstep, hist, inst, last_t, last_W, psi, pending,  # noqa: C901
          tot_upd, tot_msg, sqint, action, mask, nbuf, npos, out_f, out_i, out_b, out_e, gs, W_out,
          W_prev, fc, ic, fb, foff, ib, ioff, scratch):
    """:func:`_chunk` for the single env ``b`` with scalar loops; ``scratch`` is a work array in the working precision (``fb``'s dtype)."""
    (dt, sqrt_dt, bound, alpha, e_off, upd_cost, gamma, psi2, lag_frac, wy, wc, wu, clip, T_end, ell, milstein,
     n0, reset_form, lag_int, mode, sync, team, n_inst, q, r, m, N, D, nz, ny, n_noise, n_sin, n_tanh, L, ca, cg,
     ch, sin_amp, sin_freq, tanh_amp, tanh_freq, E_val, cz, Y_val, yc, M_val, mc, gains, power, H, ptr, cols,
     sin_in, tanh_in, fidx, noise_index, E_ptr, E_idx, Y_ptr, Y_idx, M_ptr, M_idx, agent_of, nbr, in_deg, qv, cv,
     qk, ql, ck, cl, cptr, dtw) = _constants(fc, ic, fb, foff, ib, ioff)
    dt_w, sqrt_dt_w = dtw[0], dtw[1]
    # work rows, carved out of one scratch array
    o = 0
    Sl = scratch[o:o + D]
    o += D
    Nl = scratch[o:o + D]
    o += D
    Sd = scratch[o:o + D]
    o += D
    F = scratch[o:o + n_sin + n_tanh + 1]
    o += n_sin + n_tanh + 1
    wb = scratch[o:o + n_noise]
    o += n_noise
    yb = scratch[o:o + ny]
    o += ny
    zb = scratch[o:o + nz]
    o += nz
    jump = scratch[o:o + nz]
    o += nz
    scale = scratch[o:o + N]
    o += N
    cost1 = scratch[o:o + N]
    o += N
    cost2 = scratch[o:o + N]
    o += N
    fire = scratch[o:o + N]   # 0.0 / 1.0
    F[n_sin + n_tanh] = 0.0
    for i in range(N):
        cost1[i] = 0.0
        cost2[i] = 0.0
        fire[i] = 0.0
    for d in range(D):
        Sl[d] = S[d, b]
    last = False
    if phase == 0 and mask[b]:
        _spmv1(yb, Y_ptr, Y_idx, Y_val, yc, Sl)
        W0 = _quad1(yb, qk, ql, qv, 0, qk.shape[0])
        for i in range(N):
            last_W[b, i] = W0
    # ---------------------------------------------------------------- decision and impulse (00)/(000)
    if phase == 1:
        tm = kstep[b] * dt
        W = W_prev[b]  # W(y(t)) of this state, from the observation of the previous call
        fj = False
        for i in range(N):
            f = (action[b, i] != 0.0) if mode == 0 else (W > psi[b, i] * last_W[b, i])
            fire[i] = 1.0 if f else 0.0
            fj |= f
        anyf = False
        for i in range(N):
            if sync and fj:
                fire[i] = 1.0
            if not alive[b]:
                fire[i] = 0.0
            anyf |= fire[i] != 0.0
            out_f[b, 1, i] = 0.0
        if anyf:
            if L:
                k0 = max(kstep[b] - lag_int, 0)
                sl0 = k0 % L
                sl1 = max(k0 - 1, 0) % L
                for d in range(D):
                    v = hist[sl0, b, d]
                    if lag_frac:
                        v = (1.0 - lag_frac) * v + lag_frac * hist[sl1, b, d]
                    Sd[d] = v
            else:
                for d in range(D):
                    Sd[d] = Sl[d]
            for i in range(N):
                tau = e_off + power[i] * tm + upd_cost * upd[b, i]
                g = action[b, i] if mode == 2 else gains[i]
                scale[i] = g * math.exp(-alpha * tau)
            _spmv1(jump, M_ptr, M_idx, M_val, mc, Sd)
            if reset_form:
                _spmv1(zb, E_ptr, E_idx, E_val, cz, Sl)
            for jz in range(nz):
                ag = agent_of[jz]
                v = jump[jz] * scale[ag]
                if reset_form:
                    v -= zb[jz]
                if fire[ag] != 0.0:
                    Sl[n0 + jz] += v
                    out_f[b, 1, ag] += v * v
            for i in range(N):
                upd[b, i] += fire[i] != 0.0
            if L:
                slot = kstep[b] % L
                for d in range(D):
                    hist[slot, b, d] = Sl[d]
            _spmv1(yb, Y_ptr, Y_idx, Y_val, yc, Sl)
            Wp = math.exp(gamma * tm) * _quad1(yb, qk, ql, qv, 0, qk.shape[0])
            for i in range(N):
                if fire[i] != 0.0:
                    last_W[b, i] = Wp
                    psi[b, i] = action[b, i] if mode == 1 else psi2
                    last_t[b, i] = tm
                    pending[b, i] = False
        for i in range(N):
            fi = fire[i] != 0.0
            rec = in_deg[i] if fi else 0
            sent = 0
            for a in range(N):
                if fire[a] != 0.0:
                    sent += nbr[a, i]
            out_i[b, 0, i] = fi
            out_i[b, 1, i] = sent
            out_i[b, 2, i] = rec
            out_i[b, 3, i] = sent + rec
            tot_upd[b, i] += fi
            tot_msg[b, i] += sent + rec
            out_i[b, 4, i] = tot_upd[b, i]
            out_i[b, 5, i] = tot_msg[b, i]
            out_b[b, 2 + i] = fi
        inst[b] += 1
        last = inst[b] >= n_inst
    # ---------------------------------------------------------------- sub-steps of (03)/(05)
    used = 0
    for s in range(q):
        act = mask[b] if phase == 0 else (s < r or not last)
        if not act:
            continue
        moving = alive[b]
        for w in range(n_noise):
            wb[w] = nbuf[b, npos[b] + used, w] * sqrt_dt_w if moving else 0.0
        used += moving
        for t in range(n_sin):
            v = sin_freq[t] * Sl[sin_in[t]]
            F[t] = sin_amp[t] * (_sin_poly(v) if abs(v) <= _SIN_MAX else math.sin(v))
        for t in range(n_tanh):
            F[n_sin + t] = tanh_amp[t] * math.tanh(tanh_freq[t] * Sl[tanh_in[t]])
        acc = 0.0
        if ell:
            for d in range(D):
                c0, c1 = cols[2 * d], cols[2 * d + 1]
                x0, x1 = Sl[c0], Sl[c1]
                ww = wb[noise_index[d]]
                v = (Sl[d] + ((ca[2 * d] * x0 + ca[2 * d + 1] * x1) + F[fidx[d]]) * dt_w
                     + (cg[2 * d] * x0 + cg[2 * d + 1] * x1) * ww)
                if milstein:
                    v += 0.5 * (ch[2 * d] * x0 + ch[2 * d + 1] * x1) * (ww * ww - dt_w)
                Nl[d] = v
                acc += abs(v)
        else:
            for d in range(D):
                a1, a2, a3 = 0.0, 0.0, 0.0
                for p in range(ptr[d], ptr[d + 1]):
                    x = Sl[cols[p]]
                    a1 += ca[p] * x
                    a2 += cg[p] * x
                    a3 += ch[p] * x
                ww = wb[noise_index[d]]
                v = Sl[d] + (a1 + F[fidx[d]]) * dt_w + a2 * ww
                if milstein:
                    v += 0.5 * a3 * (ww * ww - dt_w)
                Nl[d] = v
                acc += abs(v)
        if moving and not (acc <= bound):
            bad = False
            for d in range(D):
                bad |= not (abs(Nl[d]) <= bound)
            if bad:
                alive[b] = False
                dstep[b] = kstep[b] + 1
                moving = False
        if moving:
            kstep[b] += 1
            for d in range(D):
                Sl[d] = Nl[d]
            if L:
                slot = kstep[b] % L
                for d in range(D):
                    hist[slot, b, d] = Sl[d]
        _spmv1(yb, Y_ptr, Y_idx, Y_val, yc, Sl)
        if phase == 1:
            cost = cost1 if s < r else cost2
            for i in range(N):
                cost[i] += _quad1(yb, ck, cl, cv, cptr[i], cptr[i + 1]) * dt_w
        if alive[b]:
            a2 = 0.0
            for k in range(ny):
                a2 += yb[k] * yb[k]
            sqint[b] += a2 * dt
    npos[b] += used
    for d in range(D):
        S[d, b] = Sl[d]
    # ---------------------------------------------------------------- reward
    if phase == 1:
        tot = 0.0
        for i in range(N):
            tr = cost1[i] + cost2[i]
            out_f[b, 2, i] = tr
            rw = -(wy * tr + wc * (out_i[b, 1, i] + out_i[b, 2, i]) + wu * out_f[b, 1, i])
            out_f[b, 0, i] = rw
            tot += rw
        if team:
            for i in range(N):
                out_f[b, 0, i] = tot
        out_e[b, 0] = tot
        out_e[b, 1] = kstep[b] * dt
        out_b[b, 1] = not alive[b]
        out_b[b, 0] = last or not alive[b]
    # ---------------------------------------------------------------- observation (and state, t / T)
    od = 2 * m + 4
    _spmv1(yb, Y_ptr, Y_idx, Y_val, yc, Sl)
    t = kstep[b] * dt
    W = math.exp(gamma * t) * _quad1(yb, qk, ql, qv, 0, qk.shape[0])
    W_out[b] = W
    gs[b, N * od] = t / T_end
    for i in range(N):
        base = i * od
        for k in range(m):
            e = 0.0
            for a in range(N):
                h = H[i, a]
                if h != 0.0:
                    e += h * yb[a * m + k]
            gs[b, base + k] = _obs_entry(yb[i * m + k], clip)
            gs[b, base + m + k] = _obs_entry(e, clip)
        tau = e_off + power[i] * t + upd_cost * upd[b, i]
        wgt = math.exp(-alpha * tau)
        if phase == 1:
            out_f[b, 3, i] = tau
            out_f[b, 4, i] = wgt
        gs[b, base + 2 * m] = _obs_entry(wgt, clip)
        gs[b, base + 2 * m + 1] = _obs_entry(t - last_t[b, i], clip)
        ratio = W / last_W[b, i] if last_W[b, i] != 0.0 else (math.nan if W == 0.0 else math.inf)
        if math.isnan(ratio):
            ratio = 1.0
        elif math.isinf(ratio):
            ratio = clip
        gs[b, base + 2 * m + 2] = _obs_entry(ratio, clip)
        gs[b, base + 2 * m + 3] = 1.0 if pending[b, i] else 0.0


@njit(cache=True, nogil=True, inline="always")
def _checked_phase(phase, action, fc, ic):
    """``(bad, phase)`` for a driver: ``phase=2`` is a step (phase 1) whose actions the driver checks first,
    ``bad`` the first invalid one's index (the driver then returns it, changing nothing); else ``(-1, phase)``."""
    if phase == 2:
        return _invalid_action(action, ic[6], fc[14], fc[15]), 1
    return -1, phase


@njit(cache=True, nogil=True)
def _run_scalar(phase, S, kstep, upd, alive, dstep, hist, inst, last_t, last_W, psi, pending, tot_upd,
                tot_msg, sqint, action, mask, nbuf, npos, out_f, out_i, out_b, out_e, gs, W_out, W_prev, fc, ic, fb, foff,
                ib, ioff, chunk):
    """:func:`_env1` for every env in turn (few envs); ``chunk`` is unused. Returns -1, or for ``phase=2``
    (a step, ``phase=1``, after checking the actions) the first invalid action's index, changing nothing."""
    bad, phase = _checked_phase(phase, action, fc, ic)
    if bad >= 0:
        return bad
    D, N = ic[14], ic[13]
    scratch = np.empty(3 * D + ic[18] + ic[19] + 1 + ic[17] + ic[16] + 2 * ic[15] + 4 * N, fb.dtype)
    csr = flush_begin(ic[21] != 0)
    for b in range(S.shape[1]):  # S is (D, B)
        _env1(b, phase, S, kstep, upd, alive, dstep, hist, inst, last_t, last_W, psi, pending, tot_upd,
              tot_msg, sqint, action, mask, nbuf, npos, out_f, out_i, out_b, out_e, gs, W_out, W_prev, fc, ic, fb, foff,
              ib, ioff, scratch)
    flush_end(ic[21] != 0, csr)
    return -1


@njit(cache=True, nogil=True)
def _run_serial(phase, S, kstep, upd, alive, dstep, hist, inst, last_t, last_W, psi, pending, tot_upd,
                tot_msg, sqint, action, mask, nbuf, npos, out_f, out_i, out_b, out_e, gs, W_out, W_prev, fc, ic, fb, foff,
                ib, ioff, chunk):
    """Run :func:`_chunk` over chunks of ``chunk`` envs; returns -1 (``phase=2``: as :func:`_run_scalar`)."""
    bad, phase = _checked_phase(phase, action, fc, ic)
    if bad >= 0:
        return bad
    B = S.shape[1]  # S is (D, B)
    csr = flush_begin(ic[21] != 0)
    for ci in range((B + chunk - 1) // chunk):
        b0 = ci * chunk
        _chunk(b0, min(B, b0 + chunk) - b0, phase, S, kstep, upd, alive, dstep, hist, inst, last_t, last_W,
               psi, pending, tot_upd, tot_msg, sqint, action, mask, nbuf, npos, out_f, out_i, out_b, out_e, gs,
               W_out, W_prev, fc, ic, fb, foff, ib, ioff)
    flush_end(ic[21] != 0, csr)
    return -1


@njit(cache=True, nogil=True, parallel=True)
def _run_parallel(phase, S, kstep, upd, alive, dstep, hist, inst, last_t, last_W, psi, pending, tot_upd,
                  tot_msg, sqint, action, mask, nbuf, npos, out_f, out_i, out_b, out_e, gs, W_out, W_prev, fc, ic, fb, foff,
                  ib, ioff, chunk):
    """Run :func:`_chunk` over chunks of ``chunk`` envs in parallel; returns -1 (``phase=2``: as
    :func:`_run_scalar`, the check on the calling thread)."""
    bad, phase = _checked_phase(phase, action, fc, ic)
    if bad >= 0:
        return bad
    B = S.shape[1]  # S is (D, B)
    for ci in prange((B + chunk - 1) // chunk):
        b0 = ci * chunk
        csr = flush_begin(ic[21] != 0)  # per chunk: it runs on whichever thread the pool gives it
        _chunk(b0, min(B, b0 + chunk) - b0, phase, S, kstep, upd, alive, dstep, hist, inst, last_t, last_W,
               psi, pending, tot_upd, tot_msg, sqint, action, mask, nbuf, npos, out_f, out_i, out_b, out_e, gs,
               W_out, W_prev, fc, ic, fb, foff, ib, ioff)
        flush_end(ic[21] != 0, csr)
    return -1


@njit(cache=True, nogil=True, parallel=True)
def refill_streams(gens, buf, pos, fill, idx, need, block):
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


def _sym_triplets(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Upper-triangle nonzeros of the symmetric ``P``: rows, columns and values (doubled off the diagonal),
    so that :math:`y^T P y = \\sum_p v_p y_{k_p} y_{l_p}`."""
    P = np.asarray(P, dtype=np.float64)
    k, l = np.nonzero(np.triu(P) != 0.0)
    v = np.where(k == l, P[k, l], 2.0 * P[k, l])
    return k.astype(np.int64), l.astype(np.int64), v


def _pack(arrays: list[np.ndarray], dtype: type) -> tuple[np.ndarray, np.ndarray]:
    """One contiguous blob and the offsets of each (flattened) array in it."""
    flat = [np.ascontiguousarray(a, dtype=dtype).ravel() for a in arrays]
    off = np.concatenate([[0], np.cumsum([f.size for f in flat])]).astype(np.int64)
    blob = np.concatenate(flat) if flat else np.zeros(0, dtype)
    return (blob if blob.size else np.zeros(1, dtype)), off


class BufferPool:
    """Output arrays recycled once nothing outside the pool refers to them (CPython reference counts).

    Every step hands out fresh-looking arrays, but a large fresh allocation costs
    a page fault per 4 KiB on first touch (about 1 ms per step for 8192 envs);
    an array (or any view of it) still held by the caller is never reused.
    """

    def __init__(self, depth: int = 4) -> None:
        self.depth = depth
        self._free: dict[tuple, list[np.ndarray]] = {}

    def get(self, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        key = (shape, dtype)
        arrays = self._free.setdefault(key, [])
        for a in arrays:
            if sys.getrefcount(a) == 3:  # the list, the loop variable and this call: unused
                return a
        a = np.empty(shape, dtype=dtype)
        if len(arrays) < self.depth:
            arrays.append(a)
        return a


class EnvKernel:
    """The compiled step of one :class:`~petic_env.envs.core.PeticCore` (its constants, packed once).

    Parameters
    ----------
    core
        The core whose :class:`~petic_env.simulate.ClosedLoop`, episode state and
        noise streams the kernel updates in place.
    use_fused
        Use the lane loops generated for this scenario (:mod:`petic_env.envs.fused`) on full chunks
        of at least ``FUSED_MIN_CHUNK`` envs; the results are bitwise the same either way.
    """

    def __init__(self, core: PeticCore, use_fused: bool = True) -> None:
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
                 Y_val=Y_val, yc=plan.yc, M_val=M_val, mc=plan.mc, dtw=np.array([sc.dt, math.sqrt(sc.dt)]),
                 H=core._H)
        qk, ql, qv = _sym_triplets(core.P)
        f["qv"] = qv
        blocks = [_sym_triplets(core.P_ii[a]) for a in range(core.N)]
        m = core.m
        f["cv"] = np.concatenate([bl[2] for bl in blocks])
        ck = np.concatenate([bl[0] + a * m for a, bl in enumerate(blocks)])
        cl = np.concatenate([bl[1] + a * m for a, bl in enumerate(blocks)])
        cptr = np.concatenate([[0], np.cumsum([len(bl[2]) for bl in blocks])])
        i = dict(qk=qk, ql=ql, ck=ck, cl=cl, cptr=cptr, ptr=ptr, cols=cols, sin_in=si, tanh_in=ti, fidx=fidx, noise_index=plan.noise_index,
                 E_ptr=E_ptr, E_idx=E_idx, Y_ptr=Y_ptr, Y_idx=Y_idx, M_ptr=M_ptr, M_idx=M_idx,
                 agent_of=plan.agent_of, neighbours=core.neighbours, in_degree=core.in_degree)
        # float32 precision: the constants in float32, so numba compiles the step in single precision
        dtype = np.float32 if cfg.precision == "float32" else np.float64
        self.fb, self.foff = _pack([f[k] for k in _F_ARRAYS], dtype)
        self.ib, self.ioff = _pack([i[k] for k in _I_ARRAYS], np.int64)
        r = core.n_steps - core.n_instants * core.q
        bounds = {"trigger": (0.0, 1.0), "threshold": cfg.psi_bounds, "gain": cfg.gain_bounds}[cfg.action_mode]
        self.fc = np.array([sc.dt, math.sqrt(sc.dt), cfg.divergence_bound, plan.alpha, plan.offset,
                            plan.update_cost, plan.gamma, plan.psi1, plan.psi2, plan.lag_frac,
                            cfg.tracking_weight, cfg.communication_weight, cfg.effort_weight, OBS_CLIP,
                            *bounds, cfg.T, *plan.gains, *plan.power], dtype=np.float64)
        mode = {"trigger": 0, "threshold": 1, "gain": 2}[cfg.action_mode]
        self._mode = mode
        self.ic = np.array([int(ell), int(cfg.scheme == "milstein"), plan.model.n0, int(plan.reset_form),
                            int(plan.P_diag is not None), plan.lag_int, mode,
                            int(cfg.coordination == "synchronous"), int(cfg.team_reward), core.n_instants,
                            core.q, r, core.m, core.N, D, plan.E.shape[0], ny, plan.model.n_noise,
                            len(si), len(ti), plan.hist_len,
                            int(cfg.subnormals_flushed and HAVE_FTZ),  # flush subnormals
                            0, 0, 0, 0, 0, 0, 0, 0, 0, 0], dtype=np.int64)  # lane loops: on, chunk width, 8 addresses
        assert self.ic.shape[0] == IC_SIZE
        self._flush = bool(self.ic[21])
        B = core.B
        self._run = _run_parallel if B >= PARALLEL_MIN_ENVS else _run_serial if B > SCALAR_MAX_ENVS else _run_scalar
        self._chunk = CHUNK if B >= PARALLEL_MIN_ENVS else max(1, min(B, CHUNK))
        self.lanes: fused.FusedLanes | None = None
        self._lane_spec: fused.LaneSpec | None = None
        if (use_fused and self._run is not _run_scalar and self._chunk >= FUSED_MIN_CHUNK
                and D <= FUSED_MAX_ROWS and ny <= FUSED_MAX_ROWS):
            self._lane_spec = fused.LaneSpec.from_arrays(
                self._chunk, cfg.precision, D, core.N, Y_ptr=Y_ptr, Y_idx=Y_idx, Y_val=Y_val, yc=plan.yc,
                qk=qk, ql=ql, qv=qv, ck=ck, cl=cl, cv=f["cv"], cptr=cptr, dt=sc.dt, M_ptr=M_ptr, M_idx=M_idx,
                M_val=M_val, mc=plan.mc, E_ptr=E_ptr, E_idx=E_idx, E_val=E_val, cz=plan.c,
                agent_of=plan.agent_of, n0=plan.model.n0, reset_form=plan.reset_form, m=core.m, H=core._H,
                neighbours=core.neighbours, in_degree=core.in_degree, team=cfg.team_reward,
                state_dim=core.state_dim, clip=OBS_CLIP, ell=ell, step_ptr=ptr, step_cols=cols, ca=ca, cg=cg,
                ch=ch, fidx=fidx, noise_index=plan.noise_index, sin_in=si, sin_amp=sa, sin_freq=sf, n_tanh=len(ti),
                milstein=cfg.scheme == "milstein")
            self._attach_lanes()
        self._no_hist = np.zeros((1, 1, 1))
        self._scratch: tuple[np.ndarray, ...] | None = None
        self._mask_all = np.ones(B, dtype=bool)
        self._zero_action = np.zeros((B, core.N))
        self._zero_W = np.zeros(B)
        self._pool = BufferPool() if B >= PARALLEL_MIN_ENVS else None
        self.S_T: np.ndarray | None = None
        self.adopt(core)

    def _attach_lanes(self) -> None:
        """Compile (or load) the lane loops of ``_lane_spec`` and put their addresses in ``ic``; if that
        fails, warn and keep the row code (the same results)."""
        try:
            self.lanes = fused.build(self._lane_spec)
        except Exception as exc:  # noqa: BLE001 - any failure to generate or compile: the row code still works
            warnings.warn(f"petic_env: the generated lane loops could not be built ({type(exc).__name__}: {exc}); "
                          "the env step uses the row code (the same results, slower)", RuntimeWarning, stacklevel=3)
            self.lanes = None
        if self.lanes is not None:
            self.ic[22], self.ic[23] = 1, self._lane_spec.chunk
            self.ic[24:32] = self.lanes.addresses

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["lanes"] = None  # function addresses are the process's own: rebuilt on unpickling
        state["_scratch"] = None
        state["ic"] = self.ic.copy()
        state["ic"][22:32] = 0
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if self.ic.shape[0] < IC_SIZE:  # pickled before the lane loops: pad (lanes off)
            self.ic = np.concatenate([self.ic, np.zeros(IC_SIZE - self.ic.shape[0], np.int64)])
        self.lanes = None
        self._scratch = None
        self._lane_spec = getattr(self, "_lane_spec", None)
        if self._lane_spec is not None:
            self._attach_lanes()

    def adopt(self, core: PeticCore) -> None:
        """Hold the loop's state as ``(D, B)`` (rows of envs vectorise) and make ``loop.S`` its ``(B, D)`` view."""
        self.S_T = np.array(core.loop.S.T, order="C")  # (D, B), owning its memory (loop.S.base is S_T)
        core.loop.S = self.S_T.T

    def __call__(self, core: PeticCore, phase: int, action: np.ndarray | None,
                 mask: np.ndarray | None, scratch: bool = False) -> tuple[int, np.ndarray, np.ndarray, np.ndarray,
                                                                         np.ndarray, np.ndarray]:
        """Run ``phase`` (0: post-reset integration of ``mask``; 1: a step with the ``(B, N)`` float ``action``).

        Returns ``(bad, out_f, out_i, out_b, gs, W, out_e)``: ``bad`` is -1 or the flat index of the first
        invalid action (then nothing changed); ``out_f`` ``(B, 5, N)`` (reward, effort, tracking,
        energy :math:`\\tau_i`, weight :math:`e^{-\\alpha\\tau_i}`); ``out_i`` ``(B, 6, N)`` (fired, sent,
        received, sent + received, and the episode's updates and messages so far); ``out_b`` ``(B, 2 + N)``
        (truncated, diverged, then fired per agent); ``gs`` ``(B, N obs_dim + 1)`` float32
        observations and :math:`t/T` (the global state); ``W`` ``(B,)``; ``out_e`` ``(B, 2)`` (the env's
        reward, the sum over agents, and :math:`t` after the step). Phase 0 writes only ``gs`` and ``W``.
        With ``scratch``, ``out_f``, ``out_i``, ``out_b`` and ``out_e`` are this kernel's own arrays, overwritten
        by its next scratch call (for a caller that copies what it keeps); ``gs`` and ``W`` are fresh.
        """
        loop, noise, B, N = core.loop, core.noise, core.B, core.N
        # a step checks its actions before anything changes, the noise buffers included: in the compiled
        # driver when no top-up is due (one call), else here before the top-up
        in_driver = phase == 1 and noise.ready(core.q)
        if phase == 1 and not in_driver:
            bad = _invalid_action(action, self._mode, self.fc[14], self.fc[15])
            if bad >= 0:
                return bad, None, None, None, None, None, None
        # the top-up, or (in_driver) only the count of the step's draws: before the call, so that an
        # interrupted step leaves the count low (a top-up too many), never high
        noise.ensure(core.q)
        if scratch:
            if self._scratch is None:
                self._scratch = (np.empty((B, 5, N)), np.empty((B, 6, N), dtype=np.int64),
                                 np.zeros((B, 2 + N), dtype=np.bool_), np.empty((B, 2)))
            out_f, out_i, out_b, out_e = self._scratch
            out_b.fill(False)
            if self._pool is None:
                gs, W = np.empty((B, core.state_dim), np.float32), np.empty(B)
            else:
                gs, W = self._pool.get((B, core.state_dim), np.float32), self._pool.get((B,), np.float64)
        elif self._pool is None:  # small outputs: a fresh allocation is cheaper than the pool's bookkeeping
            out_f, out_i = np.empty((B, 5, N)), np.empty((B, 6, N), dtype=np.int64)
            out_b, gs, W = np.zeros((B, 2 + N), dtype=np.bool_), np.empty((B, core.state_dim), np.float32), np.empty(B)
            out_e = np.empty((B, 2))
        else:
            out_f = self._pool.get((B, 5, N), np.float64)
            out_i = self._pool.get((B, 6, N), np.int64)
            out_b = self._pool.get((B, 2 + N), np.bool_)
            out_b.fill(False)
            out_e = self._pool.get((B, 2), np.float64)
            gs = self._pool.get((B, core.state_dim), np.float32)
            W = self._pool.get((B,), np.float64)
        if loop.S.base is not self.S_T:  # the loop's state was replaced (ClosedLoop.reset): adopt it
            self.adopt(core)
        W_prev = core._W if core._W is not None else self._zero_W
        mxcsr = read_csr() if self._flush else None
        try:
            bad = self._run(2 if in_driver else phase, self.S_T, loop.k, loop.updates, loop.alive, loop.diverged_step,
                            loop._hist if loop._hist_len else self._no_hist, core.instant, core.last_update_t,
                            core.last_W, core.psi, core.pending, core.total_updates, core.total_messages,
                            core.square_integral, self._zero_action if action is None else action,
                            self._mask_all if mask is None else mask, noise.buf, noise.pos, out_f, out_i, out_b, out_e, gs,
                            W, W_prev, self.fc, self.ic, self.fb, self.foff, self.ib, self.ioff, self._chunk)
        except BaseException:
            if mxcsr is not None:  # the kernel raised between its flush and its restore
                write_csr(mxcsr)
            raise
        if bad >= 0:  # the driver found an invalid action and changed nothing: neither did ensure()'s count
            noise.uncount(core.q)
            return bad, None, None, None, None, None, None
        return bad, out_f, out_i, out_b, gs, W, out_e

