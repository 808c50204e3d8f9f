"""Itô dynamics of leader and followers between impulses, and their SDE steps.

Both model levels stack the leader and the followers into one state
``S`` of shape ``(B, D)``, ``D = n_0 + sum n_i``, with block-diagonal drift and
diffusion:

.. math:: dS = [\\mathcal{C} S + F(S)]\\,dt + \\sum_r \\mathcal{D}_r S\\, d\\omega_r

* ``physical``: ``S = [x_0; x_1; ...; x_N]``, eqs. (01)-(02). The error
  :math:`z_i = x_i - \\Xi_i x_0 - \\bar x_i^*` is read off.
* ``analysis``: ``S = [x_0; z_1; ...; z_N]``, eq. (03)
  :math:`dz_i = [C_i z_i + f_i(z_i) + u_i]dt + D_i z_i\\,d\\omega`, which the
  theorems are about (eq. (05) is its image under :math:`\\Phi`). The leader is
  kept only to reconstruct :math:`x_i`; it does not enter :math:`z`. We take
  :math:`f_i(z) := f_{xi}(z)`, as the paper's example does
  (``docs/conventions.md``).

The two agree exactly when Assumption 2 holds, :math:`f \\equiv 0`,
:math:`C_i \\bar x_i^* = D_i \\bar x_i^* = 0` and the noise is ``shared`` (eq. (03)
is derived for one :math:`\\omega`). With ``independent`` noise the analysis level
drives :math:`z_i` by :math:`D_i z_i\\,d\\omega_i`, while the true error has
:math:`D_i x_i\\,d\\omega_i - \\Xi_i D_0 x_0\\,d\\omega_0`: the levels then differ
(``docs/conventions.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import block_diag

from petic_env.errors import ConfigError
from petic_env.laws import sde as law
from petic_env.nonlinearity import StackedNonlinearity
from petic_env.scenario import Scenario
from petic_env.virtual_state import VirtualSpace

__all__ = ["MODEL_LEVELS", "SCHEMES", "StackedModel", "euler_maruyama_step", "milstein_step"]

MODEL_LEVELS = ("analysis", "physical")
SCHEMES = law.SCHEMES


@dataclass(frozen=True, eq=False)
class StackedModel:
    """Block-diagonal stacked SDE of one model level (see module docstring).

    Attributes
    ----------
    A, G, G2
        Drift :math:`\\mathcal{C}`, diffusion :math:`\\mathcal{D}` and
        :math:`\\mathcal{D}^2` (for Milstein), each ``(D, D)``.
    f
        Stacked nonlinearity :math:`F`.
    noise_index
        ``(D,)``: the Wiener process driving each coordinate; ``n_noise`` of them.
    E, c
        Error read-out :math:`z = S E^T - c`, ``E`` is ``(sum n_i, D)``.
    R
        ``(D, sum n_i)``: where an impulse :math:`\\Delta z` enters the state.
    """

    level: str
    A: np.ndarray
    G: np.ndarray
    G2: np.ndarray
    f: StackedNonlinearity
    noise_index: np.ndarray
    n_noise: int
    E: np.ndarray
    c: np.ndarray
    R: np.ndarray
    n0: int
    space: VirtualSpace
    Xi: np.ndarray       # (sum n_i, n0) stacked Xi_i
    offset: np.ndarray   # (sum n_i,) stacked x_i^*
    initial_state: np.ndarray  # (D,)

    @classmethod
    def build(cls, scenario: Scenario, level: str = "analysis") -> StackedModel:
        """Assemble the stacked model of ``scenario`` at ``level`` (``analysis`` or ``physical``)."""
        if level not in MODEL_LEVELS:
            raise ConfigError("model", f"expected one of {MODEL_LEVELS}, got {level!r}")
        L, F = scenario.leader, scenario.followers
        n0 = L.dim
        dims = [f.dim for f in F]
        D = n0 + sum(dims)
        nz = sum(dims)
        A = block_diag(L.C, *[f.C for f in F])  # (D, D)
        G = block_diag(L.D, *[f.D for f in F])  # (D, D)
        offsets = np.concatenate([[0], n0 + np.cumsum([0] + dims[:-1])]).astype(int)
        f = StackedNonlinearity([L.nonlinearity] + [fo.nonlinearity for fo in F], offsets, D)
        if scenario.noise == "shared":
            noise_index = np.zeros(D, dtype=np.intp)
            n_noise = 1
        else:
            noise_index = np.repeat(np.arange(len(F) + 1), [n0] + dims).astype(np.intp)
            n_noise = len(F) + 1
        Xi = np.vstack([fo.Xi for fo in F])                       # (nz, n0)
        offset = np.concatenate([fo.offset for fo in F])          # (nz,)
        R = np.zeros((D, nz))
        R[n0:, :] = np.eye(nz)
        x_init = np.concatenate([L.initial_state] + [fo.initial_state for fo in F])
        z_init = x_init[n0:] - Xi @ L.initial_state - offset
        if level == "physical":
            E = np.hstack([-Xi, np.eye(nz)])
            c = offset.copy()
            init = x_init
        else:
            E = R.T.copy()
            c = np.zeros(nz)
            init = np.concatenate([L.initial_state, z_init])
        space = VirtualSpace([fo.Phi for fo in F], [fo.Theta for fo in F])
        return cls(level=level, A=A, G=G, G2=G @ G, f=f, noise_index=noise_index, n_noise=n_noise,
                   E=E, c=c, R=R, n0=n0, space=space, Xi=Xi, offset=offset, initial_state=init)

    @property
    def dim(self) -> int:
        return self.A.shape[0]

    def errors(self, S: np.ndarray) -> np.ndarray:
        """Stacked errors :math:`z` of shape ``(B, sum n_i)`` from states ``(B, D)``."""
        sel = _selection(self, "E")
        if sel is not None:  # analysis level: E = [0 I], c = 0 -- a slice, exactly S @ E.T - c
            return S[..., sel] - self.c
        return S @ self.E.T - self.c

    def virtual(self, S: np.ndarray) -> np.ndarray:
        """Virtual state :math:`y` (eq. (04)), shape ``(B, N, m)``."""
        z = self.errors(S)
        gather = _phi_gather(self)
        if gather is None:
            return self.space.to_virtual(z)
        idx, keep = gather  # Phi has one 1 per row or an empty row: y = z[idx] (0 where empty), exactly z @ Phi.T
        y = z[..., idx]
        if keep is not None:
            y *= keep
        return y.reshape(*z.shape[:-1], self.space.N, self.space.m)

    def physical(self, S: np.ndarray) -> np.ndarray:
        """Physical coordinates ``[x_0; x_1; ...]`` of shape ``(B, D)``.

        For the analysis level :math:`x_i = z_i + \\Xi_i x_0 + \\bar x_i^*`.
        """
        if self.level == "physical":
            return S
        x0 = S[:, :self.n0]
        return np.concatenate([x0, S[:, self.n0:] + x0 @ self.Xi.T + self.offset], axis=1)

    def expand_noise(self, dW: np.ndarray) -> np.ndarray:
        """Per-coordinate Wiener increments ``(B, D)`` (or ``(B, 1)`` when shared) from ``(B, n_noise)``."""
        return dW if self.n_noise == 1 else dW[:, self.noise_index]


def _selection(model: StackedModel, name: str) -> np.ndarray | slice | None:
    """A slice when ``model.<name>`` is ``[0 I]`` (cached on the frozen model), else None."""
    key = "_sel_" + name
    cached = model.__dict__.get(key, False)
    if cached is False:
        M = getattr(model, name)
        nz, D = M.shape
        cached = slice(D - nz, D) if (np.array_equal(M[:, D - nz:], np.eye(nz)) and not M[:, :D - nz].any()
                                      and not np.any(model.c)) else None
        object.__setattr__(model, key, cached)
    return cached


def _phi_gather(model: StackedModel) -> tuple[np.ndarray, np.ndarray | None] | None:
    """``(idx, keep)`` when every row of :math:`\\Phi` is a unit row or zero, so that ``z @ Phi.T == z[:, idx] * keep``."""
    cached = model.__dict__.get("_phi_gather", False)
    if cached is False:
        Phi = model.space.Phi
        ok = np.all((Phi == 0) | (Phi == 1)) and np.all((Phi == 1).sum(axis=1) <= 1)
        if ok:
            idx = np.where(Phi.any(axis=1), Phi.argmax(axis=1), 0).astype(np.intp)
            empty = ~Phi.any(axis=1)
            cached = (idx, (~empty).astype(np.float64) if empty.any() else None)
        else:
            cached = None
        object.__setattr__(model, "_phi_gather", cached)
    return cached


def euler_maruyama_step(model: StackedModel, S: np.ndarray, dW: np.ndarray, dt: float) -> np.ndarray:
    """One Euler-Maruyama step of the stacked SDE (:func:`petic_env.laws.sde.euler_maruyama`).

    .. math:: S_{k+1} = S_k + [\\mathcal{C} S_k + F(S_k)]\\,\\delta t + \\mathcal{D} S_k \\odot \\delta\\omega_k

    Parameters
    ----------
    S
        ``(B, D)`` states.
    dW
        ``(B, n_noise)`` Wiener increments, variance ``dt``.
    """
    drift = S @ model.A.T  # (B, D)
    if not model.f.is_zero:
        drift += model.f(S)
    return law.euler_maruyama(S, drift, S @ model.G.T, model.expand_noise(dW), dt)


def milstein_step(model: StackedModel, S: np.ndarray, dW: np.ndarray, dt: float) -> np.ndarray:
    """One Milstein step (:func:`petic_env.laws.sde.milstein`): Euler-Maruyama plus :math:`\\tfrac12 \\mathcal{D}^2 S (\\delta\\omega^2 - \\delta t)`.

    The diffusion :math:`\\mathcal{D}_r S` is linear and the blocks of
    different Wiener processes do not overlap (:math:`\\mathcal{D}_r\\mathcal{D}_q = 0`
    for :math:`r \\ne q`), so the noise is commutative and the Lévy areas drop:

    .. math::

        S_{k+1} = S_k^{EM} + \\tfrac12 \\sum_r \\mathcal{D}_r^2 S_k\\,(\\delta\\omega_{r,k}^2 - \\delta t)
    """
    drift = S @ model.A.T  # (B, D)
    if not model.f.is_zero:
        drift += model.f(S)
    return law.milstein(S, drift, S @ model.G.T, S @ model.G2.T, model.expand_noise(dW), dt)
