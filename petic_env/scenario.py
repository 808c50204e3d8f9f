"""Scenario and controller configuration (paper section II-III), validated and frozen.

A :class:`Scenario` is the physical system: a leader (eq. (01)), ``N``
followers of their own dimensions ``n_i`` (eq. (02)), the virtual-state maps
(eq. (04), Assumption 4), the graph :math:`(\\bar a_{ij}, \\bar b_i)`, the
energy model :math:`\\tau_i(t)` and the noise model. A :class:`ControllerConfig`
is one parameter set of the PETIC (eqs. (00), (007)-(07), (000)); a scenario
carries named presets of them (the paper's example has ``petic`` and
``petic-delay``).

Field names are descriptive; the docstrings map them to the paper's symbols.
Files (YAML or JSON) are documented in ``docs/scenario-format.md``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from petic_env.errors import (
    ConfigError,
    as_matrix,
    as_vector,
    check_float,
    check_int,
    check_keys,
    check_name,
    check_numeric,
)
from petic_env.laws import impulse as _impulse_law
from petic_env.nonlinearity import Nonlinearity

__all__ = [
    "ENERGY_MODELS",
    "IMPULSE_FORMS",
    "NOISE_MODELS",
    "Assumption2Report",
    "ControllerConfig",
    "Follower",
    "Leader",
    "LeaderInput",
    "Scenario",
    "axis_blocks_to_matrix",
    "axis_permutation",
]

NOISE_MODELS = ("shared", "independent")
ENERGY_MODELS = ("linear", "per_update")
IMPULSE_FORMS = _impulse_law.IMPULSE_FORMS  # the registry's names (laws.impulse.IMPULSE_FORM_CODES)
_TOL = 1e-9
#: Largest size of an ``{identity: n}`` / ``{scaled_identity: p, size: n}`` matrix in a file.
MAX_MATRIX_SIZE = 10_000


# ---------------------------------------------------------------------- helpers
def axis_permutation(n_axes: int) -> np.ndarray:
    """Permutation :math:`\\Pi` from per-axis order to ``[positions; velocities]`` order.

    The paper prints :math:`\\mathbb{C}_i, \\mathbb{D}_i` as per-axis 2x2 blocks
    acting on :math:`(\\eta_x, v_x, \\eta_y, v_y, \\dots)`, while
    :math:`\\Xi_i, \\Phi_i, \\Theta_i, \\bar f_i, \\bar x_i^*` use
    :math:`(\\eta_x, \\eta_y, \\dots, v_x, v_y, \\dots)`. With
    :math:`x_{pv} = \\Pi x_{axis}`, a matrix converts as :math:`\\Pi M \\Pi^T`.

    Returns
    -------
    numpy.ndarray
        ``(2 n_axes, 2 n_axes)`` permutation matrix.
    """
    n = 2 * n_axes
    Pi = np.zeros((n, n))
    for a in range(n_axes):
        Pi[a, 2 * a] = 1.0            # position of axis a
        Pi[n_axes + a, 2 * a + 1] = 1.0  # velocity of axis a
    return Pi


def axis_blocks_to_matrix(blocks: Sequence[Any], field_name: str = "blocks") -> np.ndarray:
    """Block-diagonal matrix from per-axis 2x2 blocks, converted to ``[positions; velocities]``.

    .. math:: M_{pv} = \\Pi\\, \\mathrm{diag}\\{M_x, M_y, \\dots\\}\\, \\Pi^T
    """
    if not isinstance(blocks, Sequence) or isinstance(blocks, str):
        raise ConfigError(field_name, f"expected a list of 2x2 blocks, got {blocks!r}")
    mats = [as_matrix(b, f"{field_name}[{k}]", (2, 2)) for k, b in enumerate(blocks)]
    if not mats:
        raise ConfigError(field_name, "expected at least one 2x2 block")
    n_axes = len(mats)
    M = np.zeros((2 * n_axes, 2 * n_axes))
    for a, b in enumerate(mats):
        M[2 * a:2 * a + 2, 2 * a:2 * a + 2] = b
    Pi = axis_permutation(n_axes)
    return Pi @ M @ Pi.T


def _matrix_from_data(value: Any, field_name: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A matrix from a file: a nested list, ``{"axis_blocks": [...]}``, ``{"identity": n}``
    or ``{"scaled_identity": p, "size": n}`` (``n <= MAX_MATRIX_SIZE``)."""
    if isinstance(value, Mapping):
        if "axis_blocks" in value:
            check_keys(value, ("axis_blocks",), field_name)
            M = axis_blocks_to_matrix(value["axis_blocks"], f"{field_name}.axis_blocks")
        elif "identity" in value:
            check_keys(value, ("identity",), field_name)
            M = np.eye(check_int(value["identity"], f"{field_name}.identity", 1, MAX_MATRIX_SIZE))
        elif "scaled_identity" in value:
            check_keys(value, ("scaled_identity", "size"), field_name, required=("size",))
            M = (check_float(value["scaled_identity"], f"{field_name}.scaled_identity")
                 * np.eye(check_int(value["size"], f"{field_name}.size", 1, MAX_MATRIX_SIZE)))
        else:
            raise ConfigError(field_name, "expected a nested list or one of the keys "
                              "'axis_blocks', 'identity', 'scaled_identity'")
        return as_matrix(M, field_name, shape)
    return as_matrix(value, field_name, shape)


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _number(value: Any, field_name: str) -> float:
    """``value`` as a float; a string (``'1e3'``), bytes or a bool is refused, not converted."""
    if isinstance(value, str | bytes | bytearray | bool | np.bool_):
        check_numeric(value, field_name)  # raises naming the kind of value
    try:
        return float(value)
    except (TypeError, ValueError, OverflowError):
        raise ConfigError(field_name, f"expected a number, got {_short(value)}") from None


def _readonly(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr, dtype=np.float64)
    arr.setflags(write=False)
    return arr


# ---------------------------------------------------------------------- agents
@dataclass(frozen=True, eq=False)
class Leader:
    """Leader of eq. (01): :math:`dx_0 = [C_0 x_0 + f_{x0}(x_0)]dt + D_0 x_0\\, d\\omega`.

    Parameters
    ----------
    C, D
        :math:`C_0, D_0`, shape ``(n0, n0)``.
    initial_state
        :math:`x_0(0)`, shape ``(n0,)``.
    nonlinearity
        :math:`f_{x0}` from :mod:`petic_env.nonlinearity`.
    name
        Label used in plots; a safe name (:data:`~petic_env.errors.NAME_PATTERN`).
    """

    C: np.ndarray
    D: np.ndarray
    initial_state: np.ndarray
    nonlinearity: Nonlinearity = field(default_factory=Nonlinearity)
    name: str = "leader"

    def __post_init__(self) -> None:
        check_name(self.name, "leader.name")
        if not isinstance(self.nonlinearity, Nonlinearity):
            raise ConfigError("leader.nonlinearity", f"expected a Nonlinearity, got {_short(self.nonlinearity)}")
        C = as_matrix(self.C, "leader.C")
        n0 = C.shape[0]
        if C.shape != (n0, n0):
            raise ConfigError("leader.C", f"expected a square matrix, got shape {C.shape}")
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "D", as_matrix(self.D, "leader.D", (n0, n0)))
        object.__setattr__(self, "initial_state", as_vector(self.initial_state, "leader.initial_state", n0))
        self.nonlinearity.validate_dim(n0, "leader.nonlinearity")

    @property
    def dim(self) -> int:
        """:math:`n_0`."""
        return self.C.shape[0]


@dataclass(frozen=True, eq=False)
class Follower:
    """Follower ``i`` of eq. (02) with its virtual-state maps (eq. (04)).

    .. math:: dx_i = [C_i x_i + f_{xi}(x_i) + u_i]dt + D_i x_i\\, d\\omega_i

    Parameters
    ----------
    name
        Agent name (``uav_0``); also the PettingZoo agent id and part of file names, so a safe
        name (:data:`~petic_env.errors.NAME_PATTERN`: ASCII letters, digits, ``_ . + -``, no ``..``).
    kind
        Agent kind (``uav``, ``ugv``, ...), used for naming and policies per kind; a safe name too.
    C, D
        :math:`C_i, D_i`, shape ``(n_i, n_i)``.
    Xi
        :math:`\\Xi_i`, shape ``(n_i, n_0)`` (Assumption 2).
    Phi
        :math:`\\Phi_i`, shape ``(m, n_i)``, rank :math:`n_i` (Assumption 4).
    Theta
        :math:`\\Theta_i`, shape ``(n_i, m)``, with :math:`\\Theta_i \\Phi_i = I` (Assumption 4).
    offset
        Desired relative state :math:`\\bar x_i^*`, shape ``(n_i,)``; the error is
        :math:`z_i = x_i - \\Xi_i x_0 - \\bar x_i^*`.
    initial_state
        :math:`x_i(0)`, shape ``(n_i,)``.
    nonlinearity
        :math:`f_{xi}`.
    power
        :math:`\\beta_i \\ge 0` of the energy model :math:`\\tau_i(t) = \\tau + \\beta_i t`.
    additive_noise
        :math:`G_i`, shape ``(n_i, n_i)``, or ``None`` (default: no additive noise): the follower's
        additive process noise, :math:`dx_i = [\\dots]dt + D_i x_i\\,d\\omega_i + G_i\\,dw^a_i` with
        :math:`w^a_i` an ``n_i``-dimensional Wiener process of its own (independent of every other)
        (:mod:`petic_env.dynamics`). An all-zero :math:`G_i` is the same as ``None``.
    """

    name: str
    kind: str
    C: np.ndarray
    D: np.ndarray
    Xi: np.ndarray
    Phi: np.ndarray
    Theta: np.ndarray
    offset: np.ndarray
    initial_state: np.ndarray
    nonlinearity: Nonlinearity = field(default_factory=Nonlinearity)
    power: float = 0.0
    additive_noise: np.ndarray | None = None

    def __post_init__(self) -> None:
        check_name(self.name, "follower.name")
        f = f"followers[{self.name}]"
        check_name(self.kind, f"{f}.kind")
        if not isinstance(self.nonlinearity, Nonlinearity):
            raise ConfigError(f"{f}.nonlinearity", f"expected a Nonlinearity, got {_short(self.nonlinearity)}")
        C = as_matrix(self.C, f"{f}.C")
        n = C.shape[0]
        if C.shape != (n, n):
            raise ConfigError(f"{f}.C", f"expected a square matrix, got shape {C.shape}")
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "D", as_matrix(self.D, f"{f}.D", (n, n)))
        Xi = as_matrix(self.Xi, f"{f}.Xi")
        if Xi.shape[0] != n:
            raise ConfigError(f"{f}.Xi", f"expected shape ({n}, n0), got {Xi.shape}")
        object.__setattr__(self, "Xi", Xi)
        Phi = as_matrix(self.Phi, f"{f}.Phi")
        m = Phi.shape[0]
        if Phi.shape[1] != n:
            raise ConfigError(f"{f}.Phi", f"expected shape (m, {n}), got {Phi.shape}")
        if m < n:
            raise ConfigError(f"{f}.Phi", f"virtual dimension m = {m} must be >= n_i = {n}")
        rank = int(np.linalg.matrix_rank(Phi))
        if rank != n:
            raise ConfigError(f"{f}.Phi", f"expected rank(Phi_i) = n_i = {n} (Assumption 4), got {rank}")
        object.__setattr__(self, "Phi", Phi)
        Theta = as_matrix(self.Theta, f"{f}.Theta", (n, m))
        err = float(np.abs(Theta @ Phi - np.eye(n)).max())
        if err > 1e-9:
            raise ConfigError(f"{f}.Theta", f"expected Theta_i Phi_i = I_{n} (Assumption 4); "
                              f"max deviation {err:.3g}")
        object.__setattr__(self, "Theta", Theta)
        object.__setattr__(self, "offset", as_vector(self.offset, f"{f}.offset", n))
        object.__setattr__(self, "initial_state", as_vector(self.initial_state, f"{f}.initial_state", n))
        self.nonlinearity.validate_dim(n, f"{f}.nonlinearity")
        power = check_float(self.power, f"{f}.power", 0.0, what="a finite beta_i >= 0")
        object.__setattr__(self, "power", power)
        if self.additive_noise is not None:
            object.__setattr__(self, "additive_noise", as_matrix(self.additive_noise, f"{f}.additive_noise", (n, n)))

    @property
    def has_additive_noise(self) -> bool:
        """Whether :math:`G_i \\ne 0` (only then does the follower get additive noise channels)."""
        return self.additive_noise is not None and bool(np.any(self.additive_noise != 0))

    @property
    def dim(self) -> int:
        """:math:`n_i`."""
        return self.C.shape[0]


@dataclass(frozen=True, eq=False)
class LeaderInput:
    """A maneuvering leader: a smooth, seeded input :math:`u_0(t)` in eq. (01),

    .. math::

        dx_0 = [C_0 x_0 + f_{x0}(x_0) + u_0(t)]\\,dt + D_0 x_0\\, d\\omega, \\qquad
        u_0(t) = \\sum_k a_k \\sin(\\omega_k t + \\phi_k)\\, e_{r_k},

    ``K`` sinusoids, sinusoid ``k`` on state row :math:`r_k` of :math:`x_0` (a row may carry several). The
    phases :math:`\\phi_k` are drawn uniformly on :math:`[0, 2\\pi)` per sample path / episode at reset from that
    path's generator (:mod:`petic_env.dynamics`, :func:`draw_phases`): the same seed gives the same maneuver. The
    followers do not know :math:`u_0`, so the error :math:`z_i = x_i - \\Xi_i x_0 - \\bar x_i^*` gets the drift
    :math:`-\\Xi_i u_0(t)` (:class:`petic_env.dynamics.StackedModel`). File key: ``leader_input:
    {amplitude: [...], frequency: [...], rows: [...]}`` (``docs/scenario-format.md``).

    Parameters
    ----------
    amplitude
        :math:`a_k`, shape ``(K,)``, finite.
    frequency
        :math:`\\omega_k \\ge 0` (rad/s), shape ``(K,)``.
    rows
        :math:`r_k`, shape ``(K,)``, integers in ``[0, n_0)`` (checked by :class:`Scenario`).
    """

    amplitude: np.ndarray
    frequency: np.ndarray
    rows: np.ndarray

    def __post_init__(self) -> None:
        a = as_vector(self.amplitude, "leader_input.amplitude")
        K = a.shape[0]
        if K < 1:
            raise ConfigError("leader_input.amplitude", "expected at least one sinusoid")
        w = as_vector(self.frequency, "leader_input.frequency", K)
        if np.any(w < 0):
            raise ConfigError("leader_input.frequency", f"expected omega_k >= 0, got {w.tolist()}")
        r = as_vector(self.rows, "leader_input.rows", K)  # numbers only, finite, K of them
        if np.any(r != np.round(r)) or np.any(np.abs(r) > MAX_MATRIX_SIZE):
            raise ConfigError("leader_input.rows", f"expected {K} integer state rows, got {_short(self.rows)}")
        r = r.astype(np.int64)
        r.setflags(write=False)
        object.__setattr__(self, "amplitude", a)
        object.__setattr__(self, "frequency", w)
        object.__setattr__(self, "rows", r)

    @property
    def size(self) -> int:
        """``K``, the number of sinusoids."""
        return int(self.amplitude.shape[0])

    @property
    def active(self) -> bool:
        """Whether some :math:`a_k \\ne 0` (only then are phases drawn and the input applied)."""
        return bool(np.any(self.amplitude != 0))

    @classmethod
    def from_dict(cls, data: Any) -> LeaderInput:
        if not isinstance(data, Mapping):
            raise ConfigError("leader_input", f"expected a mapping with keys amplitude, frequency, rows, got "
                              f"{_short(data)}")
        check_keys(data, ("amplitude", "frequency", "rows"), "leader_input",
                   required=("amplitude", "frequency", "rows"))
        return cls(amplitude=data["amplitude"], frequency=data["frequency"], rows=data["rows"])

    def to_dict(self) -> dict[str, Any]:
        return {"amplitude": self.amplitude.tolist(), "frequency": self.frequency.tolist(),
                "rows": self.rows.tolist()}


# ---------------------------------------------------------------------- controller
@dataclass(frozen=True, eq=False)
class ControllerConfig:
    """One PETIC parameter set (eqs. (00), (007), (07), (000)).

    ==========================  =====================  ===============================
    field                       symbol                 meaning
    ==========================  =====================  ===============================
    ``gains``                   :math:`k_i` / :math:`\\tilde k_i`   impulse gain per follower
    ``alpha``                   :math:`\\alpha`        energy sensitivity of the topology
    ``energy_offset``           :math:`\\tau`          :math:`\\tau_i(t) = \\tau + \\beta_i t`
    ``trigger_weight``          :math:`P`              :math:`W(y) = e^{\\gamma t} y^T P y`
    ``sampling_period``         :math:`\\Delta`        PETM sampling period
    ``initial_threshold``       :math:`\\psi_1`        first-event threshold, eq. (007)
    ``trigger_threshold``       :math:`\\psi_2`        threshold, eq. (07)
    ``decay_rate``              :math:`\\gamma`        rate in :math:`W`
    ``actuation_delay``         :math:`\\tau_s`        delay of eq. (000); 0 for eq. (00)
    ``impulse_form``            --                     ``additive`` (eq. (06)) or ``reset`` (printed eq. (15))
    ``trigger_offset``          :math:`\\varepsilon`   mixed threshold: fire when :math:`W > \\psi W(y(t_s)) + \\varepsilon`
                                                       (:math:`\\varepsilon \\ge 0`, default 0: eqs. (007)/(07))
    ==========================  =====================  ===============================

    ``trigger_offset`` :math:`\\varepsilon > 0` is the mixed (relative plus absolute) threshold of ETC
    practice (:func:`petic_env.laws.trigger.petm_fires`); Theorems 1-2 cover only :math:`\\varepsilon = 0`, so a
    preset with :math:`\\varepsilon > 0` gets no certificate (:func:`petic_env.shield.certify` refuses it, the safe
    modes with it; :func:`petic_env.theory.applicability_warnings` warns).

    ``trigger_weight`` is a scalar ``p`` (meaning :math:`P = pI_{mN}`) or an
    ``(mN, mN)`` symmetric positive definite matrix; its size is checked
    against the scenario by :meth:`Scenario.validate_controller`. ``name``
    (the preset name) becomes part of file names: a safe name
    (:data:`~petic_env.errors.NAME_PATTERN`). Numbers must be numbers (a string
    ``'0.5'`` is refused).
    """

    gains: np.ndarray
    alpha: float
    energy_offset: float
    trigger_weight: np.ndarray
    sampling_period: float
    initial_threshold: float
    trigger_threshold: float
    decay_rate: float
    actuation_delay: float = 0.0
    impulse_form: str = "additive"
    name: str = "custom"
    trigger_offset: float = 0.0

    def __post_init__(self) -> None:
        check_name(self.name, "controller.name")
        object.__setattr__(self, "gains", as_vector(self.gains, "controller.gains"))
        for fname in ("alpha", "energy_offset", "sampling_period", "initial_threshold",
                      "trigger_threshold", "decay_rate", "actuation_delay", "trigger_offset"):
            v = _number(getattr(self, fname), f"controller.{fname}")
            if not math.isfinite(v):
                raise ConfigError(f"controller.{fname}", f"expected a finite number, got {v}")
            object.__setattr__(self, fname, v)
        if self.alpha < 0:
            raise ConfigError("controller.alpha", f"expected alpha >= 0, got {self.alpha}")
        if self.energy_offset < 0:
            raise ConfigError("controller.energy_offset", f"expected tau >= 0, got {self.energy_offset}")
        if self.sampling_period <= 0:
            raise ConfigError("controller.sampling_period",
                              f"expected Delta > 0, got {self.sampling_period}")
        if self.initial_threshold < 1:
            raise ConfigError("controller.initial_threshold",
                              f"expected psi_1 >= 1, got {self.initial_threshold}")
        if self.trigger_threshold < 1:
            raise ConfigError("controller.trigger_threshold",
                              f"expected psi_2 >= 1, got {self.trigger_threshold}")
        if self.decay_rate <= 0:
            raise ConfigError("controller.decay_rate", f"expected gamma > 0, got {self.decay_rate}")
        if self.trigger_offset < 0:
            raise ConfigError("controller.trigger_offset",
                              f"expected epsilon >= 0 (the PETM's mixed threshold), got {self.trigger_offset}")
        if self.actuation_delay < 0:
            raise ConfigError("controller.actuation_delay",
                              f"expected tau_s >= 0, got {self.actuation_delay}")
        if self.actuation_delay >= self.sampling_period:
            raise ConfigError("controller.actuation_delay",
                              f"expected tau_s < Delta (Assumption 8), got tau_s = "
                              f"{self.actuation_delay} >= Delta = {self.sampling_period}")
        if not isinstance(self.impulse_form, str) or self.impulse_form not in IMPULSE_FORMS:
            raise ConfigError("controller.impulse_form",
                              f"expected one of {IMPULSE_FORMS}, got {_short(self.impulse_form)}")
        check_numeric(self.trigger_weight, "controller.trigger_weight")
        try:
            P = np.array(self.trigger_weight, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            raise ConfigError("controller.trigger_weight", "expected a number p (P = p I) or a square matrix, "
                              f"got {_short(self.trigger_weight)}") from None
        if P.ndim == 0:
            if not (math.isfinite(float(P)) and float(P) > 0):
                raise ConfigError("controller.trigger_weight",
                                  f"expected P = p I with p > 0 (positive definite), got p = {float(P)}")
        elif P.ndim == 2 and P.shape[0] == P.shape[1]:
            if not np.all(np.isfinite(P)):
                raise ConfigError("controller.trigger_weight", "expected finite entries")
            if np.abs(P - P.T).max() > 1e-9 * max(1.0, np.abs(P).max()):
                raise ConfigError("controller.trigger_weight", "expected a symmetric matrix P")
            P = 0.5 * (P + P.T)  # exactly symmetric: every engine may read either triangle
            lmin = float(np.linalg.eigvalsh(P).min())
            if lmin <= 0:
                raise ConfigError("controller.trigger_weight",
                                  f"expected P positive definite, smallest eigenvalue is {lmin:.3g}")
        else:
            raise ConfigError("controller.trigger_weight",
                              f"expected a scalar or a square matrix, got shape {P.shape}")
        object.__setattr__(self, "trigger_weight", _readonly(P))

    def weight_matrix(self, dim: int) -> np.ndarray:
        """:math:`P` as a ``(dim, dim)`` matrix."""
        P = self.trigger_weight
        return float(P) * np.eye(dim) if P.ndim == 0 else np.array(P)

    def replace(self, **changes: Any) -> ControllerConfig:
        """A copy with some fields changed (validated again)."""
        data = {k: getattr(self, k) for k in self.__dataclass_fields__}
        unknown = sorted(set(changes) - set(data))
        if unknown:
            raise ConfigError(f"controller.{unknown[0]}", f"unknown field; expected one of {sorted(data)}")
        data.update(changes)
        return ControllerConfig(**data)

    _KEYS = ("gains", "alpha", "energy_offset", "trigger_weight", "sampling_period",
             "initial_threshold", "trigger_threshold", "decay_rate", "actuation_delay",
             "impulse_form", "trigger_offset")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], name: str = "custom") -> ControllerConfig:
        field_name = f"controllers.{name}"
        check_keys(data, cls._KEYS, field_name,
                   required=("gains", "alpha", "energy_offset", "trigger_weight", "sampling_period",
                             "initial_threshold", "trigger_threshold", "decay_rate"))
        kw = dict(data)
        P = kw["trigger_weight"]
        if isinstance(P, Mapping):
            kw["trigger_weight"] = _matrix_from_data(P, f"{field_name}.trigger_weight")
        try:
            return cls(name=name, **kw)
        except ConfigError as exc:
            raise ConfigError(exc.field.replace("controller", field_name, 1),
                              str(exc).split(": ", 1)[1]) from None

    def to_dict(self) -> dict[str, Any]:
        """Plain mapping that :meth:`from_dict` reads back (``trigger_offset`` only when not 0, so the files of
        presets without it are unchanged)."""
        d: dict[str, Any] = {}
        for k in self._KEYS:
            v = getattr(self, k)
            if k == "trigger_offset" and v == 0:
                continue
            d[k] = v.tolist() if isinstance(v, np.ndarray) else v
        return d


# ---------------------------------------------------------------------- scenario
@dataclass(frozen=True)
class Assumption2Report:
    """Residuals of Assumption 2, :math:`\\Xi_i C_0 = C_i \\Xi_i` and :math:`\\Xi_i D_0 = D_i \\Xi_i`."""

    drift_residual: tuple[float, ...]
    diffusion_residual: tuple[float, ...]

    @property
    def holds(self) -> bool:
        return all(r <= 1e-9 for r in self.drift_residual + self.diffusion_residual)

    def per_agent(self) -> list[bool]:
        return [a <= 1e-9 and b <= 1e-9 for a, b in zip(self.drift_residual,
                                                        self.diffusion_residual, strict=True)]


@dataclass(frozen=True, eq=False)
class Scenario:
    """The fully heterogeneous stochastic MAS of section II.

    Parameters
    ----------
    leader
        :class:`Leader`, eq. (01).
    followers
        :class:`Follower` s, eq. (02).
    adjacency
        :math:`[\\bar a_{ij}]`, shape ``(N, N)``, non-negative, zero diagonal.
        ``adjacency[i, j] > 0`` means follower ``i`` receives from ``j``.
    pinning
        :math:`\\bar b_i \\ge 0`, shape ``(N,)``, not all zero (:math:`B \\ne 0`).
    noise
        ``shared``: one scalar Wiener process :math:`\\omega` drives the leader and
        every follower (the paper). ``independent``: one per agent.
    energy_model
        ``linear``: :math:`\\tau_i(t) = \\tau + \\beta_i t` (the paper).
        ``per_update``: :math:`\\tau_i(t) = \\tau + \\beta_i t + c\\, n_i(t)` with
        :math:`n_i(t)` the impulses agent ``i`` has taken and ``c = update_cost``,
        so the weights react to how often an agent communicates (this breaks
        Assumption 1; the theorems do not cover it).
    update_cost
        :math:`c \\ge 0` of the ``per_update`` model.
    dt
        Integration step.
    horizon
        Default simulated time :math:`T`.
    controllers
        Named :class:`ControllerConfig` presets (the names are safe names,
        :data:`~petic_env.errors.NAME_PATTERN`: they become part of file names).
    name
        Scenario name, a safe name.
    description
        Free text.
    leader_input
        A :class:`LeaderInput` (the maneuvering leader's :math:`u_0(t)`), or ``None`` (default: eq. (01)).
    """

    leader: Leader
    followers: tuple[Follower, ...]
    adjacency: np.ndarray
    pinning: np.ndarray
    noise: str = "shared"
    energy_model: str = "linear"
    update_cost: float = 0.0
    dt: float = 0.003
    horizon: float = 5.0
    controllers: Mapping[str, ControllerConfig] = field(default_factory=dict)
    name: str = "custom"
    description: str = ""
    leader_input: LeaderInput | None = None

    def __post_init__(self) -> None:
        check_name(self.name, "name")
        if not isinstance(self.description, str):
            raise ConfigError("description", f"expected a text, got {type(self.description).__name__}")
        if not isinstance(self.leader, Leader):
            raise ConfigError("leader", f"expected a Leader, got {_short(self.leader)}")
        if isinstance(self.followers, str | bytes | Mapping) or not isinstance(self.followers, Sequence):
            raise ConfigError("followers", f"expected a sequence of Follower, got {_short(self.followers)}")
        followers = tuple(self.followers)
        if not followers:
            raise ConfigError("followers", "expected at least one follower")
        for k, f in enumerate(followers):
            if not isinstance(f, Follower):
                raise ConfigError(f"followers[{k}]", f"expected a Follower, got {_short(f)}")
        object.__setattr__(self, "followers", followers)
        names = [f.name for f in followers]
        if len(set(names)) != len(names):
            raise ConfigError("followers", f"agent names must be unique, got {names}")
        n0 = self.leader.dim
        m = followers[0].Phi.shape[0]
        if self.leader_input is not None:
            if not isinstance(self.leader_input, LeaderInput):
                raise ConfigError("leader_input", f"expected a LeaderInput, got {_short(self.leader_input)}")
            bad = self.leader_input.rows[(self.leader_input.rows < 0) | (self.leader_input.rows >= n0)]
            if bad.size:
                raise ConfigError("leader_input.rows", f"expected state rows of the leader in [0, {n0}), got "
                                  f"{bad.tolist()}")
        for f in followers:
            if f.Xi.shape != (f.dim, n0):
                raise ConfigError(f"followers[{f.name}].Xi", f"expected shape ({f.dim}, {n0}), got {f.Xi.shape}")
            if f.Phi.shape[0] != m:
                raise ConfigError(f"followers[{f.name}].Phi",
                                  f"all followers share the virtual dimension m = {m}; got {f.Phi.shape[0]}")
        N = len(followers)
        A = as_matrix(self.adjacency, "adjacency", (N, N))
        if np.any(A < 0):
            raise ConfigError("adjacency", "expected non-negative weights a_ij >= 0")
        if np.any(np.diag(A) != 0):
            raise ConfigError("adjacency", f"expected a_ii = 0, got diagonal {np.diag(A).tolist()}")
        object.__setattr__(self, "adjacency", A)
        b = as_vector(self.pinning, "pinning", N)
        if np.any(b < 0):
            raise ConfigError("pinning", "expected non-negative weights b_i >= 0")
        if not np.any(b > 0):
            raise ConfigError("pinning", "expected B != 0: at least one follower must hear the leader")
        object.__setattr__(self, "pinning", b)
        if self.noise not in NOISE_MODELS:
            raise ConfigError("noise", f"expected one of {NOISE_MODELS}, got {self.noise!r}")
        if self.energy_model not in ENERGY_MODELS:
            raise ConfigError("energy_model", f"expected one of {ENERGY_MODELS}, got {self.energy_model!r}")
        for fname in ("update_cost", "dt", "horizon"):
            object.__setattr__(self, fname, _number(getattr(self, fname), fname))
        if not (math.isfinite(self.update_cost) and self.update_cost >= 0):
            raise ConfigError("update_cost", f"expected c >= 0, got {self.update_cost}")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ConfigError("dt", f"expected dt > 0, got {self.dt}")
        if not (math.isfinite(self.horizon) and self.horizon > 0):
            raise ConfigError("horizon", f"expected horizon > 0, got {self.horizon}")
        if self.dt > self.horizon:
            raise ConfigError("dt", f"expected dt <= horizon = {self.horizon:g} (a grid of at least one whole "
                              f"step), got dt = {self.dt:g}")
        if not isinstance(self.controllers, Mapping):
            raise ConfigError("controllers", f"expected a mapping of preset names to ControllerConfig, got "
                              f"{_short(self.controllers)}")
        ctrls = dict(self.controllers)
        for key, c in ctrls.items():
            check_name(key, "controllers")
            if not isinstance(c, ControllerConfig):
                raise ConfigError(f"controllers.{key}", "expected a ControllerConfig")
            self.validate_controller(c, f"controllers.{key}")
        object.__setattr__(self, "controllers", ctrls)

    # ------------------------------------------------------------------ derived sizes
    @property
    def num_followers(self) -> int:
        """:math:`N`."""
        return len(self.followers)

    @property
    def virtual_dim(self) -> int:
        """:math:`m`."""
        return self.followers[0].Phi.shape[0]

    @property
    def agent_names(self) -> list[str]:
        return [f.name for f in self.followers]

    @property
    def follower_dims(self) -> list[int]:
        return [f.dim for f in self.followers]

    def validate_controller(self, c: ControllerConfig, field_name: str = "controller") -> None:
        """Check a controller against this scenario's sizes and step (raises :class:`ConfigError`)."""
        N, mN = self.num_followers, self.num_followers * self.virtual_dim
        if c.gains.shape != (N,):
            raise ConfigError(f"{field_name}.gains", f"expected {N} gains (one per follower), got {c.gains.shape[0]}")
        P = c.trigger_weight
        if P.ndim == 2 and P.shape != (mN, mN):
            raise ConfigError(f"{field_name}.trigger_weight", f"expected shape ({mN}, {mN}) = (mN, mN), got {P.shape}")
        ratio = c.sampling_period / self.dt
        if abs(ratio - round(ratio)) > 1e-6 * max(1.0, ratio) or round(ratio) < 1:
            raise ConfigError(f"{field_name}.sampling_period",
                              f"expected a whole multiple of dt = {self.dt}, got Delta = {c.sampling_period} "
                              f"(Delta / dt = {ratio:.6g})")

    def controller(self, name: str) -> ControllerConfig:
        """The preset ``name``; raises :class:`ConfigError` naming the presets if unknown."""
        if name not in self.controllers:
            raise ConfigError("controller", f"unknown preset {name!r}; expected one of {sorted(self.controllers)}")
        return self.controllers[name]

    def assumption2(self) -> Assumption2Report:
        """Report (do not raise) whether Assumption 2 holds for each follower."""
        C0, D0 = self.leader.C, self.leader.D
        return Assumption2Report(
            drift_residual=tuple(float(np.abs(f.Xi @ C0 - f.C @ f.Xi).max()) for f in self.followers),
            diffusion_residual=tuple(float(np.abs(f.Xi @ D0 - f.D @ f.Xi).max()) for f in self.followers),
        )

    def replace(self, **changes: Any) -> Scenario:
        """A copy with some fields changed (validated again)."""
        data = {k: getattr(self, k) for k in self.__dataclass_fields__}
        unknown = sorted(set(changes) - set(data))
        if unknown:
            raise ConfigError(unknown[0], f"unknown field; expected one of {sorted(data)}")
        data.update(changes)
        return Scenario(**data)

    # ------------------------------------------------------------------ files
    _KEYS = ("name", "description", "leader", "followers", "adjacency", "pinning", "paper_H", "noise",
             "energy_model", "update_cost", "dt", "horizon", "controllers", "leader_input")
    _AGENT_KEYS = ("name", "kind", "C", "D", "Xi", "Phi", "Theta", "offset", "initial_state",
                   "nonlinearity", "power", "additive_noise")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Scenario:
        """Build from the documented file mapping (``docs/scenario-format.md``)."""
        if not isinstance(data, Mapping):
            raise ConfigError("scenario", f"expected a mapping with at least the keys 'leader' and 'followers', "
                              f"got {type(data).__name__} {_short(data, 40)}")
        check_keys(data, cls._KEYS, "", required=("leader", "followers"))
        fdata = data["followers"]
        if not isinstance(fdata, Sequence) or isinstance(fdata, str | bytes):
            raise ConfigError("followers", f"expected a list of followers, got {_short(fdata, 40)}")
        if not fdata:
            raise ConfigError("followers", "expected at least one follower (a list of mappings)")
        name = check_name(data.get("name", "custom"), "name")
        description = data.get("description", "")
        if description is None:
            description = ""
        if not isinstance(description, str):
            raise ConfigError("description", f"expected a text, got {type(description).__name__}")
        if "paper_H" in data:
            if "adjacency" in data or "pinning" in data:
                raise ConfigError("paper_H", "give either paper_H or adjacency and pinning, not both")
            from petic_env.topology import graph_from_paper_H

            try:
                adjacency, pinning = graph_from_paper_H(_matrix_from_data(data["paper_H"], "paper_H"))
            except ConfigError as exc:
                raise ConfigError("paper_H", str(exc).split(": ", 1)[1]) from None
        else:
            for key in ("adjacency", "pinning"):
                if key not in data:
                    raise ConfigError(key, "required key is missing (or give paper_H = -L + B)")
            adjacency = _matrix_from_data(data["adjacency"], "adjacency")
            pinning = data["pinning"]
        ld = data["leader"]
        check_keys(ld, ("name", "C", "D", "initial_state", "nonlinearity"), "leader",
                   required=("C", "D", "initial_state"))
        leader = Leader(
            C=_matrix_from_data(ld["C"], "leader.C"), D=_matrix_from_data(ld["D"], "leader.D"),
            initial_state=ld["initial_state"],
            nonlinearity=Nonlinearity.from_dict(ld.get("nonlinearity"), "leader.nonlinearity"),
            name=check_name(ld.get("name", "leader"), "leader.name"))
        followers = []
        for k, fd in enumerate(fdata):
            fn = f"followers[{k}]"
            check_keys(fd, cls._AGENT_KEYS, fn, required=("C", "D", "Xi", "Phi", "Theta", "initial_state"))
            if not isinstance(fd["initial_state"], Sequence) or isinstance(fd["initial_state"], str):
                raise ConfigError(f"{fn}.initial_state", f"expected a list of numbers, got "
                                  f"{_short(fd['initial_state'])}")
            n = len(fd["initial_state"])
            kind = check_name(fd.get("kind", "agent"), f"{fn}.kind")
            followers.append(Follower(
                name=check_name(fd.get("name", f"{kind}_{k}"), f"{fn}.name"), kind=kind,
                C=_matrix_from_data(fd["C"], f"{fn}.C"), D=_matrix_from_data(fd["D"], f"{fn}.D"),
                Xi=_matrix_from_data(fd["Xi"], f"{fn}.Xi"), Phi=_matrix_from_data(fd["Phi"], f"{fn}.Phi"),
                Theta=_matrix_from_data(fd["Theta"], f"{fn}.Theta"),
                offset=fd.get("offset", [0.0] * n), initial_state=fd["initial_state"],
                nonlinearity=Nonlinearity.from_dict(fd.get("nonlinearity"), f"{fn}.nonlinearity"),
                power=fd.get("power", 0.0),
                additive_noise=(None if fd.get("additive_noise") is None else
                                _matrix_from_data(fd["additive_noise"], f"{fn}.additive_noise"))))
        ctrl_data = data.get("controllers", {}) or {}
        if not isinstance(ctrl_data, Mapping):
            raise ConfigError("controllers", f"expected a mapping of preset names to parameters, got "
                              f"{_short(ctrl_data)}")
        controllers = {}
        for key, v in ctrl_data.items():
            check_name(key, f"controllers[{_short(key, 40)}]")
            controllers[key] = ControllerConfig.from_dict(v, key)
        return cls(
            leader=leader, followers=tuple(followers),
            adjacency=adjacency, pinning=pinning,
            noise=data.get("noise", "shared"), energy_model=data.get("energy_model", "linear"),
            update_cost=data.get("update_cost", 0.0), dt=data.get("dt", 0.003),
            horizon=data.get("horizon", 5.0), controllers=controllers,
            name=name, description=description,
            leader_input=None if data.get("leader_input") is None else LeaderInput.from_dict(data["leader_input"]))

    def to_dict(self) -> dict[str, Any]:
        """Plain mapping (lists and numbers) that :meth:`from_dict` reads back (``additive_noise`` and
        ``leader_input`` only where given, so the files of scenarios without them are unchanged)."""
        d = self._to_dict()
        for fd, f in zip(d["followers"], self.followers, strict=True):
            if f.additive_noise is not None:
                fd["additive_noise"] = f.additive_noise.tolist()
        if self.leader_input is not None:
            d["leader_input"] = self.leader_input.to_dict()
        return d

    def _to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "description": self.description,
            "leader": {"name": self.leader.name, "C": self.leader.C.tolist(), "D": self.leader.D.tolist(),
                       "initial_state": self.leader.initial_state.tolist(),
                       "nonlinearity": self.leader.nonlinearity.to_dict()},
            "followers": [{"name": f.name, "kind": f.kind, "C": f.C.tolist(), "D": f.D.tolist(),
                           "Xi": f.Xi.tolist(), "Phi": f.Phi.tolist(), "Theta": f.Theta.tolist(),
                           "offset": f.offset.tolist(), "initial_state": f.initial_state.tolist(),
                           "nonlinearity": f.nonlinearity.to_dict(), "power": f.power}
                          for f in self.followers],
            "adjacency": self.adjacency.tolist(),
            "pinning": self.pinning.tolist(),
            "noise": self.noise,
            "energy_model": self.energy_model,
            "update_cost": self.update_cost,
            "dt": self.dt,
            "horizon": self.horizon,
            "controllers": {k: c.to_dict() for k, c in self.controllers.items()},
        }

    @classmethod
    def load(cls, path: str | Path) -> Scenario:
        """Load a ``.yaml``/``.yml`` or ``.json`` scenario file.

        Raises
        ------
        ConfigError
            For a missing, binary, empty or syntactically wrong file (the message
            names the file, line and column) and for any invalid field (the
            message names the field and the file).
        """
        from petic_env.safeio import read_structured

        path = Path(path)
        data = read_structured(path, "scenario")
        try:
            return cls.from_dict(data)
        except ConfigError as exc:
            raise ConfigError(exc.field, f"{str(exc).split(': ', 1)[1]} (in {path})") from None

    def save(self, path: str | Path) -> None:
        """Save as YAML (``.yaml``/``.yml``) or JSON (``.json``)."""
        from petic_env.safeio import atomic_write_text, prepare_output_file

        path = prepare_output_file(path, "path", (".yaml", ".yml", ".json"))
        data = self.to_dict()
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            atomic_write_text(path, yaml.safe_dump(data, sort_keys=False, default_flow_style=None))
        else:
            atomic_write_text(path, json.dumps(data, indent=1))
