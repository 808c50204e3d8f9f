"""Named nonlinearities :math:`f_{xi}` with known Lipschitz constants (the scenario-file side).

Scenario files stay data: a nonlinearity is a name plus numbers, never code. The
kinds and their formulas are the registry :mod:`petic_env.laws.nonlinearity`
(one definition for every engine); this module validates a file's entry and
evaluates it on NumPy arrays. Every kind satisfies Assumption 3 of the paper:
:math:`f(0) = 0` and :math:`|f(x) - f(x')| \\le L_f |x - x'|` with the constant
returned by :attr:`Nonlinearity.lipschitz`.

* ``none``: :math:`0`, Lipschitz constant :math:`0`;
* elementwise kinds (``sine``, ``tanh``, ``saturation``, ...): component ``outputs[k]`` is
  :math:`a_k g(w_k x_{\\mathrm{in}_k})`, Lipschitz constant
  :math:`L_g \\max_j (\\sum_{k: \\mathrm{in}_k = j} a_k^2 w_k^2)^{1/2}`;
  ``saturation`` is :math:`a_k\\,\\mathrm{clip}(x/s_k, -1, 1)`, written with ``scale`` :math:`s_k = 1/w_k`;
* ``linear``: :math:`M x`, constant :math:`\\|M\\|_2`.

Output indices are distinct, so the Jacobian has one entry per row, bounded
by :math:`|a_k w_k| L_g`; its spectral norm is the largest column norm above, which
is :math:`L_g \\max_k |a_k w_k|` when the inputs are distinct too.

The paper's example (section IV) uses ``sine`` from positions to velocities:
:math:`\\bar f_i = [0, 0, 0, 0.5\\sin(0.3\\eta_x), 0.7\\sin(0.5\\eta_y), 0.5\\sin(0.9\\eta_z)]^T`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from petic_env.errors import ConfigError, as_matrix, check_float, check_int, check_keys
from petic_env.laws import nonlinearity as law

__all__ = ["NONLINEARITY_KINDS", "Nonlinearity", "StackedNonlinearity"]

NONLINEARITY_KINDS = law.KINDS
_ELEMENTWISE = {k.name: k for k in law.ELEMENTWISE}


@dataclass(frozen=True, eq=False)
class Nonlinearity:
    """A named nonlinearity :math:`f: \\mathbb{R}^n \\to \\mathbb{R}^n` (Assumption 3).

    Parameters
    ----------
    kind
        One of :data:`NONLINEARITY_KINDS` (``none``, ``linear`` and the elementwise kinds).
    amplitude, frequency
        :math:`a_k, w_k` of the elementwise kinds (a ``saturation`` file gives ``scale``
        :math:`s_k = 1/w_k` instead of ``frequency``).
    inputs, outputs
        Index of the state component read (``inputs[k]``) and written
        (``outputs[k]``) by term ``k`` of the elementwise kinds.
    matrix
        :math:`M` of the ``linear`` kind, shape ``(n, n)``.
    """

    kind: str = "none"
    amplitude: tuple[float, ...] = ()
    frequency: tuple[float, ...] = ()
    inputs: tuple[int, ...] = ()
    outputs: tuple[int, ...] = ()
    matrix: np.ndarray | None = field(default=None)

    def __post_init__(self) -> None:
        if self.kind not in NONLINEARITY_KINDS:
            raise ConfigError("kind", f"expected one of {NONLINEARITY_KINDS}, got {self.kind!r}")
        for name in ("amplitude", "frequency", "inputs", "outputs"):
            v = getattr(self, name)
            if isinstance(v, str | bytes | Mapping) or not isinstance(v, Sequence | np.ndarray):
                raise ConfigError(name, f"expected a list of {'numbers' if name in ('amplitude', 'frequency') else 'indices'}"
                                  f", got {v!r}"[:160])
            if name in ("amplitude", "frequency"):
                conv = tuple(check_float(x, name, what=f"finite numbers (entry {k})") for k, x in enumerate(v))
            else:
                conv = tuple(check_int(x, f"{name}[{k}]") for k, x in enumerate(v))
            object.__setattr__(self, name, conv)
        if self.kind in _ELEMENTWISE:
            k = len(self.amplitude)
            for name in ("frequency", "inputs", "outputs"):
                if len(getattr(self, name)) != k:
                    raise ConfigError(name, f"expected {k} entries (one per amplitude), "
                                      f"got {len(getattr(self, name))}")
            if k == 0:
                raise ConfigError("amplitude", f"kind {self.kind!r} needs at least one term")
            if not np.all(np.isfinite(self.amplitude + self.frequency)):
                raise ConfigError("amplitude", "expected finite amplitudes and frequencies")
            if _ELEMENTWISE[self.kind].rate_field == "scale" and not all(w > 0 for w in self.frequency):
                raise ConfigError("scale", f"kind {self.kind!r} needs positive scales s_k (w_k = 1/s_k > 0)")
            if len(set(self.outputs)) != k:
                raise ConfigError("outputs", f"expected distinct indices, got {list(self.outputs)}")
        elif self.kind == "linear":
            if self.matrix is None:
                raise ConfigError("matrix", "kind 'linear' needs a square matrix")
            object.__setattr__(self, "matrix", as_matrix(self.matrix, "matrix"))
            if self.matrix.shape[0] != self.matrix.shape[1]:
                raise ConfigError("matrix", f"expected a square matrix, got {self.matrix.shape}")
        else:
            if self.amplitude or self.frequency or self.inputs or self.outputs or self.matrix is not None:
                raise ConfigError("kind", "kind 'none' takes no parameters")

    # ------------------------------------------------------------------ construction
    @classmethod
    def sine_on_positions(cls, amplitude: Sequence[float], frequency: Sequence[float],
                          dim: int, kind: str = "sine") -> Nonlinearity:
        """Terms from position ``k`` to velocity ``k`` of a ``[positions; velocities]`` state."""
        half = dim // 2
        k = len(amplitude)
        return cls(kind=kind, amplitude=tuple(amplitude), frequency=tuple(frequency),
                   inputs=tuple(range(k)), outputs=tuple(half + j for j in range(k)))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | str | None, field_name: str) -> Nonlinearity:
        """Build from a file mapping (``{"kind": "sine", ...}``) or a bare kind name."""
        if data is None:
            return cls()
        if isinstance(data, str):
            data = {"kind": data}
        check_keys(data, ("kind", "amplitude", "frequency", "scale", "inputs", "outputs", "matrix"),
                   field_name, required=("kind",))
        data = dict(data)
        if not isinstance(data["kind"], str):
            raise ConfigError(f"{field_name}.kind", f"expected one of {NONLINEARITY_KINDS}, got {data['kind']!r}"[:160])
        kind = _ELEMENTWISE.get(data["kind"])
        rate_field = kind.rate_field if kind is not None else "frequency"
        other = "scale" if rate_field == "frequency" else "frequency"
        if other in data:
            raise ConfigError(f"{field_name}.{other}", f"kind {data['kind']!r} takes {rate_field!r}, not {other!r}")
        if rate_field == "scale" and "scale" in data:
            raw = data.pop("scale")
            if isinstance(raw, str | bytes | Mapping) or not isinstance(raw, Sequence | np.ndarray):
                raise ConfigError(f"{field_name}.scale", f"expected a list of positive numbers, got {raw!r}"[:160])
            scales = [check_float(v, f"{field_name}.scale[{k}]", what="a positive number")
                      for k, v in enumerate(raw)]
            if not all(v > 0 for v in scales):
                raise ConfigError(f"{field_name}.scale", f"expected positive scales, got {scales}")
            data["frequency"] = tuple(kind.rate(v) for v in scales)
        try:
            return cls(**data)
        except ConfigError as exc:
            raise ConfigError(f"{field_name}.{exc.field}", str(exc).split(": ", 1)[1]) from None

    def to_dict(self) -> dict[str, Any]:
        if self.kind == "none":
            return {"kind": "none"}
        if self.kind == "linear":
            return {"kind": "linear", "matrix": np.asarray(self.matrix).tolist()}
        kind = _ELEMENTWISE[self.kind]
        return {"kind": self.kind, "amplitude": list(self.amplitude),
                kind.rate_field: [kind.file_value(w) for w in self.frequency], "inputs": list(self.inputs),
                "outputs": list(self.outputs)}

    # ------------------------------------------------------------------ properties
    def validate_dim(self, dim: int, field_name: str) -> None:
        """Check that the indices (or matrix) fit a state of dimension ``dim``."""
        if self.kind in _ELEMENTWISE:
            for name in ("inputs", "outputs"):
                idx = getattr(self, name)
                if min(idx) < 0 or max(idx) >= dim:
                    raise ConfigError(f"{field_name}.{name}",
                                      f"indices must lie in [0, {dim - 1}], got {list(idx)}")
        elif self.kind == "linear" and self.matrix.shape != (dim, dim):
            raise ConfigError(f"{field_name}.matrix",
                              f"expected shape {(dim, dim)}, got {self.matrix.shape}")

    @property
    def lipschitz(self) -> float:
        """Lipschitz constant :math:`L_f` (Assumption 3)."""
        if self.kind == "none":
            return 0.0
        if self.kind == "linear":
            return float(np.linalg.norm(self.matrix, 2))
        slopes = np.asarray(self.amplitude) * np.asarray(self.frequency)
        col = np.zeros(max(self.inputs) + 1)
        np.add.at(col, list(self.inputs), slopes ** 2)
        return float(_ELEMENTWISE[self.kind].lipschitz_g * np.sqrt(col.max()))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Evaluate on a batch ``x`` of shape ``(..., n)``."""
        x = np.asarray(x, dtype=np.float64)
        if self.kind == "linear":
            return x @ self.matrix.T
        out = np.zeros_like(x)
        if self.kind in _ELEMENTWISE:
            out[..., list(self.outputs)] = law.term(self.kind, x[..., list(self.inputs)],
                                                    np.asarray(self.amplitude), np.asarray(self.frequency))
        return out


class StackedNonlinearity:
    """All agents' nonlinearities on a stacked state, evaluated without a per-agent loop.

    Each block ``b`` occupies ``state[:, offsets[b]:offsets[b]+dims[b]]``. The
    elementwise terms of every block are gathered into one index array per
    kind and the ``linear`` blocks into one block-diagonal matrix, so a call
    costs one gather, one ``g`` and one scatter per kind for the whole batch.

    Attributes
    ----------
    terms
        ``(kind, inputs, outputs, amplitude, rate)`` per elementwise kind present,
        indices into the stacked state.
    linear
        ``(D, D)`` block-diagonal matrix of the ``linear`` blocks (``has_linear``).
    """

    def __init__(self, blocks: Sequence[Nonlinearity], offsets: Sequence[int], dim: int) -> None:
        self.dim = dim
        self.linear = np.zeros((dim, dim))
        self.has_linear = False
        self.terms: list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        grouped: dict[str, list[list[float]]] = {}
        for f, off in zip(blocks, offsets, strict=True):
            if f.kind == "linear":
                n = f.matrix.shape[0]
                self.linear[off:off + n, off:off + n] = f.matrix
                self.has_linear = True
            elif f.kind in _ELEMENTWISE:
                g = grouped.setdefault(f.kind, [[], [], [], []])
                g[0].extend(off + i for i in f.inputs)
                g[1].extend(off + o for o in f.outputs)
                g[2].extend(f.amplitude)
                g[3].extend(f.frequency)
        for kind, (ins, outs, amp, freq) in grouped.items():
            # outputs are distinct within a block and blocks do not overlap, so
            # ``out[:, outs] += ...`` never drops a repeated index.
            self.terms.append((kind, np.asarray(ins, dtype=np.intp),
                               np.asarray(outs, dtype=np.intp), np.asarray(amp), np.asarray(freq)))

    @property
    def is_zero(self) -> bool:
        return not self.terms and not self.has_linear

    def __call__(self, state: np.ndarray) -> np.ndarray:
        """Return :math:`f(\\text{state})` for ``state`` of shape ``(B, D)``."""
        out = state @ self.linear.T if self.has_linear else np.zeros_like(state)
        for kind, ins, outs, amp, freq in self.terms:
            out[:, outs] += law.term(kind, state[:, ins], amp, freq)  # (B, K)
        return out
