"""The impulse laws (00) and (000)/(15), component form, per error coordinate.

At an impulse instant :math:`t_s` follower ``i`` jumps by :math:`\\Delta z_i = k_i U_i` with

.. math::

    U_i = e^{-\\alpha\\tau_i(t_s)} \\Theta_i \\Big[\\sum_j \\bar a_{ij}(\\hat y_i - \\hat y_j) + \\bar b_i \\hat y_i\\Big],

:math:`\\hat y = y(t_s^-)` (00) or :math:`y(t_s^- - \\tau_s)` (000). The bracket is the
consensus error :math:`e = ((\\mathcal{L} + B) \\otimes I_m)\\hat y`
(:func:`petic_env.topology.consensus_matrix`); the engines compute
``u`` :math:`= (\\Theta_i e_i)_j` for each error coordinate ``j`` of follower ``i`` (a product,
dense or sparse) and the jump with :func:`impulse_jump`. Two forms (``docs/conventions.md``):

* ``additive``: :math:`z_i(t_s) = z_i(t_s^-) + k_i U_i` -- eq. (06), and what (000) implies;
* ``reset``: :math:`z_i(t_s) = k_i U_i` -- eq. (15) as printed.

The delayed state of (000) is read from a ring buffer of the last ``L`` grid states: :func:`delay_grid`
gives :math:`\\tau_s/dt = \\ell + f` and ``L``, :func:`delay_slots` the slots of the grid points
:math:`k - \\ell` and :math:`k - \\ell - 1`, :func:`delayed_state` the linear interpolation between them.
"""

from __future__ import annotations

import math

from petic_env.laws.primitives import HAVE_NUMBA, where

__all__ = ["ADDITIVE", "FORMS_READING_Z", "IMPULSE_FORMS", "IMPULSE_FORM_CODES", "RESET", "delay_grid", "form_code",
           "delay_slots", "delayed_state", "gains_in_box", "impulse_jump", "impulse_scale", "reads_z", "shielded_gains"]

#: Impulse forms, name -> compiled code (the branch of :func:`impulse_jump`; ``docs/conventions.md``).
IMPULSE_FORM_CODES: dict[str, int] = {"additive": 0, "reset": 1}
IMPULSE_FORMS = tuple(IMPULSE_FORM_CODES)
ADDITIVE, RESET = IMPULSE_FORM_CODES["additive"], IMPULSE_FORM_CODES["reset"]
#: The forms whose jump reads :math:`z(t_s^-)` (the ``z`` of :func:`impulse_jump`): the compiled drivers compute it
#: only for these (:func:`reads_z`), so a new form that reads ``z`` is declared here and nowhere else.
FORMS_READING_Z = ("reset",)
_Z_CODES = tuple(IMPULSE_FORM_CODES[f] for f in FORMS_READING_Z)  # compile-time constants in numba code


def reads_z(form):  # noqa: ANN001, ANN201
    """Whether the impulse form of code ``form`` reads :math:`z(t_s^-)` (:data:`FORMS_READING_Z`; numba-usable)."""
    for code in _Z_CODES:
        if form == code:
            return True
    return False


def form_code(name: str) -> int:
    """The compiled code of the impulse form ``name`` (:data:`IMPULSE_FORM_CODES`).

    Raises
    ------
    ConfigError
        For a name that is not a registered form.
    """
    from petic_env.errors import check_choice

    return IMPULSE_FORM_CODES[check_choice(name, "controller.impulse_form", IMPULSE_FORM_CODES)]


def impulse_scale(gain, weight):  # noqa: ANN001, ANN201
    """:math:`k_i e^{-\\alpha\\tau_i(t_s)}` (``weight`` from :func:`petic_env.laws.topology.energy_weight`)."""
    return gain * weight


def impulse_jump(u, scale, z, form):  # noqa: ANN001, ANN201
    """:math:`\\Delta z_j`: :math:`k_i U_{i,j}` (additive, (00)/(06)) or :math:`k_i U_{i,j} - z_j` (reset, (15)).

    ``u`` :math:`= (\\Theta_i e_i)_j`, ``scale`` :math:`= k_i e^{-\\alpha\\tau_i}`, ``z`` the coordinate
    before the jump (read only by the reset form), ``form`` a code of :data:`IMPULSE_FORM_CODES` (a bool
    ``reset`` flag is the same: ``False == ADDITIVE``, ``True == RESET``). No default branch: another code
    raises ``ValueError`` (the engines' plan check keeps it out of compiled code).
    """
    v = u * scale
    if form == 0:  # additive, (00)/(06)
        return v
    if form == 1:  # reset, (15)
        return v - z
    raise ValueError("laws.impulse.impulse_jump: no impulse form has this code (laws.impulse.IMPULSE_FORM_CODES)")


def delay_grid(actuation_delay: float, dt: float) -> tuple[int, float, int]:
    """:math:`\\tau_s/dt = \\ell + f` (``lag_int`` :math:`\\ell`, ``lag_frac`` :math:`f \\in [0, 1)`, snapped to 0
    within 1e-9) and the ring buffer's length ``L = ell + 2`` (0 without a delay)."""
    lag = actuation_delay / dt
    lag_int = int(math.floor(lag + 1e-9))
    lag_frac = lag - lag_int if lag - lag_int > 1e-9 else 0.0
    return lag_int, lag_frac, (lag_int + 2 if actuation_delay > 0 else 0)


def delay_slots(k, lag_int, L):  # noqa: ANN001, ANN201
    """Ring-buffer slots of the grid points :math:`k_0 = \\max(k - \\ell, 0)` and :math:`\\max(k_0 - 1, 0)` around
    :math:`t_k - \\tau_s` (state of grid step ``k`` in slot ``k % L``); ``k`` a step or an array of steps."""
    k0 = k - lag_int
    k0 = k0 * (k0 > 0)
    k1 = k0 - 1
    k1 = k1 * (k1 > 0)
    return k0 % L, k1 % L


def delayed_state(s0, s1, frac):  # noqa: ANN001, ANN201
    """:math:`S(t_k - \\tau_s) = (1 - f) S(t_{k_0}) + f S(t_{k_0 - 1})` (linear interpolation; ``s0`` exactly
    when :math:`f = 0`)."""
    if frac == 0.0:
        return s0
    return (1.0 - frac) * s0 + frac * s1


def gains_in_box(k, lo, hi):  # noqa: ANN001, ANN201
    """Whether a gain lies in the certified box :math:`[lo_i, hi_i]` (:func:`petic_env.shield.gain_box`)."""
    return (k >= lo) & (k <= hi)


def shielded_gains(k, in_box, k_certified):  # noqa: ANN001, ANN201
    """``shield="certified-gains"``: the proposed gains when the whole vector is in the box, else the certified ones."""
    return where(in_box, k, k_certified)


if HAVE_NUMBA:
    from numba.extending import register_jitable

    for _f in (reads_z, impulse_scale, impulse_jump, delay_slots, delayed_state, gains_in_box, shielded_gains):
        register_jitable(_f)
