"""Fast batched simulator of the closed loop: one compiled kernel per block of steps.

:func:`simulate_batched` runs the same closed loop as
:func:`petic_env.simulate.simulate` (same SDE, same impulse laws, same PETM,
same divergence rule, same Wiener increments for the same seed) but returns
only the batch statistics (mean square and its standard error on the
recording grid, impulse instants, updates, divergence, final states), not
kept trajectories. It exploits the structure of the model:

* drift :math:`\\mathcal{C}`, diffusion :math:`\\mathcal{D}` (and
  :math:`\\mathcal{D}^2`), the read-outs :math:`z = ES - c`,
  :math:`y = \\Phi z` and the impulse map
  :math:`\\Theta((\\mathcal{L}+B)\\otimes I_m)\\Phi E` are block-diagonal or
  sparse; the kernel stores them as CSR rows (the paper's per-axis 2x2 blocks
  give at most two entries per row), so a step costs ``O(nnz)`` per path
  instead of a dense ``D x D`` product;
* one Wiener increment per path and step is shared by every coordinate it
  drives (``noise_index``);
* the state is kept as ``(D, B)`` and processed in chunks of paths that stay
  in L1 cache for a whole block of steps; the loops over paths vectorise
  (AVX2/AVX-512), including the sine nonlinearity, which uses a branch-free
  polynomial (fdlibm's kernels, < 2 ulp for ``|x| < 1e5``, ``math.sin`` beyond);
* chunks run in parallel threads (numba ``prange``);
* ``dtype="float32"`` halves the memory traffic; it is opt-in, and
  ``tests/test_kernels.py`` bounds its deviation from the float64 path. The
  kernel flushes float32 subnormals to zero while it runs
  (:mod:`petic_env.fpenv`): under fixed-period impulses the paths decay below
  :math:`1.2 \times 10^{-38}` within the 5-s horizon and would otherwise stay
  subnormal, each operation on them a microcode assist.

Backends: ``numba`` (default, compiled), ``numpy`` (the same algorithm with
dense matrices, no compiler needed) and ``torch`` (``device=`` argument; see
:mod:`petic_env.backends.torch_backend`). With ``noise="sequential"`` (default)
every backend draws the increments from ``numpy.random.default_rng(seed)`` in
exactly the order :func:`~petic_env.simulate.simulate` does, so results agree
with it to floating-point tolerance (``tests/test_kernels.py``).
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from petic_env.dynamics import SCHEMES, StackedModel
from petic_env.errors import ConfigError, SimulationDiverged
from petic_env.fpenv import HAVE_FTZ, flush_begin, flush_end, read_csr, write_csr
from petic_env.scenario import ControllerConfig, Scenario
from petic_env.topology import consensus_matrix

__all__ = ["BACKENDS", "HAVE_NUMBA", "BatchedResult", "KernelPlan", "simulate_batched", "vsin"]

BACKENDS = ("numba", "numpy", "torch")
TRIGGER_CODES = {"none": 0, "periodic": 1, "petm": 2}

try:  # numba is a core dependency; keep the module importable without it
    import numba
    from numba import njit, prange

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without numba
    HAVE_NUMBA = False
    numba = None

    def njit(*args: Any, **kwargs: Any):  # noqa: ANN201
        def deco(f):  # noqa: ANN001, ANN202
            return f
        return deco if not (args and callable(args[0])) else args[0]

    prange = range


# ---------------------------------------------------------------------- result
@dataclass
class BatchedResult:
    """Output of :func:`simulate_batched` (the statistics of :class:`~petic_env.simulate.SimulationResult`).

    Attributes
    ----------
    times, mean_square, mean_square_se, live_paths
        ``(T,)`` recording grid, :math:`\\mathbb{E}|y(t)|^2` over live paths, its
        standard error and the number of live paths.
    sample_times, fired
        ``(S,)`` sampling instants and ``(B, S)`` bool impulse flags.
    updates, agent_updates
        ``(B,)`` impulse instants per path and ``(B, N)`` per follower.
    diverged, diverged_time
        ``(B,)`` bool and time of divergence (NaN when none).
    final_state
        ``(B, D)`` stacked state at the end (float64).
    """

    times: np.ndarray
    mean_square: np.ndarray
    mean_square_se: np.ndarray
    live_paths: np.ndarray
    sample_times: np.ndarray
    fired: np.ndarray
    updates: np.ndarray
    agent_updates: np.ndarray
    diverged: np.ndarray
    diverged_time: np.ndarray
    final_state: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def event_times(self, path: int = 0) -> np.ndarray:
        """Impulse instants :math:`t_s` of one path."""
        return self.sample_times[self.fired[path]]


# ---------------------------------------------------------------------- plan
def _csr(M: np.ndarray, dtype: np.dtype, tol: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row pointers, column indices and values of the entries of ``M`` with ``|M| > tol``."""
    M = np.asarray(M, dtype=np.float64)
    rows, cols = np.nonzero(np.abs(M) > tol)
    ptr = np.zeros(M.shape[0] + 1, dtype=np.int64)
    np.add.at(ptr, rows + 1, 1)
    return np.cumsum(ptr), cols.astype(np.int64), M[rows, cols].astype(dtype)


@dataclass(eq=False)
class KernelPlan:
    """Everything a backend needs, as dense matrices (``numpy``/``torch``) and CSR rows (``numba``).

    The impulse of eq. (00)/(000) in error coordinates is
    :math:`kU_j = s_{a(j)}\\,(M\\hat S - m_c)_j` with
    :math:`M = \\Theta((\\mathcal{L}+B)\\otimes I_m)\\Phi E`,
    :math:`m_c = \\Theta((\\mathcal{L}+B)\\otimes I_m)\\Phi c`, :math:`a(j)` the agent of
    coordinate ``j`` and :math:`s_i = k_i e^{-\\alpha\\tau_i(t)}`.
    """

    model: StackedModel
    dtype: np.dtype
    dt: float
    q: int
    A: np.ndarray       # (D, D) drift incl. a linear nonlinearity
    G: np.ndarray
    G2: np.ndarray
    sin_terms: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]   # in, out, amp, freq
    tanh_terms: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    noise_index: np.ndarray
    E: np.ndarray       # (nz, D)
    c: np.ndarray       # (nz,)
    Y: np.ndarray       # (Nm, D): y = Y S - yc
    yc: np.ndarray
    M: np.ndarray       # (nz, D)
    mc: np.ndarray      # (nz,)
    agent_of: np.ndarray  # (nz,)
    gains: np.ndarray
    alpha: float
    offset: float
    power: np.ndarray
    update_cost: float
    reset_form: bool
    P: np.ndarray       # (Nm, Nm)
    P_diag: np.ndarray | None
    gamma: float
    psi1: float
    psi2: float
    lag_int: int
    lag_frac: float
    hist_len: int

    @classmethod
    def build(cls, scenario: Scenario, controller: ControllerConfig, *, model: str = "analysis",
              dtype: str | np.dtype = "float64") -> KernelPlan:
        dtype = np.dtype(dtype)
        if dtype not in (np.dtype(np.float64), np.dtype(np.float32)):
            raise ConfigError("dtype", f"expected float64 or float32, got {dtype}")
        sm = StackedModel.build(scenario, model)
        f = sm.f
        A = sm.A + (f.linear if f.has_linear else 0.0)
        sin_t = [np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0)]
        tanh_t = [np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0)]
        for fn, ins, outs, amp, freq in f.terms:
            tgt = sin_t if fn is np.sin else tanh_t
            tgt[0] = np.concatenate([tgt[0], ins]).astype(np.int64)
            tgt[1] = np.concatenate([tgt[1], outs]).astype(np.int64)
            tgt[2] = np.concatenate([tgt[2], amp])
            tgt[3] = np.concatenate([tgt[3], freq])
        space = sm.space
        N, m = space.N, space.m
        H = consensus_matrix(scenario.adjacency, scenario.pinning)
        M1 = space.Theta @ np.kron(H, np.eye(m))                  # (nz, Nm)
        Y = space.Phi @ sm.E                                       # (Nm, D)
        yc = space.Phi @ sm.c
        P = controller.weight_matrix(N * m)
        P_diag = np.diag(P).copy() if np.count_nonzero(P - np.diag(np.diag(P))) == 0 else None
        dt = scenario.dt
        lag = controller.actuation_delay / dt
        lag_int = int(math.floor(lag + 1e-9))
        lag_frac = lag - lag_int if lag - lag_int > 1e-9 else 0.0
        return cls(
            model=sm, dtype=dtype, dt=dt, q=round(controller.sampling_period / dt),
            A=A, G=sm.G, G2=sm.G2, sin_terms=tuple(sin_t), tanh_terms=tuple(tanh_t),
            noise_index=sm.noise_index.astype(np.int64) if sm.n_noise > 1 else np.zeros(sm.dim, np.int64),
            E=sm.E, c=sm.c, Y=Y, yc=yc, M=M1 @ Y, mc=M1 @ yc,
            agent_of=np.repeat(np.arange(N), space.dims).astype(np.int64),
            gains=np.asarray(controller.gains, dtype=np.float64), alpha=controller.alpha,
            offset=controller.energy_offset, power=np.array([fo.power for fo in scenario.followers]),
            update_cost=scenario.update_cost if scenario.energy_model == "per_update" else 0.0,
            reset_form=controller.impulse_form == "reset", P=P, P_diag=P_diag,
            gamma=controller.decay_rate, psi1=controller.initial_threshold,
            psi2=controller.trigger_threshold, lag_int=lag_int, lag_frac=lag_frac,
            hist_len=lag_int + 2 if controller.actuation_delay > 0 else 0,
        )

    @property
    def D(self) -> int:
        return self.A.shape[0]

    @property
    def N(self) -> int:
        return self.model.space.N

    def virtual_sq(self, S: np.ndarray) -> np.ndarray:
        """:math:`|y|^2` per path for ``S`` of shape ``(B, D)``."""
        y = S @ self.Y.T - self.yc
        return np.einsum("bk,bk->b", y, y)


# ---------------------------------------------------------------------- vectorisable sine
_S1, _S2, _S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
_S4, _S5, _S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
_C1, _C2, _C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
_C4, _C5, _C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11
_PIO2_1, _PIO2_2, _PIO2_3 = 1.57079632673412561417e+00, 6.07710050630396597660e-11, 2.02226624871116645580e-21
_INVPIO2 = 6.36619772367581382433e-01
_SIN_MAX = 1e5  # beyond this |x|, math.sin (full range reduction)
_SIN_TINY = 1e-8  # below this |x|, _sin_poly(x) == x + 0.0 (the polynomial's own value; first exception 2.1e-8)


@njit(inline="always", cache=True)
def _sin_poly(x: float) -> float:
    """:math:`\\sin x` for ``|x| <= 1e5``: Cody-Waite reduction by pi/2 and fdlibm's kernels, branch-free.

    Below ``_SIN_TINY`` the polynomial rounds to ``x`` itself (``x + 0.0``: -0 gives +0 as the polynomial
    does; tested up to 2.1e-8), so it runs on 0 there instead: for tiny ``x`` its powers would be
    subnormal numbers, and each of them costs a microcode assist (the result is the same either way).
    """
    tiny = abs(x) < _SIN_TINY
    xr = x
    x = 0.0 if tiny else x
    n = math.floor(x * _INVPIO2 + 0.5)
    r = ((x - n * _PIO2_1) - n * _PIO2_2) - n * _PIO2_3
    z = r * r
    s = r + (z * r) * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
    co = 1.0 - 0.5 * z + z * z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6)))))
    k = int(n) & 3
    v = co if (k & 1) else s
    v = -v if (k & 2) else v
    return xr + 0.0 if tiny else v


@njit(cache=True)
def vsin(x: np.ndarray) -> np.ndarray:
    """Elementwise sine through :func:`_sin_poly` (reference for the tests)."""
    out = np.empty_like(x)
    for i in range(x.size):
        v = x.flat[i]
        out.flat[i] = _sin_poly(v) if abs(v) <= _SIN_MAX else math.sin(v)
    return out


# ---------------------------------------------------------------------- numba kernel
# Layout: a chunk of C paths is copied into two local (D, C) buffers that swap
# every step; each helper below loops over the C paths innermost, on 1-D rows,
# so LLVM vectorises it.

@njit(cache=True, nogil=True, fastmath={"reassoc", "nsz"})
def _count_bad(x, bound):
    """Number of entries that are not ``<= bound`` (NaN counts)."""
    n = 0
    for j in range(x.shape[0]):
        n += not (x[j] <= bound)
    return n


@njit(cache=True, nogil=True)
def _nonlinear(Sl, F, ins, amp, freq, is_sin):
    """``F[t] = amp_t * f(freq_t * S[in_t])`` for every term (f = sin or tanh)."""
    C = Sl.shape[1]
    for t in range(ins.shape[0]):
        x = Sl[ins[t]]
        out = F[t]
        a, fr = amp[t], freq[t]
        if is_sin:
            big = 0
            for j in range(C):
                v = np.float64(fr * x[j])
                big += not (abs(v) <= _SIN_MAX)
                out[j] = a * _sin_poly(v)
            if big:
                for j in range(C):
                    v = np.float64(fr * x[j])
                    if not (abs(v) <= _SIN_MAX):
                        out[j] = a * math.sin(v)
        else:
            for j in range(C):
                out[j] = a * math.tanh(fr * x[j])


@njit(cache=True, nogil=True)
def _sde_ell2(Sl, Nl, cols, a, g, h, fidx, F, widx, wb, dt, milstein, acc):
    """Euler-Maruyama (and Milstein) step of rows with at most two entries (the per-axis 2x2 blocks).

    ``Nl[d] = S[d] + (a_d . S[cols_d] + F[fidx_d]) dt + (g_d . S[cols_d]) w [+ 0.5 (h_d . S[cols_d])(w^2 - dt)]``;
    ``acc`` collects ``sum_d |Nl[d]|`` per path for the divergence check.
    """
    D, C = Sl.shape
    for j in range(C):
        acc[j] = 0.0
    for d in range(D):
        x0 = Sl[cols[d, 0]]
        x1 = Sl[cols[d, 1]]
        s = Sl[d]
        f = F[fidx[d]]
        w = wb[widx[d]]
        out = Nl[d]
        a0, a1, g0, g1 = a[d, 0], a[d, 1], g[d, 0], g[d, 1]
        if milstein:
            h0, h1 = h[d, 0], h[d, 1]
            for j in range(C):
                ww = w[j]
                v = (s[j] + ((a0 * x0[j] + a1 * x1[j]) + f[j]) * dt + (g0 * x0[j] + g1 * x1[j]) * ww
                     + 0.5 * (h0 * x0[j] + h1 * x1[j]) * (ww * ww - dt))
                out[j] = v
                acc[j] += abs(v)
        else:
            for j in range(C):
                v = s[j] + ((a0 * x0[j] + a1 * x1[j]) + f[j]) * dt + (g0 * x0[j] + g1 * x1[j]) * w[j]
                out[j] = v
                acc[j] += abs(v)


@njit(cache=True, nogil=True)
def _sde_csr(Sl, Nl, ptr, cols, a, g, h, fidx, F, widx, wb, dt, milstein, acc, r1, r2, r3):
    """The same step for rows with any number of entries (shared CSR pattern of A, G, G2)."""
    D, C = Sl.shape
    for j in range(C):
        acc[j] = 0.0
    for d in range(D):
        for j in range(C):
            r1[j] = 0.0
            r2[j] = 0.0
            r3[j] = 0.0
        for p in range(ptr[d], ptr[d + 1]):
            x = Sl[cols[p]]
            ap, gp, hp = a[p], g[p], h[p]
            for j in range(C):
                r1[j] += ap * x[j]
                r2[j] += gp * x[j]
                r3[j] += hp * x[j]
        s = Sl[d]
        f = F[fidx[d]]
        w = wb[widx[d]]
        out = Nl[d]
        for j in range(C):
            ww = w[j]
            v = s[j] + (r1[j] + f[j]) * dt + r2[j] * ww
            if milstein:
                v += 0.5 * r3[j] * (ww * ww - dt)
            out[j] = v
            acc[j] += abs(v)


@njit(cache=True, nogil=True)
def _spmv(out, ptr, cols, vals, shift, X):
    """``out[k] = sum_p vals[p] X[cols[p]] - shift[k]`` for every row ``k`` (float64 rows)."""
    C = X.shape[1]
    for k in range(ptr.shape[0] - 1):
        o = out[k]
        sk = shift[k]
        for j in range(C):
            o[j] = -sk
        for p in range(ptr[k], ptr[k + 1]):
            x = X[cols[p]]
            v = vals[p]
            for j in range(C):
                o[j] += v * x[j]


@njit(cache=True, nogil=True)
def _quad(out, Yb, ny, P_diag, P_full, P_is_diag):
    """``out[j] = y_j^T P y_j`` from the rows ``Yb[:ny]``."""
    C = out.shape[0]
    for j in range(C):
        out[j] = 0.0
    if P_is_diag:
        for k in range(ny):
            pk = P_diag[k]
            y = Yb[k]
            for j in range(C):
                out[j] += pk * y[j] * y[j]
    else:
        for k in range(ny):
            yk = Yb[k]
            for l in range(ny):
                pkl = P_full[k, l]
                if pkl != 0.0:
                    yl = Yb[l]
                    for j in range(C):
                        out[j] += pkl * yk[j] * yl[j]


@njit(parallel=True, nogil=True, cache=True)
def _run_block(S, alive, dstep, hist, updates, last_W, psi, fired, rec_sum, rec_sq, rec_n,  # noqa: C901
               dW, k_start, n_block, n_steps, dt, sqrt_dt, bound, chunk, trig, q, rec_every,
               ell, ptr, cols, ca, cg, ch, milstein,
               sin_in, sin_amp, sin_freq, tanh_in, tanh_amp, tanh_freq, fidx, noise_index,
               E_ptr, E_idx, E_val, cz, Y_ptr, Y_idx, Y_val, yc, M_ptr, M_idx, M_val, mc, agent_of, n0,
               gains, alpha, e_offset, power, upd_cost, reset_form,
               P_diag, P_full, P_is_diag, gamma, psi2, lag_int, lag_frac, ones_y, flush):
    D, B = S.shape
    nz = E_ptr.shape[0] - 1
    ny = Y_ptr.shape[0] - 1
    N = gains.shape[0]
    n_noise = dW.shape[1]
    L = hist.shape[0] if hist.shape[1] == D else 0
    n_chunks = (B + chunk - 1) // chunk
    n_samples = fired.shape[0]
    n_sin = sin_in.shape[0]
    n_terms = n_sin + tanh_in.shape[0]
    for ci in prange(n_chunks):
        csr = flush_begin(flush)  # flush subnormals (float32): per chunk, on whichever thread runs it
        b0 = ci * chunk
        C = min(B, b0 + chunk) - b0
        Sl = np.empty((D, C), dtype=S.dtype)
        Nl = np.empty((D, C), dtype=S.dtype)
        for d in range(D):
            for j in range(C):
                Sl[d, j] = S[d, b0 + j]
        F = np.zeros((n_terms + 1, C), dtype=S.dtype)
        wb = np.empty((n_noise, C), dtype=S.dtype)
        acc = np.empty(C, dtype=S.dtype)
        r1 = np.empty(C, dtype=S.dtype)
        r2 = np.empty(C, dtype=S.dtype)
        r3 = np.empty(C, dtype=S.dtype)
        buf = np.empty((max(nz, ny), C), dtype=np.float64)
        jump = np.empty((nz, C), dtype=np.float64)
        Sd = np.empty((D, C), dtype=np.float64)
        sq = np.empty(C, dtype=np.float64)
        fire = np.zeros(C, dtype=np.bool_)
        scale = np.empty((N, C), dtype=np.float64)
        n_alive = 0
        for j in range(C):
            n_alive += alive[b0 + j]
        for kk in range(n_block):
            step = k_start + kk + 1
            if n_alive:
                # ---- SDE step
                for r in range(n_noise):
                    src = dW[kk, r]
                    dst = wb[r]
                    for j in range(C):
                        dst[j] = src[b0 + j] * sqrt_dt
                _nonlinear(Sl, F[:n_sin], sin_in, sin_amp, sin_freq, True)
                _nonlinear(Sl, F[n_sin:n_terms], tanh_in, tanh_amp, tanh_freq, False)
                if ell:
                    _sde_ell2(Sl, Nl, cols, ca, cg, ch, fidx, F, noise_index, wb, dt, milstein, acc)
                else:
                    _sde_csr(Sl, Nl, ptr, cols[0], ca[0], cg[0], ch[0], fidx, F, noise_index, wb, dt,
                             milstein, acc, r1, r2, r3)
                if _count_bad(acc, bound):
                    for j in range(C):
                        if not (acc[j] <= bound):
                            bad = not alive[b0 + j]
                            for d in range(D):
                                bad |= not (abs(Nl[d, j]) <= bound)
                            if bad:
                                if alive[b0 + j]:
                                    alive[b0 + j] = False
                                    dstep[b0 + j] = step
                                    n_alive -= 1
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
            # ---- sampling instant: PETM / fixed-period impulse
            if trig != 0 and step % q == 0:
                s = step // q - 1
                tm = step * dt
                ew = math.exp(gamma * tm)
                anyf = False
                if n_alive:
                    if trig == 2:
                        _spmv(buf, Y_ptr, Y_idx, Y_val, yc, Sl)
                        _quad(sq, buf, ny, P_diag, P_full, P_is_diag)
                        for j in range(C):
                            fire[j] = alive[b0 + j] and (ew * sq[j] > psi[b0 + j] * last_W[b0 + j])
                    else:
                        for j in range(C):
                            fire[j] = alive[b0 + j]
                    for j in range(C):
                        anyf |= fire[j]
                if anyf:
                    if L:  # delayed state S(t - tau_s) from the ring buffer
                        k0 = max(step - lag_int, 0)
                        sl0 = k0 % L
                        sl1 = max(k0 - 1, 0) % L
                        for d in range(D):
                            for j in range(C):
                                v = np.float64(hist[sl0, d, b0 + j])
                                if lag_frac:
                                    v = (1.0 - lag_frac) * v + lag_frac * np.float64(hist[sl1, d, b0 + j])
                                Sd[d, j] = v
                    else:
                        for d in range(D):
                            for j in range(C):
                                Sd[d, j] = Sl[d, j]
                    for i in range(N):
                        if upd_cost == 0.0:  # tau_i(t) is the same on every path: one exp per agent (same value)
                            si_ = gains[i] * math.exp(-alpha * (e_offset + power[i] * tm))
                            for j in range(C):
                                scale[i, j] = si_
                        else:
                            for j in range(C):
                                tau = e_offset + power[i] * tm + upd_cost * updates[i, b0 + j]
                                scale[i, j] = gains[i] * math.exp(-alpha * tau)
                    _spmv(jump, M_ptr, M_idx, M_val, mc, Sd)
                    if reset_form:
                        for d in range(D):
                            for j in range(C):
                                Sd[d, j] = Sl[d, j]
                        _spmv(buf, E_ptr, E_idx, E_val, cz, Sd)
                    for jz in range(nz):
                        ag = agent_of[jz]
                        row = Sl[n0 + jz]
                        jr = jump[jz]
                        sc = scale[ag]
                        zb = buf[jz]
                        for j in range(C):
                            v = jr[j] * sc[j]
                            if reset_form:
                                v -= zb[j]
                            if fire[j]:
                                row[j] = row[j] + v
                    for i in range(N):
                        for j in range(C):
                            updates[i, b0 + j] += fire[j]
                    if L:
                        slot = step % L
                        for d in range(D):
                            for j in range(C):
                                hist[slot, d, b0 + j] = Sl[d, j]
                    if trig == 2:
                        _spmv(buf, Y_ptr, Y_idx, Y_val, yc, Sl)
                        _quad(sq, buf, ny, P_diag, P_full, P_is_diag)
                        for j in range(C):
                            if fire[j]:
                                last_W[b0 + j] = ew * sq[j]
                                psi[b0 + j] = psi2
                    if s < n_samples:
                        for j in range(C):
                            fired[s, b0 + j] = fire[j]
            # ---- recording: |y|^2 over live paths
            if step % rec_every == 0 or step == n_steps:
                ri = step // rec_every if step % rec_every == 0 else n_steps // rec_every + 1
                if n_alive:
                    _spmv(buf, Y_ptr, Y_idx, Y_val, yc, Sl)
                    _quad(sq, buf, ny, ones_y, P_full, True)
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
        for d in range(D):
            for j in range(C):
                S[d, b0 + j] = Sl[d, j]
        flush_end(flush, csr)


def _step_pattern(plan: KernelPlan, dtype: np.dtype):
    """Shared sparsity of A, G, G2: ELL width 2 when every row has <= 2 entries, else CSR."""
    pat = (np.abs(plan.A) > 0) | (np.abs(plan.G) > 0) | (np.abs(plan.G2) > 0)
    D = pat.shape[0]
    width = int(pat.sum(axis=1).max()) if D else 0
    if width <= 2:
        cols = np.zeros((D, 2), dtype=np.int64)
        vals = [np.zeros((D, 2), dtype=dtype) for _ in range(3)]
        for d in range(D):
            nzc = np.flatnonzero(pat[d])
            cols[d, :] = d          # padding: coefficient 0 on itself
            cols[d, :len(nzc)] = nzc
            for M, out in zip((plan.A, plan.G, plan.G2), vals, strict=True):
                out[d, :len(nzc)] = M[d, nzc]
        return True, np.zeros(D + 1, np.int64), cols, vals
    rows, cs = np.nonzero(pat)
    ptr = np.concatenate([[0], np.cumsum(pat.sum(axis=1))]).astype(np.int64)
    vals = [M[rows, cs].astype(dtype)[None, :] for M in (plan.A, plan.G, plan.G2)]
    return False, ptr, cs.astype(np.int64)[None, :], vals


# ---------------------------------------------------------------------- driver
def _resolve(scenario: Scenario, controller: ControllerConfig | str | None) -> ControllerConfig:
    from petic_env.simulate import _resolve as resolve

    return resolve(scenario, controller)


def _n_record(n_steps: int, rec_every: int) -> int:
    return 1 + n_steps // rec_every + (1 if n_steps % rec_every else 0)


@njit(cache=True, nogil=True)
def _fill_normal(rng, out):
    """``rng.standard_normal(out=out)`` for a 1-D ``out``: numba's Generator runs NumPy's algorithm on the
    same bit generator state (the same numbers, tested), about 2-3x faster on this machine."""
    for k in range(out.shape[0]):
        out[k] = rng.standard_normal()


def standard_normal(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """``rng.standard_normal(shape)`` (float64), drawn by :func:`_fill_normal` when numba is there."""
    if not HAVE_NUMBA:
        return rng.standard_normal(shape)
    z = np.empty(shape)
    _fill_normal(rng, z.reshape(-1))
    return z


def _noise_blocks(rng: np.random.Generator, B: int, n_noise: int, n_steps: int, block: int, dtype: np.dtype,
                  noise: str):
    """Yield ``(K, n_noise, B)`` standard normal blocks in :func:`simulate`'s order (``(B, n_noise)`` per step)."""
    done = 0
    while done < n_steps:
        K = min(block, n_steps - done)
        if noise == "sequential":
            z = standard_normal(rng, (K, B, n_noise))
            z = z.astype(dtype, copy=False) if dtype != np.float64 else z
        else:  # "fast": draws in the working precision (a different stream)
            z = rng.standard_normal((K, B, n_noise), dtype=dtype)
        yield np.ascontiguousarray(z.transpose(0, 2, 1))
        done += K


def simulate_batched(scenario: Scenario, controller: ControllerConfig | str | None = None, *,
                     trigger: str = "petm", paths: int = 1, horizon: float | None = None,
                     seed: int | None = 0, rng: np.random.Generator | None = None,
                     model: str = "analysis", scheme: str = "euler", record_every: int = 1,
                     divergence_bound: float = 1e12, dtype: str = "float64", backend: str = "numba",
                     device: str | None = None, noise: str = "sequential", chunk: int = 256,
                     block_steps: int | None = None, threads: int | None = None,
                     warn: bool = True) -> BatchedResult:
    """Fast :func:`~petic_env.simulate.simulate` returning the batch statistics (:class:`BatchedResult`).

    Arguments as :func:`~petic_env.simulate.simulate`, plus:

    dtype
        ``float64`` (default) or ``float32`` (opt-in; see ``docs/benchmarks.md`` for its accuracy).
    backend
        ``numba`` (compiled kernel), ``numpy`` (dense reference of the same algorithm) or ``torch``.
    device
        Torch device (``torch`` backend only), e.g. ``"cpu"`` or ``"cuda"``.
    noise
        ``sequential``: the same Wiener increments as :func:`simulate` for the same seed;
        ``fast``: drawn directly in ``dtype`` (torch: on ``device``), a different stream.
    chunk, block_steps, threads
        Paths per cache-resident chunk, steps per kernel call (default: about 8 MB of
        noise per block), numba threads (default: all).
    """
    from petic_env.simulate import TRIGGERS

    if trigger not in TRIGGERS:
        raise ConfigError("trigger", f"expected one of {TRIGGERS}, got {trigger!r}")
    if backend not in BACKENDS:
        raise ConfigError("backend", f"expected one of {BACKENDS}, got {backend!r}")
    if scheme not in SCHEMES:
        raise ConfigError("scheme", f"expected one of {SCHEMES}, got {scheme!r}")
    if noise not in ("sequential", "fast"):
        raise ConfigError("noise", f"expected 'sequential' or 'fast', got {noise!r}")
    if not isinstance(paths, int | np.integer) or paths < 1:
        raise ConfigError("paths", f"expected a positive integer number of paths, got {paths!r}")
    if not isinstance(record_every, int) or record_every < 1:
        raise ConfigError("record_every", f"expected a positive integer, got {record_every!r}")
    if device is not None and backend != "torch":
        raise ConfigError("device", "device= needs backend='torch'")
    c = _resolve(scenario, controller)
    scenario.validate_controller(c)
    T = scenario.horizon if horizon is None else float(horizon)
    if not (math.isfinite(T) and T > 0):
        raise ConfigError("horizon", f"expected a positive horizon, got {horizon}")
    n_steps = max(1, math.ceil(T / scenario.dt - 1e-9))
    plan = KernelPlan.build(scenario, c, model=model, dtype=dtype)
    rng = rng if rng is not None else np.random.default_rng(seed)
    B = int(paths)
    if backend == "torch":
        from petic_env.backends.torch_backend import run_torch

        out = run_torch(plan, rng, B, n_steps, TRIGGER_CODES[trigger], scheme == "milstein", record_every,
                        float(divergence_bound), device=device, noise=noise, seed=seed)
    elif backend == "numpy":
        out = _run_numpy(plan, rng, B, n_steps, TRIGGER_CODES[trigger], scheme == "milstein", record_every,
                         float(divergence_bound), noise)
    else:
        if not HAVE_NUMBA:
            raise ConfigError("backend", "backend 'numba' needs the numba package (pip install numba)")
        out = _run_numba(plan, rng, B, n_steps, TRIGGER_CODES[trigger], scheme == "milstein", record_every,
                         float(divergence_bound), noise, chunk, block_steps, threads)
    S, alive, dstep, updates, fired, rsum, rsq, rn = out
    # t = 0 record
    sq0 = plan.virtual_sq(np.broadcast_to(plan.model.initial_state, (1, plan.D)))[0]
    rsum[0], rsq[0], rn[0] = B * sq0, 0.0, B  # identical paths: variance 0
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(rn > 0, rsum / np.maximum(rn, 1), np.nan)
        var = np.maximum(rsq, 0.0) / np.maximum(rn - 1, 1)   # rsq: centred sum of squares M2
        se = np.where(rn > 1, np.sqrt(var / np.maximum(rn, 1)), np.nan)
    if record_every == 1:
        times = np.arange(n_steps + 1) * scenario.dt
    else:
        steps = list(range(0, n_steps + 1, record_every))
        if steps[-1] != n_steps:
            steps.append(n_steps)
        times = np.asarray(steps) * scenario.dt
    diverged = ~alive
    if warn and diverged.any():
        warnings.warn(f"{int(diverged.sum())} of {B} sample paths diverged (|state| > {divergence_bound:g} or "
                      "non-finite) and were stopped; mean squares are over the remaining paths",
                      SimulationDiverged, stacklevel=2)
    n_samples = n_steps // plan.q
    return BatchedResult(
        times=times, mean_square=mean, mean_square_se=se, live_paths=rn.astype(np.int64),
        sample_times=np.arange(1, n_samples + 1) * plan.q * scenario.dt, fired=fired,
        updates=fired.sum(axis=1), agent_updates=updates, diverged=diverged,
        diverged_time=np.where(diverged, dstep * scenario.dt, np.nan), final_state=S,
        meta={"scenario": scenario.name, "controller": c.name, "trigger": trigger, "paths": B,
              "horizon": n_steps * scenario.dt, "dt": scenario.dt, "seed": seed, "model": model,
              "scheme": scheme, "dtype": str(plan.dtype), "backend": backend, "noise": noise,
              "device": device},
    )


def _prefetch(blocks, enabled: bool):
    """Draw the next noise block in a background thread while the kernel runs (numpy releases the GIL)."""
    if not enabled:
        yield from blocks
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as pool:
        it = iter(blocks)
        fut = pool.submit(next, it, None)
        while True:
            cur = fut.result()
            if cur is None:
                return
            fut = pool.submit(next, it, None)
            yield cur


def _combine(rsum: np.ndarray, rM2: np.ndarray, rn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-chunk sums and centred sums of squares ``(n_chunks, T)`` -> totals ``sum, M2, n`` (Chan et al.)."""
    n = rn.sum(axis=0)
    tot = rsum.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, tot / np.maximum(n, 1), 0.0)
        mc = np.where(rn > 0, rsum / np.maximum(rn, 1), 0.0)
    M2 = (rM2 + rn * (mc - mean) ** 2).sum(axis=0)
    return tot, M2, n


def _run_numba(plan: KernelPlan, rng: np.random.Generator, B: int, n_steps: int, trig: int, milstein: bool,
               rec_every: int, bound: float, noise: str, chunk: int, block_steps: int | None,
               threads: int | None, prefetch: bool = True):
    dt_ = plan.dtype
    D, N = plan.D, plan.N
    sm = plan.model
    n_noise = sm.n_noise
    S = np.array(np.broadcast_to(sm.initial_state.astype(dt_)[:, None], (D, B)), order="C")
    alive = np.ones(B, dtype=np.bool_)
    dstep = np.full(B, -1, dtype=np.int64)
    L = plan.hist_len
    hist = np.repeat(S[None], L, axis=0) if L else np.zeros((1, 1, 1), dtype=dt_)
    updates = np.zeros((N, B), dtype=np.int64)
    P_diag = plan.P_diag if plan.P_diag is not None else np.ones(plan.Y.shape[0])
    y0 = sm.initial_state @ plan.Y.T - plan.yc
    last_W = np.full(B, float(y0 @ plan.P @ y0))  # W(y(0), 0)
    psi = np.full(B, plan.psi1)
    n_samples = n_steps // plan.q
    fired = np.zeros((max(n_samples, 1), B), dtype=np.bool_)
    chunk = max(1, min(int(chunk), -(-B // max(1, numba.get_num_threads() if threads is None else threads))))
    n_chunks = -(-B // chunk)
    n_rec = _n_record(n_steps, rec_every)
    rsum = np.zeros((n_chunks, n_rec))
    rsq = np.zeros((n_chunks, n_rec))
    rn = np.zeros((n_chunks, n_rec), dtype=np.int64)
    csr = {name: _csr(getattr(plan, name), np.float64) for name in ("E", "Y", "M")}
    ell, ptr, cols, (ca, cg, ch) = _step_pattern(plan, dt_)
    si, _, sa, sf = plan.sin_terms
    ti, _, ta, tf = plan.tanh_terms
    n_terms = len(si) + len(ti)
    fidx = np.full(D, n_terms, dtype=np.int64)
    fidx[plan.sin_terms[1]] = np.arange(len(si))
    fidx[plan.tanh_terms[1]] = len(si) + np.arange(len(ti))
    if block_steps is None:
        block_steps = max(1, min(n_steps, (4 << 20) // max(1, 8 * B * n_noise)))
    prefetch = prefetch and n_steps > block_steps
    old = numba.get_num_threads()
    if threads:
        numba.set_num_threads(int(threads))
    flush = bool(dt_ == np.float32 and HAVE_FTZ)
    mxcsr = read_csr() if flush else None
    try:
        k = 0
        for dW in _prefetch(_noise_blocks(rng, B, n_noise, n_steps, block_steps, dt_, noise), prefetch):
            K = dW.shape[0]
            _run_block(S, alive, dstep, hist, updates, last_W, psi, fired, rsum, rsq, rn,
                       dW, k, K, n_steps, dt_.type(plan.dt), dt_.type(math.sqrt(plan.dt)), bound, chunk, trig,
                       plan.q, rec_every, ell, ptr, cols, ca, cg, ch, milstein,
                       si, sa.astype(dt_), sf.astype(dt_), ti, ta.astype(dt_), tf.astype(dt_), fidx,
                       plan.noise_index, *csr["E"], plan.c, *csr["Y"], plan.yc, *csr["M"], plan.mc,
                       plan.agent_of, sm.n0, plan.gains, plan.alpha, plan.offset, plan.power,
                       plan.update_cost, plan.reset_form, P_diag, plan.P, plan.P_diag is not None,
                       plan.gamma, plan.psi2, plan.lag_int, plan.lag_frac, np.ones(plan.Y.shape[0]),
                       flush)
            k += K
    except BaseException:
        if mxcsr is not None:  # the kernel raised between its flush and its restore
            write_csr(mxcsr)
        raise
    finally:
        if threads:
            numba.set_num_threads(old)
    return (S.T.astype(np.float64), alive, dstep, updates.T.copy(), fired[:n_samples].T.copy(),
            *_combine(rsum, rsq, rn))


def _run_numpy(plan: KernelPlan, rng: np.random.Generator, B: int, n_steps: int, trig: int, milstein: bool,
               rec_every: int, bound: float, noise: str):
    """Same algorithm with dense ``(B, D)`` array operations (no compiler)."""
    dt_ = plan.dtype
    sm = plan.model
    D, N = plan.D, plan.N
    A, G, G2 = (plan.A.T.astype(dt_), plan.G.T.astype(dt_), plan.G2.T.astype(dt_))
    si, so, sa, sf = plan.sin_terms
    ti, to, ta, tf = plan.tanh_terms
    S = np.array(np.broadcast_to(sm.initial_state.astype(dt_), (B, D)))
    alive = np.ones(B, dtype=bool)
    dstep = np.full(B, -1, dtype=np.int64)
    L = plan.hist_len
    hist = np.repeat(S[None], L, axis=0) if L else None
    updates = np.zeros((B, N), dtype=np.int64)
    y0 = sm.initial_state @ plan.Y.T - plan.yc
    last_W = np.full(B, float(y0 @ plan.P @ y0))
    psi = np.full(B, plan.psi1)
    n_samples = n_steps // plan.q
    fired = np.zeros((B, n_samples), dtype=bool)
    n_rec = _n_record(n_steps, rec_every)
    rsum, rsq, rn = np.zeros(n_rec), np.zeros(n_rec), np.zeros(n_rec, dtype=np.int64)
    dt, sqrt_dt = dt_.type(plan.dt), dt_.type(math.sqrt(plan.dt))
    idx = plan.noise_index
    n0 = sm.n0

    def yPy(X: np.ndarray) -> np.ndarray:
        y = X.astype(np.float64) @ plan.Y.T - plan.yc
        return np.einsum("bk,kl,bl->b", y, plan.P, y) if plan.P_diag is None else (y * y) @ plan.P_diag

    step = 0
    for dWb in _noise_blocks(rng, B, sm.n_noise, n_steps, 256, dt_, noise):
        for kk in range(dWb.shape[0]):
            step += 1
            w = dWb[kk].T * sqrt_dt                                   # (B, n_noise)
            wc = w[:, idx] if sm.n_noise > 1 else w
            drift = S @ A
            if len(si):
                drift[:, so] += sa.astype(dt_) * np.sin(sf.astype(dt_) * S[:, si])
            if len(ti):
                drift[:, to] += ta.astype(dt_) * np.tanh(tf.astype(dt_) * S[:, ti])
            with np.errstate(over="ignore", invalid="ignore"):
                new = S + drift * dt + (S @ G) * wc
                if milstein:
                    new += 0.5 * (S @ G2) * (wc * wc - dt)
                ok = alive & (np.abs(new) <= bound).all(axis=1)
            newly = alive & ~ok
            dstep[newly] = step
            alive &= ok
            S = np.where(ok[:, None], new, S)
            if L:
                hist[step % L] = np.where(ok[:, None], S, hist[step % L])
            if trig and step % plan.q == 0:
                tm = step * plan.dt
                ew = math.exp(plan.gamma * tm)
                fire = alive & (ew * yPy(S) > psi * last_W) if trig == 2 else alive.copy()
                if fire.any():
                    if L:
                        k0 = max(step - plan.lag_int, 0)
                        Sd = hist[k0 % L].astype(np.float64)
                        if plan.lag_frac:
                            Sd = (1.0 - plan.lag_frac) * Sd + plan.lag_frac * hist[max(k0 - 1, 0) % L]
                    else:
                        Sd = S.astype(np.float64)
                    tau = plan.offset + plan.power * tm + plan.update_cost * updates
                    scale = plan.gains * np.exp(-plan.alpha * tau)           # (B, N)
                    jump = (Sd @ plan.M.T - plan.mc) * scale[:, plan.agent_of]
                    if plan.reset_form:
                        jump -= S.astype(np.float64) @ plan.E.T - plan.c
                    S[:, n0:] = np.where(fire[:, None], S[:, n0:] + jump, S[:, n0:])
                    updates += fire[:, None]
                    if L:
                        hist[step % L] = S
                    if trig == 2:
                        Wp = ew * yPy(S)
                        last_W = np.where(fire, Wp, last_W)
                        psi = np.where(fire, plan.psi2, psi)
                s = step // plan.q - 1
                if s < n_samples:
                    fired[:, s] = fire
            if step % rec_every == 0 or step == n_steps:
                ri = step // rec_every if step % rec_every == 0 else n_steps // rec_every + 1
                sqv = plan.virtual_sq(S.astype(np.float64))[alive]
                rsum[ri], rsq[ri], rn[ri] = sqv.sum(), ((sqv - sqv.mean()) ** 2).sum() if sqv.size else 0.0, sqv.size
    return S.astype(np.float64), alive, dstep, updates, fired, rsum, rsq, rn


def default_threads() -> int:
    """Threads the numba kernel uses by default (``NUMBA_NUM_THREADS`` or all cores)."""
    return int(os.environ.get("NUMBA_NUM_THREADS", os.cpu_count() or 1))
