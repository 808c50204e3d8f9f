"""The periodic event-triggering mechanism (PETM), eqs. (007) and (07), and the other firing rules.

The PETM looks at the virtual state only at sampling instants :math:`\\iota\\Delta` and fires when

.. math::

    W(y(\\iota\\Delta)) > \\psi_1 W(y(0)) \\quad (\\text{first event, eq. } (007)), \\qquad
    W(y(t_s + \\iota\\Delta)) > \\psi_2 W(y(t_s)) \\quad (\\text{eq. } (07)),

with :math:`W(y(t)) = e^{\\gamma t} y^T(t) P y(t)` and :math:`y(t_s) = y(t_s^+)` the state right
after the impulse. The engines compute :math:`y^T P y` (dense or sparse) and call
:func:`lyapunov_W` and :func:`fires`.

:data:`TRIGGER_RULES` names every rule an engine runs; :func:`fires` is the one definition of each.
"""

from __future__ import annotations

from petic_env.laws.primitives import HAVE_NUMBA, exp

__all__ = ["ENV_RULES", "FIRE_AT", "SIMULATION_RULES", "TRIGGER_RULES", "fires", "lyapunov_W", "petm_fires", "rescaled_threshold", "rule_code",
           "sampling_steps", "time_weight", "weighted"]

#: Firing rules, in the order of their compiled codes:
#: ``action`` -- the agent's own 0/1 action; ``petm`` -- (007)/(07); ``periodic`` -- every
#: sampling instant (the paper's fixed-period comparison); ``none`` -- never (no control);
#: ``shielded`` -- the action, and the PETM whenever its condition holds (``shield="petm"``: a policy
#: can only add impulses to the PETM's, which keeps Theorem 1/2, :mod:`petic_env.shield`).
TRIGGER_RULES = ("action", "petm", "periodic", "none", "shielded")
FIRE_AT = 0.5  # an action entry at or above this asks to fire
SIMULATION_RULES = ("petm", "periodic", "none")  # simulate(trigger=...): the rules without actions
ENV_RULES = ("action", "petm", "shielded")       # the environments' action modes and shields


def rule_code(name: str) -> int:
    return TRIGGER_RULES.index(name)


def sampling_steps(sampling_period: float, dt: float) -> int:
    """:math:`q = \\Delta / dt`, the SDE steps between two sampling instants :math:`\\iota\\Delta` (at least 1; the
    scenario checks that :math:`\\Delta` is a whole multiple of :math:`dt`, so the rounding only removes round-off)."""
    return max(1, round(sampling_period / dt))


def time_weight(gamma, t):  # noqa: ANN001, ANN201
    """:math:`e^{\\gamma t}`, the factor of :math:`W` (an engine may compute it once for paths at the same ``t``)."""
    return exp(gamma * t)


def weighted(factor, quad):  # noqa: ANN001, ANN201
    """:math:`W` from the factor :func:`time_weight` and ``quad`` :math:`= y^T P y`."""
    return factor * quad


def lyapunov_W(quad, gamma, t):  # noqa: ANN001, ANN201
    """:math:`W(y(t)) = e^{\\gamma t}\\, y^T P y` from ``quad`` :math:`= y^T P y` (section III-A)."""
    return weighted(time_weight(gamma, t), quad)


def petm_fires(W, psi, W_s):  # noqa: ANN001, ANN201
    """(007)/(07): :math:`W(y(t)) > \\psi\\, W(y(t_s))` (``psi``: :math:`\\psi_1` before the first event)."""
    return W > psi * W_s


def rescaled_threshold(psi, gamma_gap, elapsed):  # noqa: ANN001, ANN201
    """The PETM's threshold on :math:`W` (rate :math:`\\gamma`) for a PETM of rate :math:`\\gamma_s`:
    :math:`e^{\\gamma_s t}y^TPy > \\psi e^{\\gamma_s t_s}y_s^TPy_s \\iff W(t) > \\psi e^{(\\gamma - \\gamma_s)(t - t_s)} W(t_s)`,
    ``gamma_gap`` :math:`= \\gamma - \\gamma_s`, ``elapsed`` :math:`= t - t_s` (the safe modes' certified rate,
    :mod:`petic_env.shield`; 0 and 0: the threshold itself)."""
    return psi * exp(gamma_gap * elapsed)


def fires(rule, W, psi, W_s, action):  # noqa: ANN001, ANN201
    """Whether an agent fires at a sampling instant under ``rule`` (a code of :data:`TRIGGER_RULES`).

    ``action`` is the agent's fire entry (read by ``action`` and ``shielded``: 0/1 in the ``trigger`` mode,
    fire at ``FIRE_AT`` or above in ``impulse``); ``psi`` the PETM's
    threshold (:func:`rescaled_threshold` for a rate other than :math:`W`'s).
    """
    if rule == 0:
        return action >= FIRE_AT
    if rule == 1:
        return petm_fires(W, psi, W_s)
    if rule == 2:
        return (W == W) | (W != W)  # always (also for a NaN W), with W's shape
    if rule == 4:
        return (action >= FIRE_AT) | petm_fires(W, psi, W_s)
    return (W != W) & (W == W)  # never


if HAVE_NUMBA:
    from numba.extending import register_jitable

    for _f in (time_weight, weighted, lyapunov_W, petm_fires, rescaled_threshold, fires):
        register_jitable(_f)
