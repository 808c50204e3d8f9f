"""Errors raised by petic-env, and small validation helpers that name the field."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

__all__ = ["ConfigError", "SimulationDiverged", "UnknownArgumentError", "as_matrix", "as_vector", "check_keys"]


class ConfigError(ValueError):
    """Invalid scenario, controller or argument.

    The message always starts with the dotted path of the offending field
    (``followers[2].Theta``) and says what was expected.
    """

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(f"{field}: {message}")


class UnknownArgumentError(ConfigError, TypeError):
    """An argument the callee does not take: a :class:`ConfigError` that is also a :class:`TypeError`.

    Python raises :class:`TypeError` for an unexpected keyword argument, and
    clients rely on it (TorchRL's ``GymEnv`` retries without ``frameskip`` only
    on a ``TypeError`` whose message says "unexpected keyword argument
    'frameskip'"); the message also names the valid arguments. Built with one
    argument (as :func:`gymnasium.make` re-raises it, ``type(e)(message)``), the
    whole message is kept and the field is what precedes its first colon.
    """

    def __init__(self, field: str, message: str | None = None) -> None:
        if message is None:
            self.field = field.split(":", 1)[0]
            Exception.__init__(self, field)
        else:
            super().__init__(field, message)


class SimulationDiverged(RuntimeWarning):
    """Warning category used when sample paths diverge and are stopped."""


def as_matrix(value: Any, field: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Convert ``value`` to a finite float64 2-D array, checking the shape."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ConfigError(field, f"expected a numeric matrix, got {value!r}") from exc
    if arr.ndim != 2:
        raise ConfigError(field, f"expected a 2-D matrix, got an array of shape {arr.shape}")
    if shape is not None and arr.shape != shape:
        raise ConfigError(field, f"expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(field, "expected finite entries, found NaN or inf")
    arr.setflags(write=False)
    return arr


def as_vector(value: Any, field: str, length: int | None = None) -> np.ndarray:
    """Convert ``value`` to a finite float64 1-D array, checking the length."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ConfigError(field, f"expected a numeric vector, got {value!r}") from exc
    if arr.ndim != 1:
        raise ConfigError(field, f"expected a 1-D vector, got an array of shape {arr.shape}")
    if length is not None and arr.shape[0] != length:
        raise ConfigError(field, f"expected length {length}, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(field, "expected finite entries, found NaN or inf")
    arr.setflags(write=False)
    return arr


def check_keys(data: Mapping[str, Any], allowed: Iterable[str], field: str,
               required: Iterable[str] = ()) -> None:
    """Raise :class:`ConfigError` on unknown or missing keys of a mapping."""
    if not isinstance(data, Mapping):
        raise ConfigError(field, f"expected a mapping, got {type(data).__name__}")
    allowed = set(allowed)
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ConfigError(
            f"{field}.{unknown[0]}" if field else unknown[0],
            f"unknown key; expected one of {sorted(allowed)}",
        )
    for key in required:
        if key not in data:
            raise ConfigError(f"{field}.{key}" if field else key, "required key is missing")
