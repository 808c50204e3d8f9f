"""One step of the stacked Itô SDE between impulses, eqs. (01)-(03) and (05).

Both model levels stack the leader and the followers into one state :math:`S`
(:class:`petic_env.dynamics.StackedModel` assembles the block-diagonal drift
:math:`\\mathcal{C} = \\mathrm{diag}\\{C_0, C_1, \\dots\\}` and diffusion
:math:`\\mathcal{D} = \\mathrm{diag}\\{D_0, D_1, \\dots\\}` of (01)-(02), or of (03) for
the errors :math:`z_i`, whose image under :math:`\\Phi` is (05)):

.. math:: dS = [\\mathcal{C} S + F(S)]\\,dt + \\mathcal{D} S\\, d\\omega

Per coordinate, with ``drift`` :math:`= (\\mathcal{C}S + F(S))_d`, ``diffusion``
:math:`= (\\mathcal{D}S)_d`, ``diffusion2`` :math:`= (\\mathcal{D}^2 S)_d` and the
Wiener increment ``dw`` of the coordinate's process (variance ``dt``), the two
schemes are the functions below. The engines compute the products (dense,
sparse rows, generated lanes) and call these for the update.
"""

from __future__ import annotations

import math

from petic_env.laws.primitives import HAVE_NUMBA

__all__ = ["SCHEMES", "euler_maruyama", "horizon_steps", "milstein"]

SCHEMES = ("euler", "milstein")


def horizon_steps(T: float, dt: float) -> int:
    """The steps of :math:`dt` that cover :math:`[0, T]`: :math:`\\lceil T/dt \\rceil` (at least 1; a ratio within
    1e-9 of an integer counts as that integer, so round-off in :math:`T/dt` adds no step)."""
    return max(1, math.ceil(T / dt - 1e-9))


def euler_maruyama(s, drift, diffusion, dw, dt):  # noqa: ANN001, ANN201
    """Euler-Maruyama: :math:`S_{k+1} = S_k + (\\mathcal{C}S_k + F(S_k))\\,\\delta t + \\mathcal{D}S_k\\,\\delta\\omega_k`."""
    return s + drift * dt + diffusion * dw


def milstein(s, drift, diffusion, diffusion2, dw, dt):  # noqa: ANN001, ANN201
    """Milstein: Euler-Maruyama plus :math:`\\tfrac12 \\mathcal{D}^2 S_k\\,(\\delta\\omega_k^2 - \\delta t)`.

    The diffusion is linear and the blocks of different Wiener processes do not
    overlap (:math:`\\mathcal{D}_r\\mathcal{D}_q = 0` for :math:`r \\ne q`), so the noise
    is commutative and the Lévy areas drop.
    """
    return euler_maruyama(s, drift, diffusion, dw, dt) + 0.5 * diffusion2 * (dw * dw - dt)


if HAVE_NUMBA:
    from numba.extending import register_jitable

    for _f in (euler_maruyama, milstein):
        register_jitable(_f)
