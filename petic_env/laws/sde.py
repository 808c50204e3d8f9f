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

from petic_env.laws.primitives import HAVE_NUMBA, sin

__all__ = ["SCHEMES", "SCHEME_CODES", "euler_maruyama", "exogenous", "finite_bound", "horizon_steps", "milstein",
           "scheme_code", "sinusoid", "within_bound"]

#: Schemes, name -> code (the compiled row loops take ``milstein = code == SCHEME_CODES["milstein"]``, which
#: the engines' plan check, :func:`petic_env.laws.registry.check_implements`, only computes for these two).
SCHEME_CODES: dict[str, int] = {"euler": 0, "milstein": 1}
SCHEMES = tuple(SCHEME_CODES)


def scheme_code(name: str) -> int:
    """The code of the scheme ``name`` (:data:`SCHEME_CODES`).

    Raises
    ------
    ConfigError
        For a name that is not a registered scheme.
    """
    from petic_env.errors import check_choice

    return SCHEME_CODES[check_choice(name, "scheme", SCHEME_CODES)]


def horizon_steps(T: float, dt: float) -> int:
    """The steps of :math:`dt` that cover :math:`[0, T]`: :math:`\\lceil T/dt \\rceil` (at least 1; a ratio within
    1e-9 of an integer counts as that integer, so round-off in :math:`T/dt` adds no step)."""
    return max(1, math.ceil(T / dt - 1e-9))


def finite_bound(bound: float) -> float:
    """The divergence bound as :func:`within_bound` takes it: ``inf`` becomes the largest double, so that a bound
    of ``inf`` still stops non-finite values (``inf <= inf`` would hold)."""
    return min(float(bound), 1.7976931348623157e308)


def within_bound(x, bound):  # noqa: ANN001, ANN201
    """The divergence rule: a state entry ``x`` is within ``bound`` (:func:`finite_bound`) when
    :math:`|x| \\le` ``bound``; NaN and infinities are not. A path any of whose entries is not is stopped at its last
    state and flagged as diverged (every engine)."""
    return abs(x) <= bound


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


def exogenous(s_next, b, g_dw, dt):  # noqa: ANN001, ANN201
    """The state-independent terms of a step, added to the Euler-Maruyama or Milstein update ``s_next``:

    .. math:: S_{k+1} = S_{k+1}^{EM / Mil} + b(t_k)\\,\\delta t + (\\mathcal{G}\\,\\delta w^a_k)_d

    ``b`` :math:`= (\\mathcal{B} u_0(t_k))_d`, the maneuvering leader's input (:class:`petic_env.scenario.LeaderInput`)
    where it enters the stacked state (the drift at the step's left point, as the rest of the drift), and
    ``g_dw`` the additive process noise :math:`(\\mathcal{G}\\,\\delta w^a)_d` of the coordinate
    (``Follower.additive_noise``). Both are additive, so Euler-Maruyama gives the same terms whatever the scheme.
    Milstein: the additive term's own correction is zero (:math:`\\mathcal{G}` does not depend on :math:`S`); its
    mixed terms with the multiplicative noise, :math:`\\mathcal{D}_r\\mathcal{G}_a I_{(a, r)}`, are iterated
    integrals that the increments do not determine and are dropped, so with both kinds of noise on a coordinate
    the Milstein scheme keeps strong order 1/2 only (:mod:`petic_env.dynamics`).
    """
    return s_next + b * dt + g_dw


def sinusoid(amp, freq, phase, t):  # noqa: ANN001, ANN201
    """One sinusoid of the maneuvering leader's input: :math:`a_k \\sin(\\omega_k t + \\phi_k)`
    (:class:`petic_env.scenario.LeaderInput`)."""
    return amp * sin(freq * t + phase)


if HAVE_NUMBA:
    from numba.extending import register_jitable

    for _f in (euler_maruyama, milstein, within_bound, exogenous, sinusoid):
        register_jitable(_f)
