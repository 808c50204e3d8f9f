"""The environments' reward terms and observation fields (``docs/environments.md``).

Reward of follower ``i`` for one env step (one sampling period :math:`\\Delta`), :data:`REWARD_MODES`:

.. math::

    r_i = -\\Big(w_y\\,c_i + w_c\\,(\\text{sent}_i + \\text{received}_i) + w_u |\\Delta z_i|^2\\Big)
          \\;[-\\; w_T\\,(\\ln q_i(T) - \\ln q_i(t_1)) \\text{ at the last step}],

the tracking cost :math:`c_i` ``integrated``: :math:`\\sum_{\\text{sub-steps}} y_i^T P_{ii} y_i\\,dt`
(it favours small states soon; an episode's sum is :math:`\\int y_i^TP_{ii}y_i\\,dt`), or ``log``: the
increase of :math:`\\ln q_i`, :math:`q_i = y_i^T P_{ii} y_i`, over the step (:func:`log_increase`; an episode's
sum telescopes to :math:`\\ln q_i(T) - \\ln q_i(t_1)`, the decades of decay, so it asks for convergence at
every scale, not just until the state is small). The terminal term (``terminal_weight`` :math:`w_T`, default
0) charges the same log-decay once, at the end, for the integrated mode; :math:`t_1 = \\Delta` is the first
observation.

An agent that fires receives one message per neighbour (and one from the leader when
:math:`\\bar b_i > 0`): ``received`` :math:`= \\deg_i` if it fires; each neighbour ``j`` of a
firing agent ``a`` (``a`` hears ``j``) sends one: ``sent_j`` :math:`= \\sum_a [a \\text{ hears } j]\\,
\\text{fire}_a`. :data:`REWARD_TERMS` names the terms (``tracking_weight`` :math:`w_y`,
``communication_weight`` :math:`w_c`, ``effort_weight`` :math:`w_u`).

Observation of follower ``i`` (:data:`OBSERVATION_FIELDS`): its virtual state :math:`y_i` (eq. (04)),
its consensus error :math:`e_i` (the bracket of (00)), the energy weight :math:`e^{-\\alpha\\tau_i(t)}`,
the time since its last update, :func:`w_ratio` and ``pending`` (1 before its first update). Every
entry goes through :func:`observation_entry`.

What a client sees (:func:`client_reward`, applied by every engine to each agent's reward of every step,
after the terminal term and before the team sum): :math:`|r_i| \\le` :data:`REWARD_BOUND` :math:`= 10^6`;
on the step a path diverges (or a reward is NaN, which only an overflowed state gives) every agent's
reward is :data:`DIVERGENCE_PENALTY` :math:`= -10^6`, the worst reward there is, so running away never
pays. The penalty is a function of the path's state (diverged or not), so a step taken on a path that stays
diverged would get it too; the environments never take one: the diverging step ends the episode. The env's reward (the team reward) is the sum over the :math:`N` followers, within
:math:`\\pm N \\cdot 10^6`. Observation entries lie within :data:`OBS_CLIP` :math:`= 10^{30}`
(finite in float32, 3.4e38; a client that squares raw entries in float32 should normalise them first).
The weights are at most :data:`WEIGHT_MAX` :math:`= 10^6`: one unit of a term (one message) then costs
at most the bound, and with the default ``divergence_bound`` (:math:`|y| \\le 10^{12}` on a live path)
no weighted term overflows float64 (one that does, under a larger bound, is clipped to :math:`-R`).
"""

from __future__ import annotations

import functools
import math
import types
from collections.abc import Mapping

import numpy as np

from petic_env.laws.primitives import HAVE_NUMBA, clip, isinf, isnan, log, where

__all__ = ["DIVERGENCE_PENALTY", "OBSERVATION_FIELDS", "OBS_CLIP", "OBS_TINY", "Q_FLOOR", "REWARD_BOUND",
           "REWARD_MODES", "REWARD_TERMS", "WEIGHT_MAX", "agent_reward", "client_reward", "effort_increment",
           "episode_end", "log_increase", "messages", "observation_entry", "observation_layout", "observation_size",
           "received", "reward", "sent_to", "tracking_increment", "w_ratio", "with_terminal"]

#: reward term -> its weight's argument name
REWARD_TERMS = {"tracking": "tracking_weight", "communication": "communication_weight", "effort": "effort_weight",
                "terminal": "terminal_weight"}
#: the tracking cost per step: ``integrated`` (y^T P y dt summed) or ``log`` (the increase of ln y^T P y)
REWARD_MODES = ("integrated", "log")
Q_FLOOR = 1e-300  # ln of a quadratic form that underflowed to 0 is taken at this floor
#: observation field -> size (``m``: the virtual dimension)
OBSERVATION_FIELDS = (("y", "m"), ("e", "m"), ("weight", 1), ("since", 1), ("ratio", 1), ("pending", 1))
OBS_CLIP = 1e30  # keeps float32 observations finite when a path runs away
OBS_TINY = float(np.finfo(np.float32).tiny)  # smaller magnitudes become a signed zero (no float32 subnormals)
#: every agent's reward of a step lies in ``[-REWARD_BOUND, REWARD_BOUND]`` (:func:`client_reward`)
REWARD_BOUND = 1e6
#: every agent's reward on the step its path diverges: the worst reward there is
DIVERGENCE_PENALTY = -REWARD_BOUND
#: the largest reward weight accepted: one unit of a term (one message) costs at most ``REWARD_BOUND``
WEIGHT_MAX = REWARD_BOUND


@functools.lru_cache(maxsize=64)
def observation_layout(m: int) -> Mapping[str, slice]:
    """Where each field of :data:`OBSERVATION_FIELDS` lies in one follower's observation, for virtual dimension
    ``m``: ``name -> slice`` (``y``: ``0:m``, ``e``: ``m:2m``, then ``weight``, ``since``, ``ratio``, ``pending``).

    The one definition of the layout: the numpy path writes through it, the compiled step gets its offsets
    from it (:class:`~petic_env.envs.kernel.EnvKernel`), the reference policies read through it.
    """
    layout, start = {}, 0
    for name, size in OBSERVATION_FIELDS:
        width = int(m) if size == "m" else int(size)
        layout[name] = slice(start, start + width)
        start += width
    return types.MappingProxyType(layout)  # computed once per m (cached), read-only


def observation_size(m: int) -> int:
    """Entries of one follower's observation: the sizes of :data:`OBSERVATION_FIELDS` (:math:`2m + 4`)."""
    return max(sl.stop for sl in observation_layout(m).values())


def tracking_increment(quad_ii, dt):  # noqa: ANN001, ANN201
    """One sub-step's :math:`y_i^T P_{ii} y_i\\, dt`."""
    return quad_ii * dt


def effort_increment(dz):  # noqa: ANN001, ANN201
    """One coordinate's share :math:`\\Delta z_{i,j}^2` of :math:`|\\Delta z_i|^2`."""
    return dz * dz


def sent_to(fire_a, hears):  # noqa: ANN001, ANN201
    """Messages follower ``i`` sends to follower ``a`` at a sampling instant: ``hears`` (:math:`\\bar a_{ai} > 0`: 1,
    else 0) if ``a`` fires; follower ``i``'s sent count is the sum over ``a``."""
    return hears * fire_a


def received(fire, in_degree):  # noqa: ANN001, ANN201
    """Messages a follower receives at a sampling instant: :math:`\\deg_i` if it fires, else 0."""
    return in_degree * fire


def messages(sent, received_):  # noqa: ANN001, ANN201
    """Messages of the communication term: sent + received."""
    return sent + received_


def reward(wy, wc, wu, tracking, n_messages, effort):  # noqa: ANN001, ANN201
    """:math:`r_i = -(w_y\\,\\text{tracking}_i + w_c\\,\\text{messages}_i + w_u\\,\\text{effort}_i)`."""
    return -(wy * tracking + wc * n_messages + wu * effort)


def log_increase(q_from, q_to):  # noqa: ANN001, ANN201
    """:math:`\\ln q_{\\text{to}} - \\ln q_{\\text{from}}` (each at least ``Q_FLOOR``): the ``log`` tracking cost of a step,
    and the terminal term's decades of decay."""
    return log(clip(q_to, Q_FLOOR, math.inf)) - log(clip(q_from, Q_FLOOR, math.inf))


def with_terminal(r, wT, terminal):  # noqa: ANN001, ANN201
    """The last step's reward with the terminal term :math:`-w_T (\\ln q_i(T) - \\ln q_i(t_1))`; without it for
    :math:`w_T = 0`, also where the log term is infinite (a path decayed to 0 or overflowed: no :math:`0 \\cdot \\infty`)."""
    if wT == 0.0:
        return r
    return r - wT * terminal


def episode_end(last, alive):  # noqa: ANN001, ANN201
    """Whether a step ends the episode: the last sampling instant of the horizon, or a path that diverged
    (``alive`` false); the step that gets the terminal term (:func:`with_terminal`) and ``truncated``."""
    return where(alive, last, True)


def agent_reward(r_i, total, team):  # noqa: ANN001, ANN201
    """What follower ``i`` receives: its own reward :math:`r_i`, or with the team reward (``team``) the sum
    :math:`\\sum_a r_a` (``total``) of every follower's; the env's reward is that sum either way."""
    return where(team, total, r_i)


def client_reward(r, dead):  # noqa: ANN001, ANN201
    """An agent's reward of a step as the client sees it: :data:`DIVERGENCE_PENALTY` where the path is diverged
    after the step (``dead``, a boolean) or ``r`` is NaN, else ``r`` clipped to
    :math:`[-R, R]`, :math:`R =` :data:`REWARD_BOUND` (an infinite cost becomes :math:`-R`)."""
    return where(isnan(r), DIVERGENCE_PENALTY, where(dead, DIVERGENCE_PENALTY, clip(r, -REWARD_BOUND, REWARD_BOUND)))


def observation_entry(x, clip_value):  # noqa: ANN001, ANN201
    """An observation entry: clipped to :math:`[-10^{30}, 10^{30}]`, and a magnitude below float32's smallest
    normal number a zero of the same sign (a network pays a microcode assist per subnormal input)."""
    v = clip(x, -clip_value, clip_value)
    return where(abs(v) >= OBS_TINY, v, 0.0 * v)


def w_ratio(W, W_s, clip_value):  # noqa: ANN001, ANN201
    """:math:`W(y(t)) / W(y(t_s^i))`, :math:`t_s^i` the agent's last update (:math:`t = 0` before it);
    0/0 gives 1, an overflow or :math:`x/0` gives ``clip_value``."""
    nonzero = W_s != 0.0
    r = where(nonzero, W / where(nonzero, W_s, 1.0), where(W == 0.0, 1.0, clip_value))
    return where(isnan(r), 1.0, where(isinf(r), clip_value, r))


if HAVE_NUMBA:
    from numba.extending import register_jitable

    for _f in (tracking_increment, effort_increment, sent_to, received, messages, reward, log_increase, with_terminal,
               episode_end, agent_reward, client_reward, observation_entry, w_ratio):
        register_jitable(_f)
