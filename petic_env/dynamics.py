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

Two extensions beyond the paper (issue 23), both off by default, and then nothing of them is computed or drawn:

* **Additive process noise** (``Follower.additive_noise`` :math:`G_i`): :math:`dx_i = [\\dots]dt + D_i x_i\\,d\\omega_i
  + G_i\\,dw^a_i` with an ``n_i``-dimensional Wiener process :math:`w^a_i` per follower, independent of each other
  and of :math:`\\omega`. The leader has none, so the error gets the same term,

  .. math:: dz_i = dx_i - \\Xi_i dx_0 = [\\dots]dt + D_i z_i\\,d\\omega + G_i\\,dw^a_i,

  at both levels (the stacked :math:`\\mathcal{G}` of shape ``(D, n_add)``, zero on the leader's rows). Its
  channels come after the multiplicative ones (``n_mult`` of them): ``dW`` is ``(B, n_mult + n_add)``, the
  followers' channels in order, ``n_i`` each for every follower with :math:`G_i \\ne 0`.
* **Maneuvering leader** (``Scenario.leader_input``, :class:`~petic_env.scenario.LeaderInput`):
  :math:`dx_0 = [C_0 x_0 + f_{x0}(x_0) + u_0(t)]dt + D_0 x_0\\,d\\omega`. The followers do not know :math:`u_0`,
  so

  .. math:: dz_i = [C_i z_i + f_i(z_i) + u_i - \\Xi_i u_0(t)]dt + D_i z_i\\,d\\omega,

  i.e. the stacked state gets :math:`\\mathcal{B}u_0(t)` with :math:`\\mathcal{B} = [I_{n_0}; -\\Xi]` (analysis) or
  :math:`[I_{n_0}; 0]` (physical), ``(D, n_0)``. The phases :math:`\\phi_k` of :math:`u_0` are drawn per path at
  reset (:func:`draw_phases`), before any Wiener increment.

Both enter a step as state-independent terms (:func:`petic_env.laws.sde.exogenous`):

.. math:: S_{k+1} = S_{k+1}^{EM/Mil} + \\mathcal{B}u_0(t_k)\\,\\delta t + \\mathcal{G}\\,\\delta w^a_k .

The additive noise has no Milstein correction of its own; its mixed terms with the multiplicative noise
(:math:`\\mathcal{D}_r\\mathcal{G}_a I_{(a,r)}`, iterated integrals the increments do not determine) are dropped, so
with both on a coordinate ``milstein`` has strong order 1/2, like Euler-Maruyama.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from petic_env.blocks import block_diag
from petic_env.errors import ConfigError
from petic_env.laws import sde as law
from petic_env.nonlinearity import StackedNonlinearity
from petic_env.scenario import LeaderInput, Scenario
from petic_env.virtual_state import VirtualSpace

__all__ = ["MODEL_LEVELS", "SCHEMES", "StackedModel", "active_input", "draw_phases", "euler_maruyama_step",
           "milstein_step", "noise_channels"]


def noise_channels(scenario: Scenario) -> tuple[int, int]:
    """``(n_mult, n_add)``: the multiplicative Wiener processes (1 shared, or one per agent) and the additive
    channels (``n_i`` per follower with :math:`G_i \\ne 0`); a step draws ``n_mult + n_add`` increments."""
    n_mult = 1 if scenario.noise == "shared" else scenario.num_followers + 1
    return n_mult, sum(f.dim for f in scenario.followers if f.has_additive_noise)


def active_input(scenario: Scenario) -> LeaderInput | None:
    """The scenario's :class:`~petic_env.scenario.LeaderInput` when some amplitude is not 0, else ``None``."""
    li = scenario.leader_input
    return li if li is not None and li.active else None


def draw_phases(leader_input: LeaderInput | None, rng: np.random.Generator, B: int) -> np.ndarray:
    """``(B, K)`` phases :math:`\\phi_k \\sim U[0, 2\\pi)` of ``B`` paths from ``rng`` (``rng.uniform``, path-major);
    ``(B, 0)`` and nothing drawn without an active input."""
    if leader_input is None or not leader_input.active:
        return np.zeros((B, 0))
    return rng.uniform(0.0, 2.0 * np.pi, size=(B, leader_input.size))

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
        ``(D,)``: the multiplicative Wiener process driving each coordinate (one of the first ``n_mult``
        channels); ``n_noise`` channels in all, the additive ones after them.
    E, c
        Error read-out :math:`z = S E^T - c`, ``E`` is ``(sum n_i, D)``.
    R
        ``(D, sum n_i)``: where an impulse :math:`\\Delta z` enters the state.
    n_mult, Gadd
        The multiplicative channels (the first ``n_mult`` of ``n_noise``) and the additive noise
        :math:`\\mathcal{G}`, ``(D, n_add)`` (module docstring); ``n_noise = n_mult + n_add``.
    leader_input, input_map
        The active :class:`~petic_env.scenario.LeaderInput` (or ``None``) and :math:`\\mathcal{B}`, ``(D, n0)``.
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
    n_mult: int = 1
    Gadd: np.ndarray | None = None        # (D, n_add)
    leader_input: LeaderInput | None = None
    input_map: np.ndarray | None = None   # (D, n0)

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
        else:
            noise_index = np.repeat(np.arange(len(F) + 1), [n0] + dims).astype(np.intp)
        n_mult, n_add = noise_channels(scenario)
        Gadd = np.zeros((D, n_add))                                 # (D, n_add), the followers' G_i
        ch = 0
        for k, fo in enumerate(F):
            if fo.has_additive_noise:
                r0 = offsets[k + 1]
                Gadd[r0:r0 + fo.dim, ch:ch + fo.dim] = fo.additive_noise
                ch += fo.dim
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
        input_map = np.zeros((D, n0))                               # (D, n0): [I; -Xi] or [I; 0]
        input_map[:n0] = np.eye(n0)
        if level == "analysis":
            input_map[n0:] = -Xi
        return cls(level=level, A=A, G=G, G2=G @ G, f=f, noise_index=noise_index, n_noise=n_mult + n_add,
                   E=E, c=c, R=R, n0=n0, space=space, Xi=Xi, offset=offset, initial_state=init,
                   n_mult=n_mult, Gadd=Gadd, leader_input=active_input(scenario), input_map=input_map)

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

    @property
    def n_add(self) -> int:
        """The additive noise channels (0: none drawn)."""
        return 0 if self.Gadd is None else self.Gadd.shape[1]

    def expand_noise(self, dW: np.ndarray) -> np.ndarray:
        """Per-coordinate multiplicative Wiener increments ``(B, D)`` (or ``(B, 1)`` when shared) from
        ``(B, n_noise)`` (the first ``n_mult`` channels)."""
        if self.n_mult == 1:
            return dW if self.n_noise == 1 else dW[:, :1]
        return dW[:, self.noise_index]

    def leader_drive(self, t: np.ndarray, phase: np.ndarray) -> np.ndarray:
        """:math:`u_0(t)` per path, ``(B, n0)``, from times ``(B,)`` and phases ``(B, K)``
        (:func:`petic_env.laws.sde.sinusoid`, summed per row in the order of the sinusoids)."""
        li = self.leader_input
        vals = law.sinusoid(li.amplitude, li.frequency, phase, np.asarray(t, float)[:, None])  # (B, K)
        u = np.zeros((vals.shape[0], self.n0))                                                 # (B, n0)
        for k, r in enumerate(li.rows):
            u[:, r] += vals[:, k]
        return u

    def exogenous(self, S_next: np.ndarray, dW: np.ndarray, dt: float, t: np.ndarray | None,
                  phase: np.ndarray | None) -> np.ndarray:
        """``S_next`` plus :math:`\\mathcal{B}u_0(t_k)\\,dt + \\mathcal{G}\\,\\delta w^a_k`
        (:func:`petic_env.laws.sde.exogenous`); ``S_next`` itself when both are off."""
        has_input = self.leader_input is not None
        if not self.n_add and not has_input:
            return S_next
        b = self.leader_drive(t, phase) @ self.input_map.T if has_input else 0.0     # (B, D)
        g = dW[:, self.n_mult:] @ self.Gadd.T if self.n_add else 0.0                  # (B, D)
        return law.exogenous(S_next, b, g, dt)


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


def euler_maruyama_step(model: StackedModel, S: np.ndarray, dW: np.ndarray, dt: float,
                        t: np.ndarray | None = None, phase: np.ndarray | None = None) -> np.ndarray:
    """One Euler-Maruyama step of the stacked SDE (:func:`petic_env.laws.sde.euler_maruyama`).

    .. math::

        S_{k+1} = S_k + [\\mathcal{C} S_k + F(S_k)]\\,\\delta t + \\mathcal{D} S_k \\odot \\delta\\omega_k
                  + \\mathcal{B}u_0(t_k)\\,\\delta t + \\mathcal{G}\\,\\delta w^a_k

    (the last two terms only with a leader input or additive noise, module docstring).

    Parameters
    ----------
    S
        ``(B, D)`` states.
    dW
        ``(B, n_noise)`` Wiener increments, variance ``dt``.
    t, phase
        ``(B,)`` times :math:`t_k` and ``(B, K)`` phases of the leader input (read only with one).
    """
    drift = S @ model.A.T  # (B, D)
    if not model.f.is_zero:
        drift += model.f(S)
    return model.exogenous(law.euler_maruyama(S, drift, S @ model.G.T, model.expand_noise(dW), dt), dW, dt, t, phase)


def milstein_step(model: StackedModel, S: np.ndarray, dW: np.ndarray, dt: float,
                  t: np.ndarray | None = None, phase: np.ndarray | None = None) -> np.ndarray:
    """One Milstein step (:func:`petic_env.laws.sde.milstein`): Euler-Maruyama plus :math:`\\tfrac12 \\mathcal{D}^2 S (\\delta\\omega^2 - \\delta t)`.

    The diffusion :math:`\\mathcal{D}_r S` is linear and the blocks of
    different Wiener processes do not overlap (:math:`\\mathcal{D}_r\\mathcal{D}_q = 0`
    for :math:`r \\ne q`), so the noise is commutative and the Lévy areas drop:

    .. math::

        S_{k+1} = S_k^{EM} + \\tfrac12 \\sum_r \\mathcal{D}_r^2 S_k\\,(\\delta\\omega_{r,k}^2 - \\delta t)

    The leader input and additive noise enter as in :func:`euler_maruyama_step`, with no correction (module
    docstring: the mixed terms of additive and multiplicative noise are dropped).
    """
    drift = S @ model.A.T  # (B, D)
    if not model.f.is_zero:
        drift += model.f(S)
    return model.exogenous(law.milstein(S, drift, S @ model.G.T, S @ model.G2.T, model.expand_noise(dW), dt),
                           dW, dt, t, phase)
