"""Lossy channels and time-varying graphs as batched, seeded processes (issue 23, ``docs/channels-and-graphs.md``).

Three frozen, validated configurations over the laws of :mod:`petic_env.laws.channel` and
:mod:`petic_env.laws.graph`, for an env step to call once per sampling period:

* :class:`LossyChannel` -- per-link Bernoulli packet loss of the messages a firing follower receives;
* :class:`MarkovSwitching` -- ``K`` graphs switched by a Markov chain once per period, with its batched state
  :class:`SwitchingState` (``(B,)`` graph index);
* :class:`ProximityGraph` -- edges present within a radius of the agents' positions.

Generators: every random method takes ``rngs``, either one :class:`numpy.random.Generator` for the whole batch
or a sequence of ``B`` generators, one per env; with one per env, env ``b`` draws from ``rngs[b]`` only, so a
batch equals its envs run alone with generators seeded alike. Give these processes their own generators (for
example a child of each env's seed, ``SeedSequence(seed).spawn(2)[1]``), not the noise stream, so that turning
loss or switching on leaves the Wiener increments unchanged. No method touches numpy's global generator.

Sketch of an env step, per sampling period ``s`` (``fire`` ``(B, N)`` from the trigger; draws in this order:
the switch, then the channel)::

    state.step(rngs)                                               # (B,) graph index of period s
    A, b = state.graphs()                                          # (B, N, N), (B, N)
    links, leader = channel.draw(rngs, fire, A, b)                 # delivered messages of the firing followers
    H = channel.consensus_matrices(links, leader, A, b)            # (B, N, N), zero rows where no fire
    u = space.from_virtual(consensus_bracket_batched(y_hat, H))    # Theta_i e_i, then the jump (00)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from petic_env.errors import ConfigError, as_matrix, as_vector, check_choice, check_numeric
from petic_env.laws import channel as channel_law
from petic_env.laws import graph as graph_law
from petic_env.topology import consensus_matrices

__all__ = ["LossyChannel", "MarkovSwitching", "ProximityGraph", "Rngs", "SwitchingState", "uniforms"]

#: One generator for the batch, or one per env.
Rngs = np.random.Generator | Sequence[np.random.Generator]


def uniforms(rngs: Rngs, B: int) -> np.ndarray:
    """``(B,)`` uniforms in :math:`[0, 1)`: ``rng.random(B)`` from one generator, or ``rngs[b].random()`` from
    one per env (the same number as ``rngs[b].random(1)[0]``)."""
    if isinstance(rngs, np.random.Generator):
        return rngs.random(B)
    if len(rngs) != B:
        raise ConfigError("rngs", f"expected one generator per env ({B}), got {len(rngs)}")
    return np.array([rng.random() for rng in rngs], dtype=np.float64)


# ---------------------------------------------------------------------- lossy channel
@dataclass(frozen=True, eq=False)
class LossyChannel:
    """Per-link Bernoulli packet loss (:mod:`petic_env.laws.channel`).

    Parameters
    ----------
    adjacency
        :math:`\\bar a_{ij}`, ``(N, N)``: the fixed graph (a switching or proximity graph passes its own to
        :meth:`draw` and :meth:`consensus_matrices`).
    pinning
        :math:`\\bar b_i`, ``(N,)``.
    packet_loss
        :math:`p \\in [0, 1)`, the probability that a message is lost.
    """

    adjacency: np.ndarray
    pinning: np.ndarray
    packet_loss: float = 0.0

    def __post_init__(self) -> None:
        A = as_matrix(self.adjacency, "adjacency")
        if A.shape[0] != A.shape[1] or np.any(A < 0):
            raise ConfigError("adjacency", f"expected a square matrix of weights >= 0, got shape {A.shape}")
        object.__setattr__(self, "adjacency", A)
        b = as_vector(self.pinning, "pinning", A.shape[0])
        if np.any(b < 0):
            raise ConfigError("pinning", "pinning gains must be >= 0")
        object.__setattr__(self, "pinning", b)
        object.__setattr__(self, "packet_loss", channel_law.check_packet_loss(self.packet_loss))

    @property
    def N(self) -> int:
        """Followers."""
        return self.adjacency.shape[0]

    def draw(self, rngs: Rngs, fire: np.ndarray, adjacency: np.ndarray | None = None,
             pinning: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Delivered messages of this instant (:func:`~petic_env.laws.channel.delivery_mask` /
        :func:`~petic_env.laws.channel.delivery_masks`): ``(B, N, N)`` links :math:`\\delta_{ij}` and
        ``(B, N)`` leader links :math:`\\delta_{i0}`; ``adjacency`` ``(B, N, N)`` and ``pinning`` ``(B, N)``
        replace the fixed graph (which messages exist)."""
        hears = (self.adjacency if adjacency is None else np.asarray(adjacency)) > 0
        pinned = (self.pinning if pinning is None else np.asarray(pinning)) > 0
        if isinstance(rngs, np.random.Generator):
            return channel_law.delivery_mask(rngs, fire, hears, pinned, self.packet_loss)
        return channel_law.delivery_masks(rngs, fire, hears, pinned, self.packet_loss)

    def consensus_matrices(self, links: np.ndarray, leader: np.ndarray, adjacency: np.ndarray | None = None,
                           pinning: np.ndarray | None = None) -> np.ndarray:
        """:math:`\\mathcal{L}(A \\circ \\delta) + \\mathrm{diag}(b \\circ \\delta_0)`, ``(B, N, N)``
        (:func:`~petic_env.laws.channel.effective_consensus_matrices`)."""
        return channel_law.effective_consensus_matrices(self.adjacency if adjacency is None else adjacency,
                                                        self.pinning if pinning is None else pinning, links, leader)


# ---------------------------------------------------------------------- Markov switching
@dataclass(frozen=True, eq=False)
class MarkovSwitching:
    """``K`` graphs switched by a Markov chain once per sampling period (:mod:`petic_env.laws.graph`).

    Parameters
    ----------
    adjacencies
        ``(K, N, N)``, :math:`\\bar A^{(k)}`; a graph may lack a spanning tree.
    pinnings
        ``(K, N)``, :math:`\\bar b^{(k)}`.
    transition
        ``(K, K)`` row-stochastic :math:`\\Pi` (``switching.transition``).
    initial
        ``(K,)`` distribution of the first graph; ``None``: the stationary distribution.
    require_joint
        Refuse graphs whose union has no spanning tree rooted at the leader (``switching.graphs``).

    Attributes
    ----------
    consensus
        ``(K, N, N)``, :math:`\\mathcal{L}^{(k)} + B^{(k)}` (look up with a ``(B,)`` index).
    stationary
        ``(K,)`` :math:`\\pi` (``None`` when not unique).
    """

    adjacencies: np.ndarray
    pinnings: np.ndarray
    transition: np.ndarray
    initial: np.ndarray | None = None
    require_joint: bool = True
    consensus: np.ndarray = field(init=False, repr=False)
    stationary: np.ndarray | None = field(init=False, repr=False)
    _cum: np.ndarray = field(init=False, repr=False)
    _cum0: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        check_numeric(self.adjacencies, "switching.graphs")
        check_numeric(self.pinnings, "switching.graphs")
        A = np.array(self.adjacencies, dtype=np.float64)
        b = np.array(self.pinnings, dtype=np.float64)
        if A.ndim != 3 or A.shape[1] != A.shape[2] or b.shape != A.shape[:2]:
            raise ConfigError("switching.graphs", f"expected adjacencies (K, N, N) and pinnings (K, N), got "
                              f"{A.shape} and {b.shape}")
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))) or np.any(A < 0) or np.any(b < 0):
            raise ConfigError("switching.graphs", "weights must be finite and >= 0")
        K = A.shape[0]
        if K < 1:
            raise ConfigError("switching.graphs", "expected at least one graph")
        Pi = graph_law.check_transition(self.transition, K)
        if self.require_joint:
            graph_law.jointly_connected(A, b)
        try:
            pi = graph_law.stationary_distribution(Pi)
        except ConfigError:
            pi = None
        if self.initial is None:
            if pi is None:
                raise ConfigError("switching.initial", "the chain has no unique stationary distribution; give one")
            p0 = pi
        else:
            p0 = as_vector(self.initial, "switching.initial", K)
            if np.any(p0 < 0) or abs(p0.sum() - 1.0) > graph_law.TRANSITION_TOL:
                raise ConfigError("switching.initial", "expected a distribution: entries >= 0 summing to 1")
        for name, value in (("adjacencies", A), ("pinnings", b), ("transition", Pi), ("consensus",
                            consensus_matrices(A, b)), ("stationary", pi), ("_cum", graph_law.cumulative_rows(Pi)),
                            ("_cum0", graph_law.cumulative_rows(p0))):
            if value is not None:
                value.setflags(write=False)
            object.__setattr__(self, name, value)
        if self.initial is not None:
            object.__setattr__(self, "initial", p0)

    @property
    def K(self) -> int:
        """Graphs."""
        return self.adjacencies.shape[0]

    @property
    def N(self) -> int:
        """Followers."""
        return self.adjacencies.shape[1]

    def initial_index(self, rngs: Rngs, B: int | None = None) -> np.ndarray:
        """``(B,)`` first graphs drawn from ``initial`` (one uniform per env); ``B`` defaults to ``len(rngs)``."""
        B = len(rngs) if B is None else B
        return graph_law.next_state(uniforms(rngs, B), np.broadcast_to(self._cum0, (B, self.K)))

    def next_index(self, rngs: Rngs, index: np.ndarray) -> np.ndarray:
        """``(B,)`` graphs of the next period, :math:`\\sigma_{s+1} \\sim \\Pi_{\\sigma_s, \\cdot}` (one uniform
        per env)."""
        index = np.asarray(index, dtype=np.int64)
        return graph_law.next_state(uniforms(rngs, index.shape[0]), self._cum[index])

    def consensus_matrices(self, index: np.ndarray) -> np.ndarray:
        """``(B, N, N)`` :math:`\\mathcal{L}^{(\\sigma)} + B^{(\\sigma)}` of each env's graph (a copy)."""
        return self.consensus[np.asarray(index, dtype=np.int64)]

    def graphs(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(B, N, N)`` adjacencies and ``(B, N)`` pinnings of each env's graph."""
        index = np.asarray(index, dtype=np.int64)
        return self.adjacencies[index], self.pinnings[index]


class SwitchingState:
    """The batched state of a :class:`MarkovSwitching` process: :attr:`index` ``(B,)``, the graph of each env.

    Parameters
    ----------
    config
        The process.
    rngs
        Draw the first graphs (:meth:`reset`).
    B
        Envs (default ``len(rngs)``).
    """

    def __init__(self, config: MarkovSwitching, rngs: Rngs, B: int | None = None) -> None:
        self.config = config
        self.index = config.initial_index(rngs, B)                     # (B,)

    def _select(self, rngs: Rngs, mask: np.ndarray | None) -> tuple[Rngs, np.ndarray]:
        mask = np.ones(self.index.shape, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        if not isinstance(rngs, np.random.Generator) and len(rngs) == mask.size != int(mask.sum()):
            rngs = [r for r, m in zip(rngs, mask, strict=True) if m]  # the whole batch's generators given
        return rngs, mask

    def reset(self, rngs: Rngs, mask: np.ndarray | None = None) -> np.ndarray:
        """Redraw the first graph of the envs in ``mask`` (all by default). ``rngs``: one generator (drawing
        for the masked envs in index order), or one per env of the batch or per masked env. Returns
        :attr:`index`."""
        rngs, mask = self._select(rngs, mask)
        self.index[mask] = self.config.initial_index(rngs, int(mask.sum()))
        return self.index

    def step(self, rngs: Rngs, mask: np.ndarray | None = None) -> np.ndarray:
        """Switch once (a sampling instant), the envs in ``mask`` (all by default; ``rngs`` as in
        :meth:`reset`). Returns :attr:`index` ``(B,)``."""
        rngs, mask = self._select(rngs, mask)
        self.index[mask] = self.config.next_index(rngs, self.index[mask])
        return self.index

    def consensus_matrices(self) -> np.ndarray:
        """``(B, N, N)``, each env's :math:`\\mathcal{L}^{(\\sigma)} + B^{(\\sigma)}`."""
        return self.config.consensus_matrices(self.index)

    def graphs(self) -> tuple[np.ndarray, np.ndarray]:
        """``(B, N, N)`` adjacencies and ``(B, N)`` pinnings of each env's current graph."""
        return self.config.graphs(self.index)


# ---------------------------------------------------------------------- proximity
@dataclass(frozen=True, eq=False)
class ProximityGraph:
    """Edges within a radius (:func:`~petic_env.laws.graph.proximity_adjacency`).

    Parameters
    ----------
    radius
        :math:`r > 0` (``proximity.radius``).
    pinning
        :math:`\\bar b_i`, ``(N,)``.
    adjacency
        :math:`\\bar a_{ij}`, ``(N, N)``; ``None``: all-to-all weights 1.
    leader_radius
        :math:`r_0 > 0`; ``None`` (default): the leader links stay fixed, :math:`b_i(t) = \\bar b_i`.
    method
        ``auto``, ``dense`` or ``kdtree`` (:func:`~petic_env.laws.graph.proximity_adjacency`; the same graph).
    """

    radius: float
    pinning: np.ndarray
    adjacency: np.ndarray | None = None
    leader_radius: float | None = None
    method: str = "auto"

    def __post_init__(self) -> None:
        object.__setattr__(self, "radius", graph_law.check_radius(self.radius))
        b = as_vector(self.pinning, "proximity.pinning")
        if np.any(b < 0):
            raise ConfigError("proximity.pinning", "pinning gains must be >= 0")
        object.__setattr__(self, "pinning", b)
        if self.adjacency is not None:
            A = as_matrix(self.adjacency, "proximity.adjacency", (b.shape[0], b.shape[0]))
            if np.any(A < 0):
                raise ConfigError("proximity.adjacency", "weights must be >= 0")
            object.__setattr__(self, "adjacency", A)
        check_choice(self.method, "proximity.method", graph_law.PROXIMITY_METHODS)
        if self.leader_radius is not None:
            object.__setattr__(self, "leader_radius",
                               graph_law.check_radius(self.leader_radius, "proximity.leader_radius"))

    def graphs(self, positions: np.ndarray, leader_position: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """``(B, N, N)`` :math:`a_{ij}(t)` and ``(B, N)`` :math:`b_i(t)` from positions ``(B, N, d)`` and the
        leader's ``(B, d)`` (needed only with ``leader_radius``)."""
        p = np.asarray(positions, dtype=np.float64)
        if p.ndim != 3 or p.shape[1] != self.pinning.shape[0]:
            raise ConfigError("positions", f"expected (B, {self.pinning.shape[0]}, d), got {p.shape}")
        if self.leader_radius is not None and leader_position is None:
            raise ConfigError("leader_position", "required with proximity.leader_radius")
        return (graph_law.proximity_adjacency(p, self.radius, self.adjacency, self.method),
                graph_law.proximity_pinning(p, leader_position, self.pinning, self.leader_radius))

    def consensus_matrices(self, positions: np.ndarray, leader_position: np.ndarray | None = None) -> np.ndarray:
        """``(B, N, N)`` :math:`\\mathcal{L}(t) + B(t)`."""
        return consensus_matrices(*self.graphs(positions, leader_position))
