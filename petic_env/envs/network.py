"""The env's communication network per sampling period: which graph each env is on, which messages arrive.

:class:`EnvNetwork` wires the graph processes and the lossy channel of :mod:`petic_env.graph_process`
(laws in :mod:`petic_env.laws.graph` and :mod:`petic_env.laws.channel`) into the env step, for the options
``switching``, ``proximity_radius`` and ``packet_loss`` of :class:`~petic_env.envs.config.EnvConfig`.
Per sampling instant :math:`t_s`:

1. the graph of the instant: :math:`\\bar A^{(\\sigma_b)}, \\bar b^{(\\sigma_b)}` of each env's Markov state
   :math:`\\sigma_b`, or the proximity graph of the positions at :math:`t_s^-`, or the scenario's;
2. the firing followers' messages, each delivered with probability :math:`1 - p`
   (:func:`~petic_env.laws.channel.delivery_masks`), and the consensus matrix of the delivered ones,
   :math:`\\mathcal{L}(A \\circ \\delta) + \\mathrm{diag}(b \\circ \\delta_0)`, which the impulse (00) uses in
   place of :math:`\\mathcal{L} + B`;
   With a delayed channel (``message_delay`` :math:`\\bar d`) the bracket takes each neighbour's state of
   :math:`d_{ij}` instants before (:func:`~petic_env.laws.channel.delayed_bracket`), from a ring of the last
   :math:`\\bar d + 1` states at the sampling instants;
3. after the period's sub-steps, the Markov chain switches once (envs whose episode goes on), so the next
   observation shows the graph of the next decision.

Randomness: each env's channel and chain draw from their own generator, spawned from the env's generator
when it is seeded (:meth:`numpy.random.Generator.spawn`, which draws nothing from it), so turning a feature
on leaves the Wiener increments unchanged and a batch of ``B`` envs equals ``B`` single envs seeded alike.
"""

from __future__ import annotations

import numpy as np

from petic_env.graph_process import LossyChannel, MarkovSwitching, ProximityGraph, SwitchingState
from petic_env.laws import channel as channel_law
from petic_env.laws import graph as graph_law
from petic_env.topology import consensus_matrices

__all__ = ["EnvNetwork", "follower_positions"]


def follower_positions(space, x_followers: np.ndarray) -> np.ndarray:  # noqa: ANN001 - VirtualSpace
    """``(B, N, 3)``: the first three entries of :math:`\\Phi_i x_i`, each follower's position in the virtual
    frame (zeros on the axes its type lacks), from the stacked physical follower states ``(B, sum n_i)``."""
    return space.to_virtual(x_followers)[..., :3]


class EnvNetwork:
    """Graph and channel state of ``B`` envs (module docstring).

    Parameters
    ----------
    config
        The env's :class:`~petic_env.envs.config.EnvConfig` (``switching``, ``proximity_radius``,
        ``packet_loss``).
    B
        Envs.
    """

    def __init__(self, config, B: int) -> None:  # noqa: ANN001 - EnvConfig (import cycle)
        sc = config.scenario
        self.B, self.N = int(B), sc.num_followers
        self.A, self.b = sc.adjacency, sc.pinning                      # (N, N), (N,)
        self.rngs: list[np.random.Generator] = [np.random.default_rng() for _ in range(self.B)]
        self._parents: list[np.random.Generator | None] = [None] * self.B
        self.switch: SwitchingState | None = None
        self.proximity: ProximityGraph | None = None
        self.channel: LossyChannel | None = None
        if config.switching is not None:
            sw = config.switching
            As, bs = graph_law.random_switching(self.A, self.b, sw["graphs"], np.random.default_rng(sw["seed"]),
                                                drop=sw["drop"])                 # (K, N, N), (K, N)
            process = MarkovSwitching(As, bs, graph_law.sticky_transition(sw["graphs"], sw["stay"]))
            self.switch = SwitchingState(process, self.rngs)
        if config.proximity_radius is not None:
            self.proximity = ProximityGraph(config.proximity_radius, self.b, self.A)
        if config.packet_loss > 0:
            self.channel = LossyChannel(self.A, self.b, config.packet_loss)
        #: the bound of the message delay (sampling periods), and the ring of the last delay + 1 states
        self.delay = int(config.message_delay)
        m = sc.virtual_dim
        self._ring = np.zeros((self.B, self.delay + 1, self.N, m)) if self.delay else None  # (B, D + 1, N, m)
        self._pos = np.zeros(self.B, dtype=np.int64)     # the slot of the newest state
        self._count = np.zeros(self.B, dtype=np.int64)   # states recorded since the env's reset

    def seed(self, index: int, rng: np.random.Generator) -> None:
        """Env ``index``'s channel and chain draw from a child of ``rng`` from now on (the same ``rng`` as
        before: its stream goes on)."""
        if rng is self._parents[index]:
            return
        self._parents[index] = rng
        try:
            self.rngs[index] = rng.spawn(1)[0]
        except (TypeError, ValueError, AttributeError):  # a generator without a SeedSequence
            self.rngs[index] = np.random.default_rng(rng.bit_generator.random_raw())

    def reset(self, mask: np.ndarray) -> None:
        """Draw the first graph of the envs in ``mask`` (the chain's stationary law); forget their past states."""
        if self.switch is not None and np.any(mask):
            self.switch.reset(self.rngs, mask)
        self._count[np.asarray(mask, dtype=bool)] = 0

    def delayed_bracket(self, fire: np.ndarray, y: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``(B, N, m)``: the bracket of (00) of this instant on a delayed (and possibly lossy) channel: ``y``
        :math:`y(t_s^-)` ``(B, N, m)`` is recorded as the newest state, the delivered messages drawn
        (:meth:`impulse_matrices`' loss draw first, then :func:`~petic_env.laws.channel.draw_delays`), and
        :func:`~petic_env.laws.channel.delayed_bracket` applied with the states of ``d`` instants ago (the
        oldest recorded one where the env has fewer)."""
        B, L = self.B, self.delay + 1
        self._pos = (self._pos + 1) % L
        self._ring[np.arange(B), self._pos] = y
        self._count = np.minimum(self._count + 1, L)
        back = np.minimum(np.arange(L)[:, None], self._count[None] - 1)            # (L, B): clamped ages
        y_past = self._ring[np.arange(B)[None], (self._pos[None] - back) % L]     # (L, B, N, m)
        if self.channel is not None:
            links, leader = self.channel.draw(self.rngs, fire, A, b)
            A, b = A * links, b * leader
        delays = channel_law.draw_delays(self.rngs, fire, self.delay)              # (B, N, N)
        return channel_law.delayed_bracket(y, y_past, A * fire[:, :, None], b * fire, delays)

    def advance(self, mask: np.ndarray) -> None:
        """Switch the chains of the envs in ``mask`` once (the end of a sampling period)."""
        if self.switch is not None and np.any(mask):
            self.switch.step(self.rngs, mask)

    def graphs(self, positions: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """``(B, N, N)`` :math:`\\bar a_{ij}(t)` and ``(B, N)`` :math:`\\bar b_i(t)` of each env now
        (``positions`` ``(B, N, 3)``, needed for the proximity graph)."""
        if self.switch is not None:
            return self.switch.graphs()
        if self.proximity is not None:
            return self.proximity.graphs(positions)
        return (np.broadcast_to(self.A, (self.B, self.N, self.N)), np.broadcast_to(self.b, (self.B, self.N)))

    def impulse_matrices(self, fire: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``(B, N, N)``: the consensus matrices of the impulse of ``fire`` ``(B, N)`` on graphs ``A, b``,
        with the lost messages' terms removed (every term kept on a lossless channel)."""
        if self.channel is None:
            return consensus_matrices(A, b)
        links, leader = self.channel.draw(self.rngs, fire, A, b)
        return self.channel.consensus_matrices(links, leader, A, b)
