"""Periodic event-triggering mechanism (PETM), eqs. (007) and (07).

The PETM looks at the virtual state only at sampling instants
:math:`\\iota\\Delta` and fires when

.. math::

    W(y(\\iota\\Delta)) > \\psi_1 W(y(0)) \\quad (\\text{first event, eq. } (007)), \\qquad
    W(y(t_s + \\iota\\Delta)) > \\psi_2 W(y(t_s)) \\quad (\\text{eq. } (07)),

with :math:`W(y(t)) = e^{\\gamma t} y^T(t) P y(t)` and :math:`y(t_s) = y(t_s^+)`
the state right after the impulse. Inter-event times are therefore whole
multiples of :math:`\\Delta` (no Zeno behaviour).
"""

from __future__ import annotations

import numpy as np

from petic_env.laws import trigger as law

__all__ = ["PeriodicEventTrigger", "lyapunov_W"]


def lyapunov_W(y: np.ndarray, P: np.ndarray, gamma: float, t: float | np.ndarray) -> np.ndarray:
    """:math:`W(y(t)) = e^{\\gamma t} y^T P y` (section III-A; :func:`petic_env.laws.trigger.lyapunov_W`).

    Parameters
    ----------
    y
        ``(B, N, m)`` or ``(B, N m)`` virtual states (agent-major).
    P
        ``(N m, N m)`` positive definite weight, or a scalar ``p`` for :math:`pI`.
    gamma
        :math:`\\gamma > 0`.
    t
        Time, scalar or ``(B,)``.

    Returns
    -------
    numpy.ndarray
        ``(B,)``.
    """
    flat = y.reshape(y.shape[0], -1)  # (B, N m)
    P = np.asarray(P)
    if P.ndim == 0:
        quad = float(P) * np.einsum("bk,bk->b", flat, flat)
    else:
        quad = np.einsum("bk,kl,bl->b", flat, P, flat)
    return law.lyapunov_W(quad, gamma, np.asarray(t))


class PeriodicEventTrigger:
    """Batched PETM state per path: :math:`W(y(t_s))` at the last event and the active :math:`\\psi`.

    Parameters
    ----------
    P, gamma
        :math:`P` and :math:`\\gamma` of :math:`W`.
    psi1, psi2
        :math:`\\psi_1` (eq. (007)) and :math:`\\psi_2` (eq. (07)); ``psi2`` may be
        ``(B,)`` to give each path its own threshold.
    """

    def __init__(self, P: np.ndarray, gamma: float, psi1: float, psi2: float | np.ndarray) -> None:
        self.P = np.asarray(P)
        self.gamma = float(gamma)
        self.psi1 = float(psi1)
        self.psi2 = psi2
        self.last_W: np.ndarray = np.empty(0)  # (B,) W(y(0)) or W(y(t_s^+))
        self.psi: np.ndarray = np.empty(0)     # (B,) psi_1 before the first event, then psi_2

    def W(self, y: np.ndarray, t: float | np.ndarray) -> np.ndarray:
        return lyapunov_W(y, self.P, self.gamma, t)

    @property
    def reference(self) -> np.ndarray:
        """Firing level :math:`\\psi W(y(t_s))`, ``(B,)``."""
        return self.psi * self.last_W

    def reset(self, y0: np.ndarray) -> None:
        """Start at :math:`t = 0` with level :math:`\\psi_1 W(y(0))` (eq. (007))."""
        W0, psi = law.initial_reference(self.W(y0, 0.0), self.gamma, self.psi1)  # W(y, 0) = y^T P y
        self.last_W, self.psi = W0, np.full(W0.shape, psi)

    def check(self, y: np.ndarray, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Evaluate the PETM at a sampling instant.

        Returns
        -------
        fire, W
            ``(B,)`` bool :math:`W(y(t^-)) > \\psi W(y(t_s))` and ``(B,)`` :math:`W(y(t^-))`.
        """
        W = self.W(y, t)
        return law.petm_fires(W, self.psi, self.last_W), W

    def after_impulse(self, fired: np.ndarray, y_post: np.ndarray, t: float | np.ndarray) -> None:
        """On the paths ``fired``: :math:`t_s := t`, level :math:`\\psi_2 W(y(t_s^+))` (eq. (07))."""
        self.last_W, self.psi = law.reference_after_event(
            fired, self.W(y_post, t), np.broadcast_to(np.asarray(self.psi2, dtype=float), fired.shape), self.last_W,
            self.psi)
