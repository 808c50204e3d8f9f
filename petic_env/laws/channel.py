"""Lossy channels: per-link Bernoulli packet loss at the impulse instants (issue 23, ``docs/channels-and-graphs.md``).

When follower ``i`` fires at a sampling instant it requests its neighbours' states. Each message
:math:`j \\to i` (:math:`\\bar a_{ij} > 0`) and leader :math:`\\to i` (:math:`\\bar b_i > 0`) is delivered
independently with probability :math:`1 - p`; a lost message's term is not applied by the receiver:

.. math::

    \\delta_{ij}, \\delta_{i0} \\overset{iid}{\\sim} \\mathrm{Bernoulli}(1 - p), \\qquad
    e_i = \\sum_j \\bar a_{ij} \\delta_{ij} (y_i - y_j) + \\bar b_i \\delta_{i0} y_i
        = \\big[(\\mathcal{L}(A \\circ \\delta) + \\mathrm{diag}(b \\circ \\delta_0))\\, y\\big]_i .

Messages are counted as sent (and as received, for the communication term) whether delivered or not: the
transmitter spends the energy in any case and the receiver listens; :func:`delivered_counts` gives the
delivered ones as a diagnostic.

Draw order (reproducible: the same generator state gives the same mask, whatever ``p``). For one env, the
potential messages are the entries ``(i, k)`` of an ``(N, N + 1)`` table in row-major order: receiver
``i = 0 .. N-1`` (only firing receivers), then sender ``k = 0`` the leader (if :math:`\\bar b_i > 0`) and
``k = j + 1`` follower ``j = 0 .. N-1`` (if :math:`\\bar a_{ij} > 0`). One call ``rng.random(n)`` draws the
``n`` uniforms :math:`u` of these messages in that order and :math:`\\delta = 1\\{u \\ge p\\}`
(:func:`delivered`). With one generator for a batch, envs are taken in order ``b = 0 .. B-1`` (one call for
the whole ``(B, N, N + 1)`` table); with one generator per env (:func:`delivery_masks`) each env makes its
own call, so a batch equals its envs run alone with generators seeded alike. The number of draws depends on
the firing pattern and the graph only, never on ``p``: runs at different ``p`` from one seed are coupled (a
message lost at ``p`` is lost at every ``p' > p``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from petic_env.errors import ConfigError, check_float
from petic_env.laws.primitives import HAVE_NUMBA

__all__ = ["CHANNELS", "CHANNEL_DELAYS", "MAX_MESSAGE_DELAY", "check_message_delay", "check_packet_loss",
           "consensus_bracket_batched", "delayed_bracket", "delivered", "delivered_counts", "delivery_mask",
           "delivery_masks", "draw_delays", "effective_consensus_matrices", "message_table"]

#: The channel models (a candidate registry, ``docs/channels-and-graphs.md``): ``lossless`` is the paper's.
CHANNELS = ("lossless", "bernoulli")
#: The channel's delay (``EnvConfig.message_delay``): ``none`` (the paper) or ``bounded`` (:func:`delayed_bracket`).
CHANNEL_DELAYS = ("none", "bounded")
#: The largest bound :math:`\bar d` of the message delay, in sampling periods.
MAX_MESSAGE_DELAY = 64


def delivered(u, p):  # noqa: ANN001, ANN201
    """:math:`\\delta = 1\\{u \\ge p\\}` for :math:`u \\sim U[0, 1)`: a message is delivered with probability
    :math:`1 - p` (always at :math:`p = 0`)."""
    return u >= p


def check_packet_loss(p: float, field: str = "packet_loss") -> float:
    """``p`` as a float in :math:`[0, 1)` (:class:`ConfigError` naming ``field`` otherwise)."""
    return check_float(p, field, 0.0, 1.0, max_open=True, what="a loss probability in [0, 1)")


def message_table(fire: np.ndarray, hears: np.ndarray, pinned: np.ndarray) -> np.ndarray:
    """The potential messages of an instant: ``(B, N, N + 1)`` bool, column 0 the leader, column ``j + 1``
    follower ``j``; row ``i`` is empty unless follower ``i`` fires.

    Parameters
    ----------
    fire
        ``(B, N)`` bool, the firing followers.
    hears
        ``(N, N)`` bool, :math:`\\bar a_{ij} > 0` (``i`` hears ``j``); ``(B, N, N)`` for a graph per env
        (switching or proximity).
    pinned
        ``(N,)`` or ``(B, N)`` bool, :math:`\\bar b_i > 0`.
    """
    fire = np.asarray(fire, dtype=bool)                       # (B, N)
    hears = np.asarray(hears, dtype=bool)                     # (N, N) or (B, N, N)
    pinned = np.asarray(pinned, dtype=bool)                   # (N,) or (B, N)
    if fire.ndim != 2:
        raise ConfigError("fire", f"expected a (B, N) array of firing flags, got shape {fire.shape}")
    B, N = fire.shape
    if hears.shape not in ((N, N), (B, N, N)) or pinned.shape not in ((N,), (B, N)):
        raise ConfigError("hears", f"expected hears ({N}, {N}) or ({B}, {N}, {N}) and pinned ({N},) or ({B}, {N}) "
                          f"for fire {fire.shape}; got {hears.shape}, {pinned.shape}")
    hears = np.broadcast_to(hears, (B, N, N))
    pinned = np.broadcast_to(pinned, (B, N))
    senders = np.concatenate([pinned[:, :, None], hears], axis=2)  # (B, N, N + 1)
    return fire[:, :, None] & senders                               # (B, N, N + 1)


def _split(table: np.ndarray, u: np.ndarray, p: float) -> tuple[np.ndarray, np.ndarray]:
    mask = np.zeros(table.shape, dtype=bool)                  # (B, N, N + 1)
    mask[table] = delivered(u, p)                             # row-major order of the True entries
    return mask[:, :, 1:], mask[:, :, 0]                      # (B, N, N), (B, N)


def delivery_mask(rng: np.random.Generator, fire: np.ndarray, hears: np.ndarray, pinned: np.ndarray,
                  p: float) -> tuple[np.ndarray, np.ndarray]:
    """The delivered messages of one sampling instant, for a batch sharing one generator.

    Draws ``rng.random(n)`` once, ``n`` the number of messages to firing receivers, in the order of the
    module docstring (env, receiver, then leader and followers).

    Parameters
    ----------
    rng
        The channel's generator (not the noise stream).
    fire
        ``(B, N)`` bool, the followers that fire now.
    hears
        ``(N, N)`` (or ``(B, N, N)``) bool, :math:`\\bar a_{ij} > 0`.
    pinned
        ``(N,)`` (or ``(B, N)``) bool, :math:`\\bar b_i > 0`.
    p
        Loss probability in :math:`[0, 1)`.

    Returns
    -------
    links : numpy.ndarray
        ``(B, N, N)`` bool, :math:`\\delta_{ij}`: ``j -> i`` sent and delivered (False for a non-firing ``i``).
    leader : numpy.ndarray
        ``(B, N)`` bool, :math:`\\delta_{i0}`.

    Raises
    ------
    ConfigError
        ``packet_loss`` outside :math:`[0, 1)`.
    """
    p = check_packet_loss(p)
    table = message_table(fire, hears, pinned)                # (B, N, N + 1)
    return _split(table, rng.random(int(table.sum())), p)


def delivery_masks(rngs: Sequence[np.random.Generator], fire: np.ndarray, hears: np.ndarray,
                   pinned: np.ndarray, p: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`delivery_mask` with one generator per env: env ``b`` draws from ``rngs[b]`` only (one call),
    so row ``b`` equals ``delivery_mask(rngs[b], fire[b:b+1], ...)``. Same returns, ``(B, N, N)`` and
    ``(B, N)``."""
    p = check_packet_loss(p)
    table = message_table(fire, hears, pinned)                # (B, N, N + 1)
    if len(rngs) != table.shape[0]:
        raise ConfigError("rngs", f"expected one generator per env ({table.shape[0]}), got {len(rngs)}")
    counts = table.sum(axis=(1, 2))                           # (B,)
    u = np.concatenate([rng.random(int(n)) for rng, n in zip(rngs, counts, strict=True)]) if len(rngs) else \
        np.zeros(0)
    return _split(table, u, p)


def effective_consensus_matrices(adjacency: np.ndarray, pinning: np.ndarray, links: np.ndarray,
                                 leader: np.ndarray) -> np.ndarray:
    """The consensus matrices of what was delivered.

    .. math::

        H^{(b)} = \\mathcal{L}(A \\circ \\delta^{(b)}) + \\mathrm{diag}(b \\circ \\delta_0^{(b)}), \\qquad
        [H^{(b)} y]_i = \\sum_j \\bar a_{ij} \\delta_{ij} (y_i - y_j) + \\bar b_i \\delta_{i0} y_i

    Row ``i`` of a non-firing follower is zero (it receives nothing; it takes no impulse either). With every
    message delivered this is :func:`petic_env.topology.consensus_matrix`.

    Parameters
    ----------
    adjacency
        :math:`\\bar a_{ij}`, ``(N, N)`` (or ``(B, N, N)`` for a time-varying graph).
    pinning
        :math:`\\bar b_i`, ``(N,)`` (or ``(B, N)``).
    links, leader
        ``(B, N, N)`` and ``(B, N)`` bool from :func:`delivery_mask`.

    Returns
    -------
    numpy.ndarray
        ``(B, N, N)``.
    """
    A = np.asarray(adjacency, dtype=np.float64) * links       # (B, N, N)
    b = np.asarray(pinning, dtype=np.float64) * leader        # (B, N)
    H = 0.0 - A                                                # (B, N, N), +0.0 off the edges
    idx = np.arange(A.shape[-1])
    H[:, idx, idx] += A.sum(axis=-1) + b                      # l_ii = sum_j a_ij delta_ij (+ a_ii - a_ii) + b_i
    return H


def consensus_bracket_batched(y: np.ndarray, H: np.ndarray) -> np.ndarray:
    """:math:`e^{(b)} = (H^{(b)} \\otimes I_m)\\, y^{(b)}` per env: ``y`` ``(B, N, m)``, ``H`` ``(B, N, N)``,
    returns ``(B, N, m)`` (:func:`petic_env.impulse.consensus_bracket` with one matrix per env)."""
    return np.einsum("bij,bjm->bim", H, y)


def delivered_counts(links: np.ndarray, leader: np.ndarray) -> np.ndarray:
    """Messages each follower actually received: :math:`\\sum_j \\delta_{ij} + \\delta_{i0}`, ``(B, N)`` int."""
    return links.sum(axis=-1) + leader


if HAVE_NUMBA:
    from numba.extending import register_jitable

    register_jitable(delivered)


# ---------------------------------------------------------------------- bounded message delay
def check_message_delay(d: object, field: str = "message_delay") -> int:
    """``d`` as an integer in :math:`[0, 64]` (:data:`MAX_MESSAGE_DELAY`; :class:`ConfigError` naming ``field``)."""
    if isinstance(d, bool | np.bool_) or not isinstance(d, int | np.integer) or not 0 <= d <= MAX_MESSAGE_DELAY:
        raise ConfigError(field, f"expected an integer bound in [0, {MAX_MESSAGE_DELAY}] (sampling periods), got {d!r}")
    return int(d)


def draw_delays(rngs: Sequence[np.random.Generator], fire: np.ndarray, d_max: int) -> np.ndarray:
    """``(B, N, N)`` delays :math:`d_{ij} \\sim U\\{0, \\dots, \\bar d\\}` (sampling periods) of the messages
    :math:`j \\to i` of this instant, iid per link: env ``b`` draws one ``(N, N)`` array
    ``rngs[b].integers(0, d_max + 1)`` when one of its followers fires (and nothing otherwise), so a batch equals
    its envs run alone; entries of links without a message are unused."""
    B, N = fire.shape
    out = np.zeros((B, N, N), dtype=np.int64)
    if d_max == 0:
        return out
    for b in np.flatnonzero(fire.any(axis=1)):
        out[b] = rngs[b].integers(0, d_max + 1, size=(N, N))
    return out


def delayed_bracket(y: np.ndarray, y_past: np.ndarray, adjacency: np.ndarray, pinning: np.ndarray,
                    delays: np.ndarray) -> np.ndarray:
    """The bracket of (00) with delayed neighbour states: follower ``i`` combines its own state now with the
    state :math:`y_j(t_s - d_{ij}\\Delta)` each neighbour sent :math:`d_{ij}` sampling periods ago,

    .. math::

        e_i = \\sum_j \\bar a_{ij} \\big(y_i(t_s) - y_j(t_s - d_{ij}\\Delta)\\big) + \\bar b_i\\, y_i(t_s),

    which is :math:`[(\\mathcal{L} + B) y]_i` when every :math:`d_{ij} = 0`. The leader's term is not delayed
    (:math:`y_i` is already the error to the leader).

    Parameters
    ----------
    y
        ``(B, N, m)``, :math:`y(t_s^-)`.
    y_past
        ``(D + 1, B, N, m)``: ``y_past[d]`` the states ``d`` sampling instants ago (``y_past[0] = y``).
    adjacency, pinning
        ``(B, N, N)`` and ``(B, N)``, the weights of the delivered messages (:math:`\\bar a_{ij}\\delta_{ij}`,
        :math:`\\bar b_i \\delta_{i0}`).
    delays
        ``(B, N, N)`` integers in ``[0, D]`` (:func:`draw_delays`).

    Returns
    -------
    numpy.ndarray
        ``(B, N, m)``.
    """
    B, N = delays.shape[:2]
    deg = adjacency.sum(axis=-1) + pinning                                       # (B, N)
    y_j = y_past[delays, np.arange(B)[:, None, None], np.arange(N)[None, None, :]]  # (B, N, N, m): y_j(t - d_ij)
    return deg[..., None] * y - np.einsum("bij,bijm->bim", adjacency, y_j)
