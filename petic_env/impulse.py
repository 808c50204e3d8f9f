"""Impulse laws (00) and (000) of the PETIC, in component and matrix form.

Component form (canonical, ``docs/conventions.md``): at an impulse instant
:math:`t_s` follower ``i`` jumps by

.. math::

    \\Delta z_i = k_i U_i, \\qquad
    U_i = e^{-\\alpha\\tau_i(t_s)} \\Theta_i \\Big[\\sum_j \\bar a_{ij}(y_i - y_j) + \\bar b_i y_i\\Big],

evaluated at :math:`y(t_s^-)` (eq. (00)) or :math:`y(t_s^- - \\tau_s)` (eq. (000)).
In the virtual space :math:`\\Delta y_i = \\Phi_i \\Delta z_i`. Two forms:

* ``additive``: :math:`y(t_s) = y(t_s^-) + \\Delta y` -- eq. (06), and what (000) implies;
* ``reset``: :math:`y(t_s) = \\Delta y` -- eq. (15) as printed.
"""

from __future__ import annotations

import numpy as np

from petic_env.errors import ConfigError
from petic_env.laws import impulse as law
from petic_env.topology import consensus_matrix
from petic_env.virtual_state import VirtualSpace

__all__ = ["consensus_bracket", "consensus_error", "impulse_basis", "impulse_increment", "impulse_matrix", "jump_matrix", "paper_matrix_form"]


def consensus_error(y: np.ndarray, adjacency: np.ndarray, pinning: np.ndarray) -> np.ndarray:
    """Bracket of eq. (00): :math:`e_i = \\sum_j \\bar a_{ij}(y_i - y_j) + \\bar b_i y_i`.

    Parameters
    ----------
    y
        ``(B, N, m)`` virtual states.

    Returns
    -------
    numpy.ndarray
        ``(B, N, m)``; equals :math:`((\\mathcal{L} + B) \\otimes I_m)\\, y` on agent-major ``y``.
    """
    return consensus_bracket(y, consensus_matrix(adjacency, pinning))


def consensus_bracket(y: np.ndarray, H: np.ndarray) -> np.ndarray:
    """:func:`consensus_error` with :math:`H = \\mathcal{L} + B` given (:func:`petic_env.topology.consensus_matrix`):
    ``y`` ``(B, N, m)``, ``H`` ``(N, N)`` or one per path ``(B, N, N)`` (a switching or proximity graph, a lossy
    channel: :func:`petic_env.laws.channel.consensus_bracket_batched`), returns ``(B, N, m)``."""
    if H.ndim == 3:
        from petic_env.laws.channel import consensus_bracket_batched

        return consensus_bracket_batched(y, H)
    return np.einsum("ij,bjm->bim", H, y)


def impulse_basis(space: VirtualSpace, y_hat: np.ndarray, H: np.ndarray) -> np.ndarray:
    """:math:`u = \\Theta_i e_i` per error coordinate, the bracket of (00)/(000) taken back to the followers'
    coordinates; ``y_hat`` ``(B, N, m)``, returns ``(B, sum n_i)``."""
    return space.from_virtual(consensus_bracket(y_hat, H))


def impulse_increment(space: VirtualSpace, y_hat: np.ndarray, gains: np.ndarray, weights: np.ndarray,
                      adjacency: np.ndarray, pinning: np.ndarray) -> np.ndarray:
    """:math:`k_i U_i` of eq. (00)/(000) in error coordinates, for every follower at once.

    Parameters
    ----------
    space
        The followers' :math:`\\Phi, \\Theta`.
    y_hat
        ``(B, N, m)`` virtual states the law acts on: :math:`y(t_s^-)` or :math:`y(t_s^- - \\tau_s)`.
    gains
        :math:`k_i`, shape ``(N,)`` or ``(B, N)``.
    weights
        :math:`e^{-\\alpha\\tau_i(t_s)}`, shape ``(N,)`` or ``(B, N)``.

    Returns
    -------
    numpy.ndarray
        :math:`[k_1 U_1; \\dots; k_N U_N]`, shape ``(B, sum n_i)``.
    """
    u = impulse_basis(space, y_hat, consensus_matrix(adjacency, pinning))  # (B, sum n_i)
    scale = np.broadcast_to(law.impulse_scale(np.asarray(gains), np.asarray(weights)), y_hat.shape[:2])  # (B, N)
    agent_of = np.repeat(np.arange(space.N), space.dims)
    return law.impulse_jump(u, scale[:, agent_of], 0.0, law.ADDITIVE)  # (B, sum n_i)


def impulse_matrix(space: VirtualSpace, gains: np.ndarray, weights: np.ndarray,
                   adjacency: np.ndarray, pinning: np.ndarray, form: str = "additive") -> np.ndarray:
    """Matrix form of the jump on the agent-major virtual state, equal to the component form.

    .. math::

        J = \\Phi\\, (\\mathrm{diag}\\{k_i e^{-\\alpha\\tau_i}\\} \\otimes_{n_i} I)\\, \\Theta\\,
            ((\\mathcal{L} + B) \\otimes I_m), \\qquad
        y(t_s) = (I + J)\\, y(t_s^-) \\ (\\text{additive}), \\quad y(t_s) = J\\, \\hat y \\ (\\text{reset})

    Returns :math:`I + J` for ``additive`` and :math:`J` for ``reset``; ``(Nm, Nm)``.
    """
    if form not in law.IMPULSE_FORMS:
        raise ConfigError("impulse_form", f"expected one of {law.IMPULSE_FORMS}, got {form!r}")
    H = consensus_matrix(adjacency, pinning)
    kw = law.impulse_scale(np.asarray(gains, dtype=np.float64), np.asarray(weights, dtype=np.float64))  # (N,)
    J = jump_matrix(space.Phi, space.Theta, space.dims, space.m, kw, H)  # (N m, N m)
    return np.eye(J.shape[0]) + J if form == "additive" else J


def jump_matrix(Phi: np.ndarray, Theta: np.ndarray, dims: list[int] | tuple[int, ...], m: int,
                scale: np.ndarray, H: np.ndarray) -> np.ndarray:
    """The component form (00) as one matrix on the agent-major virtual state.

    .. math:: J = \\Phi\\, (\\mathrm{diag}\\{s_i\\} \\otimes_{n_i} I)\\, \\Theta\\, (H \\otimes I_m)

    ``scale`` :math:`s_i` (:math:`k_i e^{-\\alpha\\tau_i}`, or :math:`k_i` in the theory's scaling), ``H`` the
    consensus matrix :math:`\\mathcal{L} + B` (or the printed :math:`H` for comparisons); ``(Nm, Nm)``.
    """
    Kn = np.diag(np.repeat(np.asarray(scale, dtype=np.float64), dims))  # (sum n_i, sum n_i)
    return Phi @ Kn @ Theta @ np.kron(H, np.eye(m))


def paper_matrix_form(space: VirtualSpace, gains: np.ndarray, weights: np.ndarray,
                      H: np.ndarray) -> np.ndarray:
    """Eq. (06) literally: :math:`e^{-\\alpha\\Gamma} K \\tilde H \\Phi\\Theta` with
    :math:`\\tilde H = I_m \\otimes H`, :math:`K = I_m \\otimes \\mathrm{diag}\\{k_i\\}`, mapped
    back to agent-major order.

    Kept to document the inconsistency (``docs/conventions.md``): here
    :math:`\\Phi\\Theta` acts before the coupling, so a UGV's virtual state picks
    up the UAVs' altitude components and leaves :math:`\\mathrm{range}(\\Phi_i)`.
    Returns the ``(Nm, Nm)`` increment matrix (without the identity).
    """
    N, m = space.N, space.m
    kw = law.impulse_scale(np.asarray(gains), np.asarray(weights))
    # permutation agent-major (i, c) -> component-major (c, i)
    perm = np.arange(N * m).reshape(N, m).T.ravel()
    Pm = np.eye(N * m)[perm]                                     # y_cm = Pm @ y_am
    K_cm = np.kron(np.eye(m), np.diag(kw))
    Ht = np.kron(np.eye(m), np.asarray(H, dtype=np.float64))
    return Pm.T @ K_cm @ Ht @ Pm @ space.Phi @ space.Theta
