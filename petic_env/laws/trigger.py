"""The periodic event-triggering mechanism (PETM), eqs. (007) and (07), and the other firing rules.

The PETM looks at the virtual state only at sampling instants :math:`\\iota\\Delta` and fires when

.. math::

    W(y(\\iota\\Delta)) > \\psi_1 W(y(0)) \\quad (\\text{first event, eq. } (007)), \\qquad
    W(y(t_s + \\iota\\Delta)) > \\psi_2 W(y(t_s)) \\quad (\\text{eq. } (07)),

with :math:`W(y(t)) = e^{\\gamma t} y^T(t) P y(t)` and :math:`y(t_s) = y(t_s^+)` the state right
after the impulse. The mixed threshold adds :math:`\\varepsilon \\ge 0` to the right-hand side
(:func:`petm_fires`; ``ControllerConfig.trigger_offset``, default 0: the paper's PETM). The engines
compute :math:`y^T P y` (dense or sparse) and call :func:`lyapunov_W` and :func:`fires`.

:data:`TRIGGER_RULES` names every rule an engine runs; :func:`fires` is the one definition of each.
"""

from __future__ import annotations

from petic_env.laws.primitives import HAVE_NUMBA, exp, where

__all__ = ["ENV_RULES", "FIRE_AT", "RULES_READING_W", "SIMULATION_RULES", "TRIGGER_CODES", "TRIGGER_RULES",
           "clock_after_event", "fires", "initial_reference", "reference_after_event", "lyapunov_W", "petm_fires",
           "reads_W", "rescaled_threshold", "rule_code",
           "sampling_steps", "time_weight", "weighted"]

#: Firing rules, name -> compiled code (the branch of :func:`fires`):
#: ``action`` -- the agent's own 0/1 action; ``petm`` -- (007)/(07); ``periodic`` -- every
#: sampling instant (the paper's fixed-period comparison); ``none`` -- never (no control);
#: ``shielded`` -- the action, and the PETM whenever its condition holds (``shield="petm"``: a policy
#: can only add impulses to the PETM's, which keeps Theorem 1/2, :mod:`petic_env.shield`).
TRIGGER_CODES: dict[str, int] = {"action": 0, "petm": 1, "periodic": 2, "none": 3, "shielded": 4}
TRIGGER_RULES = tuple(TRIGGER_CODES)
FIRE_AT = 0.5  # an action entry at or above this asks to fire
SIMULATION_RULES = ("petm", "periodic", "none")  # simulate(trigger=...): the rules without actions
ENV_RULES = ("action", "petm", "shielded")       # the environments' action modes and shields
#: The rules whose firing reads :math:`W(y(t))`: the engines compute :math:`W` at a sampling instant only for these
#: (:func:`reads_W`), so a new rule that reads :math:`W` is declared here and nowhere else.
RULES_READING_W = ("petm", "shielded")
_W_CODES = tuple(TRIGGER_CODES[r] for r in RULES_READING_W)  # compile-time constants in numba code


def rule_code(name: str) -> int:
    """The compiled code of the firing rule ``name`` (:data:`TRIGGER_CODES`).

    Raises
    ------
    ConfigError
        For a name that is not a registered rule.
    """
    from petic_env.errors import check_choice

    return TRIGGER_CODES[check_choice(name, "trigger", TRIGGER_CODES)]


def reads_W(rule):  # noqa: ANN001, ANN201
    """Whether the firing rule of code ``rule`` reads :math:`W(y(t))` (:data:`RULES_READING_W`; numba-usable)."""
    for code in _W_CODES:
        if rule == code:
            return True
    return False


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


def petm_fires(W, psi, W_s, offset=0.0):  # noqa: ANN001, ANN201
    """(007)/(07), with the mixed threshold of ETC practice:

    .. math:: W(y(t)) > \\psi\\, W(y(t_s)) + \\varepsilon, \\qquad \\varepsilon \\ge 0

    (``psi``: :math:`\\psi_1` before the first event; ``offset`` :math:`\\varepsilon`,
    ``ControllerConfig.trigger_offset``). :math:`\\varepsilon = 0` is the paper's PETM, bit for bit
    (:math:`x + 0 = x`); Theorems 1-2 cover only that case (:func:`petic_env.shield.certify` refuses
    :math:`\\varepsilon > 0`, :func:`petic_env.theory.applicability_warnings` warns).
    """
    return W > psi * W_s + offset


def initial_reference(quad0, gamma, psi1):  # noqa: ANN001, ANN201
    """The PETM's reference before the first event, eq. (007): :math:`W(y(0)) = y(0)^T P y(0)` (``quad0``, at
    :math:`t = 0`) and the threshold :math:`\\psi_1`; returns ``(W_s, psi)``."""
    return lyapunov_W(quad0, gamma, 0.0), psi1


def reference_after_event(fired, W_post, psi_next, W_s, psi):  # noqa: ANN001, ANN201
    """The PETM's reference after a sampling instant, eq. (07): where the agent fired (an event :math:`t_s`),
    :math:`W(y(t_s))` after the jump (``W_post``) and the threshold of the next interval (``psi_next``:
    :math:`\\psi_2`, or the policy's in the ``threshold`` mode); elsewhere unchanged. Returns ``(W_s, psi)``."""
    return where(fired, W_post, W_s), where(fired, psi_next, psi)


def clock_after_event(fired, t, t_s, pending):  # noqa: ANN001, ANN201
    """The agent's event clock after a sampling instant (the envs' ``since`` and ``pending`` observations):
    where it fired, its last update time becomes :math:`t` and it is no longer before its first event.
    Returns ``(t_s, pending)``."""
    return where(fired, t, t_s), where(fired, False, pending)


def rescaled_threshold(psi, gamma_gap, elapsed):  # noqa: ANN001, ANN201
    """The PETM's threshold on :math:`W` (rate :math:`\\gamma`) for a PETM of rate :math:`\\gamma_s`:
    :math:`e^{\\gamma_s t}y^TPy > \\psi e^{\\gamma_s t_s}y_s^TPy_s \\iff W(t) > \\psi e^{(\\gamma - \\gamma_s)(t - t_s)} W(t_s)`,
    ``gamma_gap`` :math:`= \\gamma - \\gamma_s`, ``elapsed`` :math:`= t - t_s` (the safe modes' certified rate,
    :mod:`petic_env.shield`; 0 and 0: the threshold itself)."""
    return psi * exp(gamma_gap * elapsed)


def fires(rule, W, psi, W_s, action, offset=0.0):  # noqa: ANN001, ANN201
    """Whether an agent fires at a sampling instant under ``rule`` (a code of :data:`TRIGGER_CODES`), eq. (07).

    ``offset`` is the mixed threshold's :math:`\\varepsilon \\ge 0` of the PETM (:func:`petm_fires`; read by
    ``petm`` and ``shielded``).

    ``action`` is the agent's fire entry (read by ``action`` and ``shielded``: 0/1 in the ``trigger`` mode,
    fire at ``FIRE_AT`` or above in ``impulse``); ``psi`` the PETM's
    threshold (:func:`rescaled_threshold` for a rate other than :math:`W`'s).

    There is no default branch: a code that is no rule raises ``ValueError`` (an engine's plan check,
    :func:`petic_env.laws.registry.check_implements`, keeps such codes out of compiled code; numba code that
    reached it anyway raises too, never "never").
    """
    if rule == 0:  # action
        return action >= FIRE_AT
    if rule == 1:  # petm, (007)/(07)
        return petm_fires(W, psi, W_s, offset)
    if rule == 2:  # periodic
        return (W == W) | (W != W)  # always (also for a NaN W), with W's shape
    if rule == 3:  # none
        return (W != W) & (W == W)  # never, with W's shape
    if rule == 4:  # shielded
        return (action >= FIRE_AT) | petm_fires(W, psi, W_s, offset)
    raise ValueError("laws.trigger.fires: no firing rule has this code (laws.trigger.TRIGGER_CODES)")


if HAVE_NUMBA:
    from numba.extending import register_jitable

    for _f in (reads_W, time_weight, weighted, lyapunov_W, petm_fires, initial_reference, reference_after_event,
               clock_after_event, rescaled_threshold, fires):
        register_jitable(_f)
