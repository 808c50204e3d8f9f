"""Virtual state space (paper section II-D): :math:`y_i = \\Phi_i z_i`, :math:`z_i = \\Theta_i y_i`.

Stacked over followers, :math:`\\Phi = \\mathrm{diag}\\{\\Phi_1,\\dots,\\Phi_N\\}`
maps the stacked errors :math:`z \\in \\mathbb{R}^{\\sum n_i}` to the agent-major
virtual state :math:`y = [y_1^T, \\dots, y_N^T]^T \\in \\mathbb{R}^{Nm}`
(eq. (04)); :math:`\\Theta = \\mathrm{diag}\\{\\Theta_i\\}` maps back (Remark 4).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from petic_env.blocks import block_diag

__all__ = ["VirtualSpace"]


class VirtualSpace:
    """Block-diagonal :math:`\\Phi` and :math:`\\Theta` for a list of followers.

    Parameters
    ----------
    Phis
        :math:`\\Phi_i`, each ``(m, n_i)``.
    Thetas
        :math:`\\Theta_i`, each ``(n_i, m)``.
    """

    def __init__(self, Phis: Sequence[np.ndarray], Thetas: Sequence[np.ndarray]) -> None:
        self.m = Phis[0].shape[0]
        self.N = len(Phis)
        self.dims = [P.shape[1] for P in Phis]
        self.offsets = np.concatenate([[0], np.cumsum(self.dims)]).astype(int)
        self.Phi = block_diag(*Phis)      # (N m, sum n_i)
        self.Theta = block_diag(*Thetas)  # (sum n_i, N m)

    def to_virtual(self, z: np.ndarray) -> np.ndarray:
        """Eq. (04): :math:`y_i = \\Phi_i z_i` for ``z`` of shape ``(B, sum n_i)``; returns ``(B, N, m)``."""
        y = z @ self.Phi.T  # (B, N m)
        return y.reshape(*z.shape[:-1], self.N, self.m)

    def from_virtual(self, y: np.ndarray) -> np.ndarray:
        """Remark 4: :math:`z_i = \\Theta_i y_i` for ``y`` of shape ``(B, N, m)``; returns ``(B, sum n_i)``."""
        flat = y.reshape(*y.shape[:-2], self.N * self.m)  # (B, N m)
        return flat @ self.Theta.T

    def split(self, z: np.ndarray) -> list[np.ndarray]:
        """Per-follower views ``z_i`` of a stacked ``(..., sum n_i)`` array."""
        return [z[..., a:b] for a, b in zip(self.offsets[:-1], self.offsets[1:], strict=True)]
