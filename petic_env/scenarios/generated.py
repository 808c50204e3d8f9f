"""A generated family of UAV-UGV scenarios with ``N`` heterogeneous followers (for scaling studies).

:func:`generated_scenario` keeps the structure of the paper's example
(section IV) and scales it: the leader UAV of ``uav_ugv``; followers
alternate between UAVs (``n_i = 6``, 3 axes) and UGVs (``n_i = 4``, 2 axes),
each with its own per-axis 2x2 drift and diffusion blocks drawn around the
printed values, a sine nonlinearity from positions to velocities, the
printed :math:`\\Xi_i, \\Phi_i, \\Theta_i` and energy powers; ``m = 6``. The
graph is a bidirectional ring or a connected random graph (ring plus random
chords), with the leader pinned to every ``pin_every``-th follower. The
``bench`` controller uses the printed PETIC constants with a uniform gain
:math:`k = -\\kappa/\\lambda_{max}(\\mathcal{L}+B)`, so fixed-period impulses
contract the consensus error.
"""

from __future__ import annotations

import numpy as np

from petic_env.errors import ConfigError
from petic_env.nonlinearity import Nonlinearity
from petic_env.scenario import Follower, Scenario, axis_blocks_to_matrix
from petic_env.scenarios import load_scenario
from petic_env.topology import consensus_matrix

__all__ = ["GRAPHS", "axis_dynamics", "generated_scenario"]

GRAPHS = ("ring", "random")
_UGV_SELECT = np.array([[1, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0], [0, 0, 0, 1, 0, 0], [0, 0, 0, 0, 1, 0]], float)


def _graph(N: int, graph: str, rng: np.random.Generator, degree: float) -> np.ndarray:
    A = np.zeros((N, N))
    if N > 1:
        for i in range(N):
            A[i, (i + 1) % N] = A[(i + 1) % N, i] = 1.0
    if graph == "random" and N > 3:
        p = min(1.0, max(0.0, (degree - 2.0) / (N - 3)))
        extra = np.triu(rng.random((N, N)) < p, k=2)
        A = np.maximum(A, (extra | extra.T).astype(float))
    np.fill_diagonal(A, 0.0)
    return A


def axis_dynamics(rng: np.random.Generator, axes: int, diffusion_scale: float
                  ) -> tuple[np.ndarray, np.ndarray, Nonlinearity, np.ndarray]:
    """One follower's drawn dynamics, ``axes`` position/velocity axes (:math:`n_i = 2\\,\\text{axes}`), in this
    order from ``rng``: per axis the drift block :math:`[[0, 1], [c_\\eta, c_v]]`, the diffusion block
    :math:`[[0, d_t], [d_b, d_b]]` (times ``diffusion_scale``) around the printed values of eq. (02), the sine
    nonlinearity from positions to velocities (amplitude, frequency), and the formation offset (positions in
    [-3, 3], velocities 0). Returns ``(C_i, D_i, f_xi, offset)``; shared by :func:`generated_scenario` and
    :func:`petic_env.scenarios.fleet.fleet_scenario`."""
    n = 2 * axes
    c_eta = rng.uniform(-0.9, 0.6, axes)
    c_v = rng.uniform(0.01, 0.9, axes)
    d_top = rng.uniform(1.5, 1.9, axes) * diffusion_scale
    d_bot = rng.uniform(0.5, 1.6, axes) * diffusion_scale
    C = axis_blocks_to_matrix([[[0, 1], [c_eta[a], c_v[a]]] for a in range(axes)])
    Dm = axis_blocks_to_matrix([[[0, d_top[a]], [d_bot[a], d_bot[a]]] for a in range(axes)])
    amp = rng.uniform(0.4, 0.8, axes)
    freq = rng.uniform(0.2, 1.0, axes)
    offset = np.concatenate([rng.uniform(-3, 3, axes), np.zeros(axes)])
    nonlinearity = Nonlinearity(kind="sine", amplitude=tuple(amp), frequency=tuple(freq),
                                inputs=tuple(range(axes)), outputs=tuple(range(axes, n)))
    return C, Dm, nonlinearity, offset


def generated_scenario(n_agents: int, graph: str = "ring", *, seed: int = 0, degree: float = 4.0,
                       pin_every: int = 4, diffusion_scale: float = 0.3, kappa: float = 0.5) -> Scenario:
    """Scenario with ``n_agents`` followers (UAV, UGV, UAV, ...) on a ``ring`` or ``random`` graph.

    Parameters
    ----------
    degree
        Mean degree of the ``random`` graph (the ring gives 2).
    diffusion_scale
        Scale of the diffusion blocks relative to the printed ones.
    kappa
        Gain of the ``bench`` controller, :math:`k = -\\kappa/\\lambda_{max}(\\mathcal{L}+B)`.
    """
    if not isinstance(n_agents, int | np.integer) or n_agents < 1:
        raise ConfigError("n_agents", f"expected a positive integer, got {n_agents!r}")
    if graph not in GRAPHS:
        raise ConfigError("graph", f"expected one of {GRAPHS}, got {graph!r}")
    base = load_scenario("uav_ugv")
    rng = np.random.default_rng(seed)
    followers = []
    for i in range(int(n_agents)):
        uav = i % 2 == 0
        axes = 3 if uav else 2
        C, Dm, nonlinearity, offset = axis_dynamics(rng, axes, diffusion_scale)
        x0 = base.leader.initial_state
        if uav:
            Xi = Phi = Theta = np.eye(6)
            init = x0 + offset + rng.normal(0, 2.0, 6)
        else:
            Xi = Theta = _UGV_SELECT
            Phi = _UGV_SELECT.T
            init = _UGV_SELECT @ x0 + offset + rng.normal(0, 2.0, 4)
        followers.append(Follower(
            name=f"{'uav' if uav else 'ugv'}_{i}", kind="uav" if uav else "ugv", C=C, D=Dm, Xi=Xi, Phi=Phi,
            Theta=Theta, offset=offset, initial_state=init,
            nonlinearity=nonlinearity, power=0.005 if uav else 0.0047))
    N = len(followers)
    A = _graph(N, graph, rng, degree)
    pin = np.zeros(N)
    pin[::max(1, int(pin_every))] = 1.0
    H = consensus_matrix(A, pin)
    lam = float(np.max(np.abs(np.linalg.eigvals(H))))
    printed = base.controller("petic")
    bench = printed.replace(gains=np.full(N, -kappa / lam), trigger_weight=float(printed.trigger_weight),
                            name="bench")
    return Scenario(leader=base.leader, followers=tuple(followers), adjacency=A, pinning=pin,
                    noise="shared", dt=base.dt, horizon=base.horizon, controllers={"bench": bench},
                    name=f"generated_{graph}_{N}",
                    description=f"{N} heterogeneous followers (UAV/UGV alternating) on a {graph} graph, seed {seed}")


