"""Fleet scenarios: 1 to 1024 heterogeneous followers of several agent types, certified where Theorem 1 allows.

:func:`fleet_scenario` scales the paper's example (section IV) the way
:func:`petic_env.scenarios.generated.generated_scenario` does, with more freedom:

* **Agent types** (:data:`AGENT_TYPES`). Every type moves along a subset of the
  axes ``x, y, z`` of the common virtual space of dimension :math:`m = 6`, ordered
  :math:`y_i = [\\eta_x, \\eta_y, \\eta_z, v_x, v_y, v_z]` (``docs/conventions.md``):
  ``uav`` (all three axes, :math:`n_i = 6`), ``ugv`` (``x, y``, :math:`n_i = 4`,
  the printed :math:`\\Xi_i, \\Phi_i, \\Theta_i`) and ``rail`` (a rail-guided cart
  along ``x``, :math:`n_i = 2`). For a type with axes :math:`S` the maps are the
  selections

  .. math:: \\Theta_i = \\Xi_i = E_S^T, \\qquad \\Phi_i = E_S, \\qquad \\Theta_i\\Phi_i = I_{n_i}
            \\quad \\text{(eq. (04), Assumption 4)},

  with :math:`E_S` the :math:`6 \\times n_i` columns of :math:`I_6` of the positions and
  velocities of :math:`S`. Per axis the drift and diffusion are 2x2 blocks drawn around
  the printed ones exactly as in ``generated.py``,

  .. math:: C_i^{(a)} = \\begin{bmatrix} 0 & 1 \\\\ c_\\eta & c_v \\end{bmatrix},\\quad
            D_i^{(a)} = s\\begin{bmatrix} 0 & d_1 \\\\ d_2 & d_2 \\end{bmatrix},\\quad
            c_\\eta \\sim U(-0.9, 0.6),\\ c_v \\sim U(0.01, 0.9),\\ d_1 \\sim U(1.5, 1.9),\\ d_2 \\sim U(0.5, 1.6)

  (eq. (02), :math:`s` = ``diffusion_scale``), with a sine nonlinearity from each position
  to its velocity (amplitude :math:`U(0.4, 0.8)`, frequency :math:`U(0.2, 1.0)`, Assumption 3)
  and the energy power :math:`\\beta_i` of the type (Assumption 1, :math:`\\tau_i(t) = \\tau + \\beta_i t`).
* **Mix.** Each follower's type is an independent draw from the normalised weights ``mix``
  (default :data:`DEFAULT_MIX`), so over :math:`N` followers the count of a type with share
  :math:`q` is binomial :math:`B(N, q)`.
* **Graph.** ``ring_chords``: the bidirectional ring plus :math:`\\mathrm{round}(N(d - 2)/2)`
  distinct random chords (mean degree :math:`d`), drawn by rejection in :math:`O(Nd)`, never
  :math:`O(N^2)`; it is connected by construction. ``random_geometric``: :math:`N` points in
  the unit square joined within the radius :math:`r = \\sqrt{d/(\\pi N)}` (expected degree
  :math:`d` away from the border, found with a k-d tree); each component is then joined to the
  rest by its shortest edge, so it is connected too. Edges are undirected with weight 1, so
  :math:`\\mathcal L + B` is symmetric.
* **Pinning.** The leader is heard (:math:`\\bar b_i = 1`) by
  :math:`\\max(1, \\mathrm{round}(\\text{pinned\\_fraction}\\cdot N))` followers drawn without
  replacement; :func:`petic_env.theory.unreachable_followers` then checks that the leader
  reaches every follower (a spanning tree rooted at the leader, needed by Theorems 1-2).
* **Controllers.** ``bench``: the printed PETIC constants of the example with the uniform gain
  :math:`k = -\\kappa/\\lambda_{\\max}(\\mathcal L + B)` (as ``generated.py``). ``certified``
  (with ``certify=True``, where it exists): the same :math:`\\alpha, \\tau, \\Delta, \\psi_1, \\psi_2`,
  one gain for all and :math:`P = pI`, from :func:`petic_env.synthesis.synthesize_uniform`,
  which meets Theorem 1 as checked by :func:`petic_env.theory.analyse` (uniformly over the
  energy weights on :math:`[0, T]`). The unstructured :func:`petic_env.synthesis.synthesize`
  (differential evolution over :math:`2N` parameters with :math:`(mN)^3` eigenproblems)
  takes minutes at :math:`N = 8`; the structured one reduces Assumption 6 to a convex scalar
  search for :math:`p`, a scalar search for :math:`k` and eigenproblems on the per-coordinate
  blocks of :math:`(\\mathcal L + B)` on :math:`\\mathrm{range}(\\Phi)`. Whether it succeeds depends
  on the conditioning of the graph (:func:`certification_status` says why not): ``ring_chords``
  with the defaults is certified up to :math:`N = 512` (measured), ``random_geometric`` mostly not
  (at mean degree 4 its algebraic connectivity is low, so
  :math:`\\mathcal L + B` is ill conditioned); above :data:`CERTIFY_MAX_FOLLOWERS`
  it is not attempted.

Same arguments, same scenario: every draw comes from one
:func:`numpy.random.default_rng` seeded with ``seed``, in a fixed order (types, agents, graph,
pinning), and :func:`fleet_scenario` is cached (:func:`functools.lru_cache`); the returned
:class:`~petic_env.scenario.Scenario` is immutable.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from petic_env.errors import ConfigError, check_name
from petic_env.scenario import ControllerConfig, Follower, Scenario
from petic_env.scenarios import load_scenario
from petic_env.scenarios.generated import axis_dynamics
from petic_env.topology import consensus_matrix

__all__ = [
    "AGENT_TYPES",
    "DEFAULT_MIX",
    "FLEET_GRAPHS",
    "MAX_FOLLOWERS",
    "CERTIFY_MAX_FOLLOWERS",
    "AgentType",
    "certification_status",
    "fleet_graph",
    "fleet_scenario",
]

#: Graph families of :func:`fleet_scenario`.
FLEET_GRAPHS = ("ring_chords", "random_geometric")
#: Largest fleet (the adjacency is a dense ``(N, N)`` array in :class:`~petic_env.scenario.Scenario`).
MAX_FOLLOWERS = 1024
#: Largest fleet :func:`fleet_scenario` tries to certify: the check of Theorem 1 (:func:`petic_env.theory.analyse`,
#: one eigenproblem per virtual coordinate and sampling instant, dense :math:`(mN)^2` matrices) took about 30 s at
#: :math:`N = 256` and 210 s at :math:`N = 512` on one core here; larger fleets get ``bench`` only.
CERTIFY_MAX_FOLLOWERS = 512
#: Names of the axes of the virtual space, in the order of :math:`y_i` (positions, then velocities).
AXES = ("x", "y", "z")


@dataclass(frozen=True)
class AgentType:
    """One kind of follower: the axes it moves along in the virtual space (:math:`m = 6`).

    Attributes
    ----------
    name
        Type name, also the follower's ``kind`` and the prefix of its name.
    axes
        Indices into :data:`AXES` (``(0, 1)`` = ``x, y``); :math:`n_i = 2|\\text{axes}|`.
    power
        :math:`\\beta_i` of the energy model :math:`\\tau_i(t) = \\tau + \\beta_i t` (Assumption 1).
    description
        One line for the docs.
    """

    name: str
    axes: tuple[int, ...]
    power: float
    description: str

    @property
    def dim(self) -> int:
        """:math:`n_i = 2|\\text{axes}|` (a position and a velocity per axis)."""
        return 2 * len(self.axes)

    @property
    def theta(self) -> np.ndarray:
        """:math:`\\Theta_i = \\Xi_i = E_S^T`, ``(n_i, 6)``: the rows of :math:`I_6` of the positions then the velocities."""
        rows = list(self.axes) + [3 + a for a in self.axes]
        return np.eye(2 * len(AXES))[rows]

    @property
    def phi(self) -> np.ndarray:
        """:math:`\\Phi_i = \\Theta_i^T`, ``(6, n_i)``, so :math:`\\Theta_i\\Phi_i = I_{n_i}` (Assumption 4)."""
        return self.theta.T.copy()


#: The agent types of :func:`fleet_scenario` (``uav`` and ``ugv`` with the paper's powers).
AGENT_TYPES: Mapping[str, AgentType] = {
    "uav": AgentType("uav", (0, 1, 2), 0.005, "quadrotor UAV of the example, 3 axes, n_i = 6, Phi_i = I_6"),
    "ugv": AgentType("ugv", (0, 1), 0.0047, "ground vehicle of the example, axes x, y, n_i = 4 (printed Xi, Phi, "
                     "Theta)"),
    "rail": AgentType("rail", (0,), 0.0045, "rail-guided cart along x, n_i = 2, Phi_i selects x-position and "
                      "x-velocity"),
}

#: Default weights of the mix of agent types.
DEFAULT_MIX: Mapping[str, float] = {"uav": 0.4, "ugv": 0.4, "rail": 0.2}


# ---------------------------------------------------------------------- validation
def _check_int(value: object, field_name: str, lo: int, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ConfigError(field_name, f"expected an integer, got {value!r}")
    v = int(value)
    if v < lo or (hi is not None and v > hi):
        rng = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ConfigError(field_name, f"expected an integer {rng}, got {v}")
    return v


def _check_float(value: object, field_name: str, lo: float, hi: float | None = None, *,
                 lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigError(field_name, f"expected a number, got {value!r}")
    v = float(value)
    bad = not math.isfinite(v) or (v <= lo if lo_open else v < lo) or (hi is not None and v > hi)
    if bad:
        left = "(" if lo_open else "["
        right = f"{hi}]" if hi is not None else "inf)"
        raise ConfigError(field_name, f"expected a finite number in {left}{lo}, {right}, got {value!r}")
    return v


def _check_mix(mix: Mapping[str, float] | None) -> tuple[tuple[str, ...], np.ndarray]:
    """Type names (in :data:`AGENT_TYPES` order) and their probabilities."""
    if mix is None:
        mix = DEFAULT_MIX
    if not isinstance(mix, Mapping) or not mix:
        raise ConfigError("mix", f"expected a non-empty mapping of agent type -> weight, got {mix!r}")
    unknown = [k for k in mix if k not in AGENT_TYPES]
    if unknown:
        raise ConfigError("mix", f"unknown agent type(s) {unknown}; expected names from {list(AGENT_TYPES)}")
    for k, w in mix.items():
        _check_float(w, f"mix.{k}", 0.0)
    names = tuple(k for k in AGENT_TYPES if k in mix and float(mix[k]) > 0)
    if not names:
        raise ConfigError("mix", f"expected at least one positive weight, got {dict(mix)}")
    w = np.array([float(mix[k]) for k in names])
    return names, w / w.sum()


# ---------------------------------------------------------------------- graphs
def _ring_chords(N: int, degree: float, rng: np.random.Generator) -> list[tuple[int, int]]:
    edges: set[tuple[int, int]] = set()
    if N == 2:
        edges.add((0, 1))
    elif N >= 3:
        edges.update((min(i, (i + 1) % N), max(i, (i + 1) % N)) for i in range(N))
    total = N * (N - 1) // 2
    want = min(total, len(edges) + max(0, round(N * (degree - 2.0) / 2.0)))
    if want - len(edges) > (total - len(edges)) // 2:  # dense: draw from the list of free pairs
        free = [(i, j) for i in range(N) for j in range(i + 1, N) if (i, j) not in edges]
        pick = rng.choice(len(free), size=want - len(edges), replace=False)
        edges.update(free[int(k)] for k in np.sort(pick))
        return sorted(edges)
    while len(edges) < want:  # sparse: rejection, O(N degree) draws in expectation
        i, j = (int(v) for v in rng.integers(0, N, size=2))
        if i != j:
            edges.add((min(i, j), max(i, j)))
    return sorted(edges)


def _random_geometric(N: int, degree: float, rng: np.random.Generator) -> list[tuple[int, int]]:
    from scipy.spatial import cKDTree

    from petic_env.blocks import connected_components

    pts = rng.random((N, 2))
    r = math.sqrt(degree / (math.pi * N))
    edges = {(int(i), int(j)) for i, j in cKDTree(pts).query_pairs(r)}
    while N > 1:
        g = np.zeros((N, N), dtype=bool)
        for i, j in edges:
            g[i, j] = True
        n_comp, labels = connected_components(g)
        if n_comp == 1:
            break
        for comp in range(1, n_comp):  # join each component to the rest by its shortest edge
            inside = np.flatnonzero(labels == comp)
            outside = np.flatnonzero(labels != comp)
            d = np.linalg.norm(pts[inside, None, :] - pts[None, outside, :], axis=-1)
            a, b = np.unravel_index(int(np.argmin(d)), d.shape)
            i, j = int(inside[a]), int(outside[b])
            edges.add((min(i, j), max(i, j)))
    return sorted(edges)


def fleet_graph(n_followers: int, graph: str = "ring_chords", *, degree: float = 4.0,
                rng: np.random.Generator | None = None) -> np.ndarray:
    """Symmetric 0/1 adjacency ``(N, N)`` of a connected sparse graph (module docstring).

    Parameters
    ----------
    n_followers
        :math:`N`.
    graph
        ``ring_chords`` or ``random_geometric``.
    degree
        Mean degree :math:`d` (at most :math:`N - 1`); the graph has about :math:`Nd/2` edges.
    rng
        The generator (default ``numpy.random.default_rng(0)``).
    """
    N = _check_int(n_followers, "n_followers", 1, MAX_FOLLOWERS)
    if graph not in FLEET_GRAPHS:
        raise ConfigError("graph", f"expected one of {FLEET_GRAPHS}, got {graph!r}")
    lo = 2.0 if graph == "ring_chords" else 0.0
    d = _check_float(degree, "degree", lo, None, lo_open=graph != "ring_chords")
    rng = np.random.default_rng(0) if rng is None else rng
    edges = _ring_chords(N, d, rng) if graph == "ring_chords" else _random_geometric(N, d, rng)
    A = np.zeros((N, N))
    if edges:
        i, j = np.array(edges).T
        A[i, j] = A[j, i] = 1.0
    return A


# ---------------------------------------------------------------------- followers
def _follower(kind: AgentType, index: int, rng: np.random.Generator, diffusion_scale: float,
              leader_state: np.ndarray) -> Follower:
    axes = len(kind.axes)
    n = kind.dim
    C, Dm, nonlinearity, offset = axis_dynamics(rng, axes, diffusion_scale)
    Theta = kind.theta
    init = Theta @ leader_state + offset + rng.normal(0, 2.0, n)
    return Follower(name=f"{kind.name}_{index}", kind=kind.name, C=C, D=Dm, Xi=Theta.copy(), Phi=kind.phi,
                    Theta=Theta, offset=offset, initial_state=init,
                    nonlinearity=nonlinearity, power=kind.power)


# ---------------------------------------------------------------------- scenario
_STATUS: dict[str, str] = {}


def fleet_scenario(n_followers: int, *, seed: int = 0, mix: Mapping[str, float] | None = None,
                   graph: str = "ring_chords", degree: float = 4.0, pinned_fraction: float = 0.25,
                   diffusion_scale: float = 0.3, name: str | None = None, kappa: float = 0.5,
                   certify: bool = True) -> Scenario:
    """A fleet of ``n_followers`` heterogeneous followers (module docstring), same arguments same scenario.

    Parameters
    ----------
    n_followers
        :math:`N`, in ``[1, MAX_FOLLOWERS]``.
    seed
        Seed of the one :func:`numpy.random.default_rng` of every draw (an integer ``>= 0``).
    mix
        Agent type -> weight (:data:`AGENT_TYPES`; default :data:`DEFAULT_MIX`), normalised.
    graph, degree
        :data:`FLEET_GRAPHS` and the mean degree :math:`d` (``ring_chords``: :math:`d \\ge 2`).
    pinned_fraction
        Share of followers that hear the leader, in ``(0, 1]`` (at least one).
    diffusion_scale
        :math:`s \\ge 0` multiplying the diffusion blocks.
    name
        Scenario name (a safe name); default ``fleet_<N>_<graph>_s<seed>``.
    kappa
        Gain of ``bench``, :math:`k = -\\kappa/\\lambda_{\\max}(\\mathcal L + B)`, in ``(0, 2)``.
    certify
        Add the ``certified`` preset when :func:`petic_env.synthesis.synthesize_uniform` finds one
        (checked by :func:`petic_env.theory.analyse`); ``False`` skips the synthesis (``bench`` only).

    Returns
    -------
    Scenario
        With presets ``bench`` and, where Theorem 1 is met, ``certified``; see :func:`certification_status`.

    Raises
    ------
    ConfigError
        Naming the argument that is out of range (or ``graph`` when the leader cannot reach a follower).
    """
    N = _check_int(n_followers, "n_followers", 1, MAX_FOLLOWERS)
    s = _check_int(seed, "seed", 0)
    names, probs = _check_mix(mix)
    if graph not in FLEET_GRAPHS:
        raise ConfigError("graph", f"expected one of {FLEET_GRAPHS}, got {graph!r}")
    d = _check_float(degree, "degree", 2.0 if graph == "ring_chords" else 0.0, None,
                     lo_open=graph != "ring_chords")
    pf = _check_float(pinned_fraction, "pinned_fraction", 0.0, 1.0, lo_open=True)
    ds = _check_float(diffusion_scale, "diffusion_scale", 0.0)
    kp = _check_float(kappa, "kappa", 0.0, 2.0, lo_open=True)
    if name is not None:
        check_name(name, "name")
    if not isinstance(certify, bool):
        raise ConfigError("certify", f"expected True or False, got {certify!r}")
    return _fleet(N, s, tuple(zip(names, probs.tolist(), strict=True)), graph, d, pf, ds, name, kp, certify)


@lru_cache(maxsize=32)
def _fleet(N: int, seed: int, mix: tuple[tuple[str, float], ...], graph: str, degree: float, pinned: float,
           diffusion_scale: float, name: str | None, kappa: float, certify: bool) -> Scenario:
    base = load_scenario("uav_ugv")
    rng = np.random.default_rng(seed)
    kinds = [AGENT_TYPES[k] for k, _ in mix]
    draw = rng.choice(len(kinds), size=N, p=np.array([p for _, p in mix]))
    followers = tuple(_follower(kinds[int(t)], i, rng, diffusion_scale, base.leader.initial_state)
                      for i, t in enumerate(draw))
    A = fleet_graph(N, graph, degree=degree, rng=rng)
    pin = np.zeros(N)
    pin[rng.choice(N, size=max(1, round(pinned * N)), replace=False)] = 1.0
    H = consensus_matrix(A, pin)
    printed = base.controller("petic")
    lam_max = float(np.linalg.eigvalsh(0.5 * (H + H.T))[-1])
    bench = printed.replace(gains=np.full(N, -kappa / lam_max), trigger_weight=float(printed.trigger_weight),
                            name="bench")
    counts = {k.name: int(np.sum(draw == t)) for t, k in enumerate(kinds)}
    label = name or f"fleet_{N}_{graph}_s{seed}"
    sc = Scenario(leader=base.leader, followers=followers, adjacency=A, pinning=pin, noise="shared", dt=base.dt,
                  horizon=base.horizon, controllers={"bench": bench}, name=label,
                  description=(f"{N} heterogeneous followers ({', '.join(f'{v} {k}' for k, v in counts.items())}) "
                               f"on a {graph} graph of mean degree {degree:g}, {int(pin.sum())} pinned, seed {seed}"))
    from petic_env.theory import unreachable_followers

    lost = unreachable_followers(sc)
    if lost:  # cannot happen for the connected graphs above; kept as the check the theorems need
        raise ConfigError("graph", f"the leader does not reach followers {lost} (no spanning tree rooted at the "
                          "leader)")
    if not certify:
        _STATUS[label] = ("not certified (not attempted): fleet_scenario(..., certify=False) builds the bench "
                          "preset only")
        return sc
    cert, status = _certify(sc)
    _STATUS[label] = status
    if cert is None:
        return sc
    return sc.replace(controllers={"bench": bench, "certified": cert})


def _certify(sc: Scenario) -> tuple[ControllerConfig | None, str]:
    from petic_env.synthesis import synthesize_uniform

    N, m = sc.num_followers, sc.virtual_dim
    if sc.energy_model != "linear":
        return None, "not certified: Theorem 1 needs energy_model='linear' (Assumption 1)"
    if N > CERTIFY_MAX_FOLLOWERS:
        return None, (f"not certified (not attempted): N = {N} > CERTIFY_MAX_FOLLOWERS = {CERTIFY_MAX_FOLLOWERS}; "
                      f"checking Theorem 1 needs (N m)^2 = {(N * m) ** 2:,} dense entries per matrix and one "
                      "eigenproblem per virtual coordinate and sampling instant (about 210 s at N = 512 on one "
                      "core); petic_env.synthesis.synthesize_uniform(scenario) runs it anyway")
    res = synthesize_uniform(sc, "petic", base="bench", name="certified")
    if res.controller is None:
        return None, (f"not certified: {res.explanation}. Theorem 1 on range(Phi) (dimension "
                      f"{sum(sc.follower_dims)}, N m = {N * m}) with a uniform gain and P = pI; the unstructured "
                      "petic_env.synthesis.synthesize (per-follower gains, full P: 2N parameters, (N m)^3 "
                      "eigenproblems and an LMI of size N m) may do better for a few followers but takes minutes "
                      "already at N = 8; a better conditioned graph (larger degree or pinned_fraction) helps")
    q = res.report.quantities
    return res.controller, (f"certified: Theorem 1 holds (petic_env.theory.analyse) with k = {res.stages['k']:.6g} "
                            f"for every follower, P = {float(res.controller.trigger_weight):.6g} I_{N * m}, "
                            f"lambda = {q['lambda']:.4g}, gamma_bar uniform on [0, {q['T']:g}] s = "
                            f"{q['gamma_bar uniform on [0,T]']:.4g}, gamma = {res.controller.decay_rate:.4g}")


def certification_status(scenario: Scenario) -> str:
    """Whether ``scenario`` has a Theorem 1 certificate (a ``certified`` preset that meets it), and why not.

    For a scenario built by :func:`fleet_scenario` in this process, the outcome recorded then;
    otherwise :func:`petic_env.theory.analyse` of its ``certified`` preset or, without one, the
    outcome of :func:`petic_env.synthesis.synthesize_uniform` on its ``bench`` preset. The text
    starts with ``certified`` or ``not certified``.
    """
    has = "certified" in scenario.controllers
    known = _STATUS.get(scenario.name)
    if known is not None and known.startswith("certified") == has:
        return known
    if has:
        from petic_env.theory import analyse

        rep = analyse(scenario, "certified")
        if rep.certified:
            return (f"certified: Theorem 1 holds (petic_env.theory.analyse), gamma_bar uniform on [0, "
                    f"{rep.quantities['T']:g}] s = {rep.quantities['gamma_bar uniform on [0,T]']:.4g}")
        failed = [k for k, v in rep.assumptions.items() if not v and k != "Assumption 2"]
        return f"not certified: the 'certified' preset fails {failed}; {' '.join(rep.notes)}"
    if "bench" not in scenario.controllers:
        return "not certified: the scenario has neither a 'certified' nor a 'bench' preset to start from"
    status = _certify(scenario)[1]
    if status.startswith("certified"):
        return ("not certified: the scenario has no 'certified' preset; synthesize_uniform finds one "
                f"(fleet_scenario(..., certify=True) adds it): {status}")
    return status
