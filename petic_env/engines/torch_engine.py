"""The torch engine of :func:`petic_env.simulate.simulate` (``engine="torch"``, ``device=...``).

The dense formulation of :class:`~petic_env.engines.plan.KernelPlan` (``(B, D)`` products) as torch
tensors, so it runs on any torch device (a GPU route); every formula is a law of
:mod:`petic_env.laws`, called on tensors (the laws' primitives dispatch to torch). The increments are
:func:`simulate`'s stream, drawn on the CPU and moved to the device, so results equal the other
engines' to round-off (``tests/test_engines.py``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from petic_env.dynamics import draw_phases
from petic_env.engines.fast import BlockOutput, _scheme_name, n_record
from petic_env.engines.noise import block_steps, noise_blocks
from petic_env.engines.plan import KernelPlan
from petic_env.errors import ConfigError
from petic_env.laws import impulse as impulse_law
from petic_env.laws import nonlinearity as nl_law
from petic_env.laws import sde
from petic_env.laws import topology as energy_law
from petic_env.laws import trigger as trigger_law
from petic_env.laws.registry import TORCH_IMPLEMENTS, check_implements

__all__ = ["IMPLEMENTS", "run_torch"]

#: What this engine implements, per registry: :data:`petic_env.laws.registry.TORCH_IMPLEMENTS` (the table of
#: every engine's declaration), checked by :func:`run_torch` before any step (and before torch is imported).
IMPLEMENTS: dict[str, frozenset[str]] = TORCH_IMPLEMENTS


def run_torch(plan: KernelPlan, rng: np.random.Generator, B: int, n_steps: int, *, rule: str,  # noqa: C901
              scheme: str | None = None, milstein: bool | None = None,
              rec_every: int, bound: float, keep: int, device: str | None = None, block: int | None = None,
              progress: Callable[[int], None] | None = None) -> BlockOutput:
    """Run ``B`` paths for ``n_steps`` steps on ``device`` (default ``cpu``); the increments in blocks of
    ``block`` steps (default: about 4 MB, :func:`~petic_env.engines.noise.block_steps`). ``progress(steps)``
    is called after each block with the steps it advanced (every path). ``scheme`` or ``milstein`` as in
    :func:`~petic_env.engines.fast.run_fast`.

    Raises
    ------
    UnimplementedVariant
        For a variant this engine does not implement (:data:`IMPLEMENTS`), before any step (and before torch
        is imported).
    """
    scheme = _scheme_name(scheme, milstein)
    check_implements("torch", IMPLEMENTS, nonlinearity=plan.kinds, trigger=rule, impulse_form=plan.impulse_form,
                     scheme=scheme, **(plan.features or {}))
    milstein = sde.scheme_code(scheme) == sde.SCHEME_CODES["milstein"]
    try:
        import torch
    except ImportError:  # pragma: no cover
        raise ConfigError("engine", "engine 'torch' needs torch installed (pip install torch)") from None
    dev = torch.device(device or "cpu")
    f64 = torch.float64

    def T(a, dtype=f64):  # noqa: ANN001, ANN202
        return torch.as_tensor(np.array(a), dtype=dtype, device=dev)

    sm = plan.model
    D, N, n0 = plan.D, plan.N, sm.n0
    A, G, G2 = T(plan.A.T), T(plan.G.T), T(plan.G2.T)
    t_in, t_out, t_amp, t_rate, t_code = plan.terms
    groups = [(nl_law.ELEMENTWISE[c].name, torch.as_tensor(t_in[t_code == c], device=dev),
               torch.as_tensor(t_out[t_code == c], device=dev), T(t_amp[t_code == c]), T(t_rate[t_code == c]))
              for c in np.unique(t_code)]
    Yt, yc, Mt, mc = T(plan.Y.T), T(plan.yc), T(plan.M.T), T(plan.mc)
    Et, cz = T(plan.E.T), T(plan.c)
    P = T(plan.P)
    agent_of = torch.as_tensor(plan.agent_of, device=dev)
    gains, power = T(plan.gains), T(plan.power)
    idx = torch.as_tensor(plan.noise_index, device=dev)
    n_mult, n_add = plan.n_mult, plan.n_add
    li = plan.leader_input
    phase = draw_phases(li, rng, B)                                  # (B, K), before any increment
    if n_add:
        Gadd = T(plan.Gadd.T)                                         # (n_add, D)
    if li is not None:
        phase_t, in_map = T(phase), T(plan.input_map.T)              # (B, K), (n0, D)
        in_amp, in_freq = T(li.amplitude), T(li.frequency)
        in_onehot = T(np.eye(n0)[np.asarray(li.rows)])               # (K, n0): sinusoid k on row r_k
    S = T(sm.initial_state).expand(B, D).clone()
    alive = torch.ones(B, dtype=torch.bool, device=dev)
    dstep = torch.full((B,), -1, dtype=torch.int64, device=dev)
    L = plan.hist_len
    hist = S.unsqueeze(0).repeat(L, 1, 1) if L else None
    updates = torch.zeros((B, N), dtype=torch.int64, device=dev)
    n_fired = torch.zeros(B, dtype=torch.int64, device=dev)
    y0 = sm.initial_state @ plan.Y.T - plan.yc
    W0, psi0 = trigger_law.initial_reference(y0 @ plan.P @ y0, plan.gamma, plan.psi1)  # eq. (007)
    last_W = torch.full((B,), float(W0), dtype=f64, device=dev)
    psi = torch.full((B,), float(psi0), dtype=f64, device=dev)
    K = min(int(keep), B)
    n_samples = n_steps // plan.q
    fired_keep = torch.zeros((K, n_samples), dtype=torch.bool, device=dev)
    n_rec = n_record(n_steps, rec_every)
    rsum = torch.zeros(n_rec, dtype=f64, device=dev)
    rM2 = torch.zeros(n_rec, dtype=f64, device=dev)
    rn = torch.zeros(n_rec, dtype=torch.int64, device=dev)
    traj = torch.zeros((K, n_rec, D), dtype=f64, device=dev)
    traj[:, 0] = S[:K]
    rn[0] = B  # t = 0: identical paths, variance 0
    rsum[0] = B * float(plan.virtual_sq(sm.initial_state[None])[0])
    code = trigger_law.rule_code(rule)
    dt, sqrt_dt = plan.dt, float(np.sqrt(plan.dt))

    def yPy(X):  # noqa: ANN001, ANN202
        y = X @ Yt - yc
        return torch.einsum("bk,kl,bl->b", y, P, y)

    step = 0
    if block is None:
        block = block_steps(B, sm.n_noise, n_steps)
    with torch.no_grad():
        for dWb in noise_blocks(rng, B, sm.n_noise, n_steps, block):
            dWb = torch.as_tensor(dWb, device=dev)
            for kk in range(dWb.shape[0]):
                step += 1
                w = dWb[kk].T * sqrt_dt                                    # (B, n_noise)
                wc = w[:, idx] if n_mult > 1 else w[:, :1]
                drift = S @ A
                for name, ins, outs, amp, rate in groups:
                    drift[:, outs] += nl_law.term(name, S[:, ins], amp, rate)
                if milstein:
                    new = sde.milstein(S, drift, S @ G, S @ G2, wc, dt)
                else:
                    new = sde.euler_maruyama(S, drift, S @ G, wc, dt)
                if n_add or li is not None:  # the exogenous terms (additive noise, leader input at t_k)
                    b = ((sde.sinusoid(in_amp, in_freq, phase_t, (step - 1) * dt) @ in_onehot) @ in_map
                         if li is not None else 0.0)
                    new = sde.exogenous(new, b, w[:, n_mult:] @ Gadd if n_add else 0.0, dt)
                ok = alive & sde.within_bound(new, bound).all(dim=1)
                newly = alive & ~ok
                dstep = torch.where(newly, torch.full_like(dstep, step), dstep)
                alive = alive & ok
                S = torch.where(ok[:, None], new, S)
                if L:
                    hist[step % L] = torch.where(ok[:, None], S, hist[step % L])
                if code != trigger_law.rule_code("none") and step % plan.q == 0:
                    tm = step * plan.dt
                    W = trigger_law.lyapunov_W(yPy(S), plan.gamma, tm)
                    fire = alive & trigger_law.fires(code, W, psi, last_W, 1.0, plan.eps)
                    if L:
                        sl0, sl1 = impulse_law.delay_slots(step, plan.lag_int, L)
                        Sd = impulse_law.delayed_state(hist[sl0], hist[sl1], plan.lag_frac)
                    else:
                        Sd = S
                    tau = energy_law.energy_consumption(tm, plan.offset, power, updates.to(f64), plan.update_cost)  # an int
                    # tensor times a float would be float32 in torch
                    scale = impulse_law.impulse_scale(gains, energy_law.energy_weight(plan.alpha, tau))  # (B, N)
                    jump = impulse_law.impulse_jump(Sd @ Mt - mc, scale[:, agent_of], S @ Et - cz, plan.form)
                    S[:, n0:] = torch.where(fire[:, None], S[:, n0:] + jump, S[:, n0:])
                    updates += fire[:, None]
                    n_fired += fire
                    if L:
                        hist[step % L] = S
                    if code == trigger_law.rule_code("petm"):
                        last_W, psi = trigger_law.reference_after_event(
                            fire, trigger_law.lyapunov_W(yPy(S), plan.gamma, tm), torch.full_like(psi, plan.psi2),
                            last_W, psi)
                    s = step // plan.q - 1
                    if s < n_samples:
                        fired_keep[:, s] = fire[:K]
                if step % rec_every == 0 or step == n_steps:
                    ri = step // rec_every if step % rec_every == 0 else n_steps // rec_every + 1
                    y = S @ Yt - yc
                    sq = (y * y).sum(dim=1)
                    a = alive.to(f64)
                    n_live = alive.sum()
                    rsum[ri] = (sq * a).sum()
                    mu = rsum[ri] / n_live.clamp(min=1)
                    rM2[ri] = ((sq - mu) ** 2 * a).sum()      # centred sum of squares M2
                    rn[ri] = n_live
                    traj[:, ri] = S[:K]
            if progress is not None:
                progress(dWb.shape[0])
    cpu = lambda t: t.cpu().numpy()  # noqa: E731
    return BlockOutput(alive=cpu(alive), dstep=cpu(dstep), updates=cpu(updates), n_fired=cpu(n_fired),
                       fired_keep=cpu(fired_keep), rsum=cpu(rsum), rM2=cpu(rM2), rn=cpu(rn), traj=cpu(traj))
