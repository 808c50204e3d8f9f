"""Row loops of the compiled engines: the state of ``C`` paths (envs) as ``(D, C)`` rows, loops over
paths innermost so LLVM vectorises them (AVX2/AVX-512).

These own layout only; every formula comes from :mod:`petic_env.laws`:

* :func:`nonlinear_rows` -- the nonlinearity terms :math:`a_k g(w_k x_{\\mathrm{in}_k})`, one row per term,
  dispatched on the kind's code by loops built from the registry
  (:data:`petic_env.laws.nonlinearity.ELEMENTWISE`);
* :func:`sde_ell2`, :func:`sde_csr` -- one Euler-Maruyama or Milstein step of every row
  (:mod:`petic_env.laws.sde`), for drift/diffusion rows of at most two entries (the paper's
  per-axis 2x2 blocks) or any number;
* :func:`leader_rows`, :func:`exogenous_rows` -- the state-independent terms of a step: the leader input
  :math:`u_0(t)` and :math:`\\mathcal{B}u_0\\,dt + \\mathcal{G}\\,\\delta w^a` (:func:`petic_env.laws.sde.exogenous`);
  called only when a scenario has them (a plan constant), so they cost nothing otherwise;
* :func:`spmv`, :func:`quad` -- sparse products and quadratic forms.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from petic_env.laws import nonlinearity as nl_law
from petic_env.laws import sde

__all__ = ["HAVE_NUMBA", "compiled_bound", "count_bad", "exogenous_rows", "leader_rows", "nonlinear_rows", "njit", "prange",
           "quad", "sde_csr", "sde_ell2", "spmv"]

try:  # numba is a core dependency; keep the package importable without it
    from numba import njit, prange
    from numba.extending import register_jitable

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without numba
    HAVE_NUMBA = False

    def njit(*args: Any, **kwargs: Any):  # noqa: ANN201
        def deco(f):  # noqa: ANN001, ANN202
            return f
        return deco if not (args and callable(args[0])) else args[0]

    prange = range

    def register_jitable(f):  # noqa: ANN001, ANN201
        return f


# ---------------------------------------------------------------------- nonlinearity rows
def _row_link(code: int, kind: nl_law.ElementwiseKind, rest: Callable) -> Callable:
    """``row(c, x, out, a, w)``: if ``c == code``, ``out[j] = a g(w x[j])`` over the row, else ``rest``."""
    g = kind.g

    def row(c, x, out, a, w):  # noqa: ANN001, ANN202
        if c == code:
            for j in range(x.shape[0]):
                out[j] = a * g(w * x[j])
            return
        rest(c, x, out, a, w)
    return register_jitable(row)


@register_jitable
def _no_row(c, x, out, a, w):  # noqa: ANN001, ANN202
    """No default: a code that is no elementwise kind writes NaN, which the divergence rule stops and reports
    (unreachable: the plan's codes come from ``kind_code`` after the engines' plan check)."""
    for j in range(x.shape[0]):
        out[j] = math.nan


_term_row = _no_row
for _code in range(len(nl_law.ELEMENTWISE) - 1, -1, -1):
    _term_row = _row_link(_code, nl_law.ELEMENTWISE[_code], _term_row)


@njit(cache=True, nogil=True)
def nonlinear_rows(Sl, F, ins, codes, amp, rate):  # noqa: ANN001, ANN201
    """``F[t] = amp_t g_{code_t}(rate_t S[in_t])`` for every term ``t`` (rows of ``C`` lanes)."""
    for t in range(ins.shape[0]):
        _term_row(codes[t], Sl[ins[t]], F[t], amp[t], rate[t])


def compiled_bound(bound: float) -> float:
    """The divergence bound the compiled drivers test with (:func:`petic_env.laws.sde.finite_bound`)."""
    from petic_env.laws.sde import finite_bound

    return finite_bound(bound)


# ---------------------------------------------------------------------- SDE rows
@njit(cache=True, nogil=True, fastmath={"reassoc", "nsz"})
def count_bad(x, bound):  # noqa: ANN001, ANN201
    """Number of entries that are not ``<= bound`` (NaN counts)."""
    n = 0
    for j in range(x.shape[0]):
        n += not (x[j] <= bound)
    return n


@njit(cache=True, nogil=True)
def sde_ell2(Sl, Nl, cols, a, g, h, fidx, F, widx, wb, dt, milstein, acc):  # noqa: ANN001, ANN201
    """One step of every row with at most two drift/diffusion entries (the per-axis 2x2 blocks).

    ``Nl[d] = law(S[d], a_d . S[cols_d] + F[fidx_d], g_d . S[cols_d], [h_d . S[cols_d]], w)``;
    ``acc`` collects ``sum_d |Nl[d]|`` per lane for the divergence check.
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
                v = sde.milstein(s[j], (a0 * x0[j] + a1 * x1[j]) + f[j], g0 * x0[j] + g1 * x1[j],
                                 h0 * x0[j] + h1 * x1[j], w[j], dt)
                out[j] = v
                acc[j] += abs(v)
        else:
            for j in range(C):
                v = sde.euler_maruyama(s[j], (a0 * x0[j] + a1 * x1[j]) + f[j], g0 * x0[j] + g1 * x1[j], w[j], dt)
                out[j] = v
                acc[j] += abs(v)


@njit(cache=True, nogil=True)
def sde_csr(Sl, Nl, ptr, cols, a, g, h, fidx, F, widx, wb, dt, milstein, acc, r1, r2, r3):  # noqa: ANN001, ANN201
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
            if milstein:
                v = sde.milstein(s[j], r1[j] + f[j], r2[j], r3[j], w[j], dt)
            else:
                v = sde.euler_maruyama(s[j], r1[j] + f[j], r2[j], w[j], dt)
            out[j] = v
            acc[j] += abs(v)


# ---------------------------------------------------------------------- exogenous terms
@njit(cache=True, nogil=True)
def leader_rows(ub, rows, amp, freq, phase, b0, t):  # noqa: ANN001, ANN201
    """``ub[r, j] = sum_k [r_k = r] a_k sin(omega_k t_j + phi_{b0 + j, k})``: the leader input :math:`u_0(t)` of
    lanes ``j`` (``ub`` ``(n0, C)``, ``phase`` ``(B, K)``, ``t`` ``(C,)``), summed in the order of the sinusoids."""
    n0, C = ub.shape
    for r in range(n0):
        for j in range(C):
            ub[r, j] = 0.0
    for k in range(rows.shape[0]):
        o = ub[rows[k]]
        a, w = amp[k], freq[k]
        for j in range(C):
            o[j] += sde.sinusoid(a, w, phase[b0 + j, k], t[j])


@njit(cache=True, nogil=True)
def exogenous_rows(Nl, add_ptr, add_ch, add_val, wb, in_ptr, in_idx, in_val, ub, dt, acc):  # noqa: ANN001, ANN201
    """``Nl[d] = exogenous(Nl[d], (B u)_d, (G dw^a)_d, dt)`` for the rows with an entry of :math:`\\mathcal{G}`
    (``add_*``, channels ``add_ch`` of ``wb``) or :math:`\\mathcal{B}` (``in_*``, columns of ``ub``); then ``acc``
    again ``sum_d |Nl[d]|`` per lane (the divergence check's)."""
    D, C = Nl.shape
    for d in range(D):
        pa0, pa1, pi0, pi1 = add_ptr[d], add_ptr[d + 1], in_ptr[d], in_ptr[d + 1]
        if pa0 == pa1 and pi0 == pi1:
            continue
        out = Nl[d]
        for j in range(C):
            g = 0.0
            for p in range(pa0, pa1):
                g += add_val[p] * wb[add_ch[p], j]
            b = 0.0
            for p in range(pi0, pi1):
                b += in_val[p] * ub[in_idx[p], j]
            out[j] = sde.exogenous(out[j], b, g, dt)
    for j in range(C):
        acc[j] = 0.0
    for d in range(D):
        for j in range(C):
            acc[j] += abs(Nl[d, j])


# ---------------------------------------------------------------------- products
@njit(cache=True, nogil=True)
def spmv(out, ptr, cols, vals, shift, X):  # noqa: ANN001, ANN201
    """``out[k] = sum_p vals[p] X[cols[p]] - shift[k]`` for every row ``k``."""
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
def quad(out, Yb, ny, P_diag, P_full, P_is_diag):  # noqa: ANN001, ANN201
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
