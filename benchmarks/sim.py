"""Simulation contenders: the same SDE (UAV-UGV, dt = 0.003, T = 5 s, Euler-Maruyama) with fixed-period
impulses every Delta = 0.009, each returning the final states and E|y|^2 at the sampling instants.

The printed PETIC gains diverge under fixed-period impulses (docs/conventions.md), so every contender
uses the printed constants with the stabilising uniform gain k_i = -0.2 (``bench_controller``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

import petic_env as pe
from petic_env.engines.plan import KernelPlan
from petic_env.laws.sde import horizon_steps

__all__ = ["Problem", "bench_controller", "contenders", "problem"]

BENCH_GAIN = -0.2


def bench_controller(scenario):  # noqa: ANN001, ANN201
    return scenario.controller("petic").replace(gains=np.full(scenario.num_followers, BENCH_GAIN), name="bench")


@dataclass
class Problem:
    scenario: object
    controller: object
    plan: KernelPlan
    n_steps: int
    q: int

    @property
    def D(self) -> int:
        return self.plan.D

    def scale(self, t: float) -> np.ndarray:
        """``k_i e^{-alpha tau_i(t)}`` per error coordinate."""
        p = self.plan
        return (p.gains * np.exp(-p.alpha * (p.offset + p.power * t)))[p.agent_of]


def problem(scenario=None, horizon: float = 5.0) -> Problem:  # noqa: ANN001
    sc = scenario or pe.load_scenario("uav_ugv")
    c = bench_controller(sc) if "bench" not in sc.controllers else sc.controller("bench")
    plan = KernelPlan.build(sc, c)
    return Problem(sc, c, plan, horizon_steps(horizon, sc.dt), plan.q)


# ---------------------------------------------------------------------- contenders
def run_project(pb: Problem, B: int, seed: int, engine: str = "fast", **kw) -> np.ndarray:  # noqa: ANN003
    r = pe.simulate(pb.scenario, pb.controller, trigger="periodic", paths=B, seed=seed, engine=engine,
                    horizon=pb.n_steps * pb.scenario.dt, record_every=pb.q, keep_paths=1, **kw)
    return r.mean_square


def run_plain_numpy(pb: Problem, B: int, seed: int) -> np.ndarray:
    """Plain batched numpy Euler-Maruyama: one dense (B, D) x (D, D) product per drift and diffusion per step."""
    p = pb.plan
    sm = p.model
    AT, GT, MT = p.A.T.copy(), p.G.T.copy(), p.M.T.copy()
    si, so, sa, sf = p.terms[:4]  # the scenario's terms are all sines
    rng = np.random.default_rng(seed)
    S = np.array(np.broadcast_to(sm.initial_state, (B, pb.D)))
    dt, sq = p.dt, math.sqrt(p.dt)
    ms = []
    for k in range(1, pb.n_steps + 1):
        dW = rng.standard_normal((B, 1)) * sq
        drift = S @ AT
        drift[:, so] += sa * np.sin(sf * S[:, si])
        S = S + drift * dt + (S @ GT) * dW
        if k % pb.q == 0:
            S[:, sm.n0:] += (S @ MT - p.mc) * pb.scale(k * dt)
            y = S @ p.Y.T - p.yc
            ms.append(np.einsum("bk,bk->b", y, y).mean())
    return np.asarray(ms)


def run_per_path(pb: Problem, B: int, seed: int) -> np.ndarray:
    """A per-path Python/numpy loop, as the paper's MATLAB script does: one path at a time, one step at a time."""
    p = pb.plan
    sm = p.model
    A, G, M = p.A, p.G, p.M
    si, so, sa, sf = p.terms[:4]  # the scenario's terms are all sines
    rng = np.random.default_rng(seed)
    dt, sq = p.dt, math.sqrt(p.dt)
    scales = [pb.scale(k * dt) for k in range(0, pb.n_steps + 1)]
    acc = np.zeros(pb.n_steps // pb.q)
    for _ in range(B):
        s = sm.initial_state.copy()
        for k in range(1, pb.n_steps + 1):
            dw = rng.standard_normal() * sq
            f = A @ s
            f[so] += sa * np.sin(sf * s[si])
            s = s + f * dt + (G @ s) * dw
            if k % pb.q == 0:
                s[sm.n0:] += (M @ s - p.mc) * scales[k]
                y = p.Y @ s - p.yc
                acc[k // pb.q - 1] += y @ y
    return acc / B


def run_torchsde(pb: Problem, B: int, seed: int) -> np.ndarray:
    """torchsde ``sdeint`` (Euler, batched, scalar noise), restarted between sampling instants for the impulses."""
    import torch
    import torchsde

    p = pb.plan
    sm = p.model
    AT = torch.tensor(p.A.T)
    GT = torch.tensor(p.G.T)
    MT = torch.tensor(p.M.T)
    mc = torch.tensor(p.mc)
    si, so = torch.tensor(p.terms[0]), torch.tensor(p.terms[1])  # the scenario's terms are all sines
    sa, sf = torch.tensor(p.terms[2]), torch.tensor(p.terms[3])
    Yt, yc = torch.tensor(p.Y.T), torch.tensor(p.yc)

    class SDE(torch.nn.Module):
        noise_type = "scalar"
        sde_type = "ito"

        def f(self, t, y):  # noqa: ANN001, ANN202
            d = y @ AT
            d[:, so] += sa * torch.sin(sf * y[:, si])
            return d

        def g(self, t, y):  # noqa: ANN001, ANN202
            return (y @ GT).unsqueeze(-1)

    sde = SDE()
    torch.manual_seed(seed)
    y = torch.tensor(sm.initial_state).expand(B, pb.D).clone()
    dt = p.dt
    ms = []
    k = 0
    with torch.no_grad():
        while k < pb.n_steps:
            n = min(pb.q, pb.n_steps - k)
            ts = torch.tensor([k * dt, (k + n) * dt], dtype=torch.float64)
            y = torchsde.sdeint(sde, y, ts, method="euler", dt=dt)[-1]
            k += n
            if k % pb.q == 0:
                y[:, sm.n0:] += (y @ MT - mc) * torch.tensor(pb.scale(k * dt))
                yy = y @ Yt - yc
                ms.append(float((yy * yy).sum(dim=1).mean()))
    return np.asarray(ms)


def run_sdeint(pb: Problem, B: int, seed: int) -> np.ndarray:
    """The ``sdeint`` package's ``itoEuler``, one path at a time, restarted between sampling instants."""
    import sdeint

    p = pb.plan
    sm = p.model
    A, G, M = p.A, p.G, p.M
    si, so, sa, sf = p.terms[:4]  # the scenario's terms are all sines
    rng = np.random.default_rng(seed)
    dt = p.dt

    def f(s, t):  # noqa: ANN001, ANN202
        d = A @ s
        d[so] += sa * np.sin(sf * s[si])
        return d

    def g(s, t):  # noqa: ANN001, ANN202
        return (G @ s)[:, None]

    acc = np.zeros(pb.n_steps // pb.q)
    for _ in range(B):
        s = sm.initial_state.copy()
        k = 0
        while k < pb.n_steps:
            n = min(pb.q, pb.n_steps - k)
            tspan = np.arange(n + 1) * dt + k * dt
            dW = rng.standard_normal((n, 1)) * math.sqrt(dt)
            s = sdeint.itoEuler(f, g, s, tspan, dW=dW)[-1].copy()
            k += n
            if k % pb.q == 0:
                s[sm.n0:] += (M @ s - p.mc) * pb.scale(k * dt)
                y = p.Y @ s - p.yc
                acc[k // pb.q - 1] += y @ y
    return acc / B


def contenders() -> dict[str, tuple]:
    """name -> (function, keyword arguments, max paths per call (None: all))."""
    return {
        "petic simulate(), fast engine (numba)": (run_project, {"engine": "fast"}, None),
        "petic simulate(), torch engine (cpu)": (run_project, {"engine": "torch", "device": "cpu"}, None),
        "petic simulate(), reference engine (numpy)": (run_project, {"engine": "reference"}, None),
        "plain batched numpy EM (dense matmul)": (run_plain_numpy, {}, None),
        "torchsde sdeint (Euler, batched)": (run_torchsde, {}, None),
        "per-path numpy loop (MATLAB-style)": (run_per_path, {}, 20),
        "sdeint itoEuler (per path)": (run_sdeint, {}, 100),
    }
