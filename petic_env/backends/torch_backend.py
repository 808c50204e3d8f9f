"""Torch backend of :func:`petic_env.kernels.simulate_batched` (``backend="torch", device=...``).

The algorithm of the numpy backend (dense ``(B, D)`` products, one sine per
nonlinear coordinate, the impulse map of :class:`~petic_env.kernels.KernelPlan`)
written with torch tensors, so it runs on any torch device. With
``noise="sequential"`` the increments are drawn on the CPU from the same numpy
generator as :func:`~petic_env.simulate.simulate` and moved to the device
(equal results within floating-point tolerance, ``tests/test_backends.py``);
``noise="fast"`` draws them on the device with ``torch.randn`` (seeded from
``seed``), which avoids the host-to-device copy on a GPU.
"""

from __future__ import annotations

import math

import numpy as np

from petic_env.errors import ConfigError

__all__ = ["run_torch"]


def run_torch(plan, rng: np.random.Generator, B: int, n_steps: int, trig: int, milstein: bool,  # noqa: ANN001, C901
              rec_every: int, bound: float, *, device: str | None = None, noise: str = "sequential",
              seed: int | None = 0, block: int = 256):
    try:
        import torch
    except ImportError:  # pragma: no cover
        raise ConfigError("backend", "backend 'torch' needs torch installed") from None
    from petic_env.kernels import _n_record, _noise_blocks

    dev = torch.device(device or "cpu")
    tdt = torch.float64 if plan.dtype == np.float64 else torch.float32

    def T(a, dtype=tdt):  # noqa: ANN001, ANN202
        return torch.as_tensor(np.array(a), dtype=dtype, device=dev)

    sm = plan.model
    D, N, n0 = plan.D, plan.N, sm.n0
    A, G, G2 = T(plan.A.T), T(plan.G.T), T(plan.G2.T)
    si, so, sa, sf = (torch.as_tensor(plan.sin_terms[0], device=dev), torch.as_tensor(plan.sin_terms[1], device=dev),
                      T(plan.sin_terms[2]), T(plan.sin_terms[3]))
    ti, to, ta, tf = (torch.as_tensor(plan.tanh_terms[0], device=dev), torch.as_tensor(plan.tanh_terms[1], device=dev),
                      T(plan.tanh_terms[2]), T(plan.tanh_terms[3]))
    f64 = torch.float64
    Yt, yc, Mt, mc = T(plan.Y.T, f64), T(plan.yc, f64), T(plan.M.T, f64), T(plan.mc, f64)
    Et, cz = T(plan.E.T, f64), T(plan.c, f64)
    P = T(plan.P, f64)
    P_diag = T(plan.P_diag, f64) if plan.P_diag is not None else None
    agent_of = torch.as_tensor(plan.agent_of, device=dev)
    gains, power = T(plan.gains, f64), T(plan.power, f64)
    idx = torch.as_tensor(plan.noise_index, device=dev)
    S = T(sm.initial_state).expand(B, D).clone()
    alive = torch.ones(B, dtype=torch.bool, device=dev)
    dstep = torch.full((B,), -1, dtype=torch.int64, device=dev)
    L = plan.hist_len
    hist = S.unsqueeze(0).repeat(L, 1, 1) if L else None
    updates = torch.zeros((B, N), dtype=torch.int64, device=dev)
    y0 = sm.initial_state @ plan.Y.T - plan.yc
    last_W = torch.full((B,), float(y0 @ plan.P @ y0), dtype=f64, device=dev)
    psi = torch.full((B,), plan.psi1, dtype=f64, device=dev)
    n_samples = n_steps // plan.q
    fired = torch.zeros((B, n_samples), dtype=torch.bool, device=dev)
    n_rec = _n_record(n_steps, rec_every)
    rsum = torch.zeros(n_rec, dtype=f64, device=dev)
    rsq = torch.zeros(n_rec, dtype=f64, device=dev)
    rn = torch.zeros(n_rec, dtype=torch.int64, device=dev)
    dt, sqrt_dt = plan.dt, math.sqrt(plan.dt)

    def yPy(X):  # noqa: ANN001, ANN202
        y = X.to(f64) @ Yt - yc
        return (y * y) @ P_diag if P_diag is not None else torch.einsum("bk,kl,bl->b", y, P, y)

    def sq_y(X):  # noqa: ANN001, ANN202
        y = X.to(f64) @ Yt - yc
        return (y * y).sum(dim=1)

    if noise == "sequential":
        blocks = (torch.as_tensor(z, device=dev) for z in _noise_blocks(rng, B, sm.n_noise, n_steps, block,
                                                                         plan.dtype, "sequential"))
    else:
        gen = torch.Generator(device=dev)
        gen.manual_seed(0 if seed is None else int(seed))

        def _dev_blocks():  # noqa: ANN202
            done = 0
            while done < n_steps:
                K = min(block, n_steps - done)
                yield torch.randn((K, sm.n_noise, B), generator=gen, dtype=tdt, device=dev)
                done += K
        blocks = _dev_blocks()
    step = 0
    with torch.no_grad():
        for dWb in blocks:
            for kk in range(dWb.shape[0]):
                step += 1
                w = dWb[kk].T * sqrt_dt                                    # (B, n_noise)
                wc = w[:, idx] if sm.n_noise > 1 else w
                drift = S @ A
                if len(si):
                    drift[:, so] += sa * torch.sin(sf * S[:, si])
                if len(ti):
                    drift[:, to] += ta * torch.tanh(tf * S[:, ti])
                new = S + drift * dt + (S @ G) * wc
                if milstein:
                    new = new + 0.5 * (S @ G2) * (wc * wc - dt)
                ok = alive & (new.abs() <= bound).all(dim=1)
                newly = alive & ~ok
                dstep = torch.where(newly, torch.full_like(dstep, step), dstep)
                alive = alive & ok
                S = torch.where(ok[:, None], new, S)
                if L:
                    hist[step % L] = torch.where(ok[:, None], S, hist[step % L])
                if trig and step % plan.q == 0:
                    tm = step * plan.dt
                    ew = math.exp(plan.gamma * tm)
                    fire = alive & (ew * yPy(S) > psi * last_W) if trig == 2 else alive.clone()
                    if L:
                        k0 = max(step - plan.lag_int, 0)
                        Sd = hist[k0 % L].to(f64)
                        if plan.lag_frac:
                            Sd = (1.0 - plan.lag_frac) * Sd + plan.lag_frac * hist[max(k0 - 1, 0) % L].to(f64)
                    else:
                        Sd = S.to(f64)
                    tau = plan.offset + power * tm + plan.update_cost * updates
                    scale = gains * torch.exp(-plan.alpha * tau)              # (B, N)
                    jump = (Sd @ Mt - mc) * scale[:, agent_of]
                    if plan.reset_form:
                        jump = jump - (S.to(f64) @ Et - cz)
                    S[:, n0:] = torch.where(fire[:, None], S[:, n0:] + jump.to(tdt), S[:, n0:])
                    updates += fire[:, None]
                    if L:
                        hist[step % L] = S
                    if trig == 2:
                        Wp = ew * yPy(S)
                        last_W = torch.where(fire, Wp, last_W)
                        psi = torch.where(fire, torch.full_like(psi, plan.psi2), psi)
                    s = step // plan.q - 1
                    if s < n_samples:
                        fired[:, s] = fire
                if step % rec_every == 0 or step == n_steps:
                    ri = step // rec_every if step % rec_every == 0 else n_steps // rec_every + 1
                    sq = sq_y(S)
                    a = alive.to(f64)
                    n_live = alive.sum()
                    rsum[ri] = (sq * a).sum()
                    mu = rsum[ri] / n_live.clamp(min=1)
                    rsq[ri] = ((sq - mu) ** 2 * a).sum()      # centred sum of squares M2
                    rn[ri] = n_live
    cpu = lambda t: t.cpu().numpy()  # noqa: E731
    return (cpu(S).astype(np.float64), cpu(alive), cpu(dstep), cpu(updates), cpu(fired),
            cpu(rsum), cpu(rsq), cpu(rn))
