"""The energy weight of the time-varying topology (section II-B, section IV, Assumptions 5 and 7).

.. math::

    \\tau_i(t) = \\tau + \\beta_i t + c\\, n_i(t), \\qquad
    a_{ij}(t) = \\bar a_{ij} e^{-\\alpha \\tau_i(t)}, \\quad b_i(t) = \\bar b_i e^{-\\alpha \\tau_i(t)}

(:math:`n_i(t)`: impulses of follower ``i`` so far, :math:`c = 0` in the paper's model).
The graph itself (:math:`\\mathcal{L}`, :math:`B`) is :mod:`petic_env.topology`.
"""

from __future__ import annotations

from petic_env.laws.primitives import HAVE_NUMBA, exp

__all__ = ["energy_consumption", "energy_weight"]


def energy_consumption(t, offset, power, updates, update_cost):  # noqa: ANN001, ANN201
    """:math:`\\tau_i(t) = \\tau + \\beta_i t + c\\, n_i(t)` (``offset`` :math:`\\tau`, ``power`` :math:`\\beta_i`)."""
    return offset + power * t + update_cost * updates


def energy_weight(alpha, consumption):  # noqa: ANN001, ANN201
    """:math:`e^{-\\alpha \\tau_i(t)}`, the factor of every edge into follower ``i``."""
    return exp(-alpha * consumption)


if HAVE_NUMBA:
    from numba.extending import register_jitable

    for _f in (energy_consumption, energy_weight):
        register_jitable(_f)
