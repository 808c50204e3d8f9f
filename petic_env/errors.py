"""Errors raised by petic-env, and small validation helpers that name the field."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

__all__ = ["MAX_LEGACY_SEED", "ConfigError", "Interrupted", "SimulationDiverged", "UnknownArgumentError", "as_matrix",
           "as_vector", "check_choice", "check_float", "check_int", "check_keys", "check_seed"]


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


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during a long command; ``resume`` says how to continue (printed by the command line).

    A ``KeyboardInterrupt``, so code that catches that still sees it.
    """

    def __init__(self, resume: str) -> None:
        self.resume = resume
        super().__init__(resume)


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
    unknown = sorted((k for k in data if k not in allowed), key=repr)
    if unknown:
        key = unknown[0]
        name = key if isinstance(key, str) and key.strip() else repr(key)
        raise ConfigError(
            f"{field}.{name}" if field else name,
            f"unknown key; expected one of {sorted(allowed)}",
        )
    for key in required:
        if key not in data:
            raise ConfigError(f"{field}.{key}" if field else key, "required key is missing")


# ---------------------------------------------------------------------- scalar arguments
def check_int(value: Any, field: str, minimum: int | None = None, maximum: int | None = None) -> int:
    """``value`` as an ``int`` in ``[minimum, maximum]`` (a bool or a non-integral float is refused)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        if isinstance(value, float | np.floating) and math.isfinite(value) and float(value).is_integer():
            value = int(value)
        else:
            raise ConfigError(field, f"expected an integer, got {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ConfigError(field, f"expected an integer >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ConfigError(field, f"expected an integer <= {maximum}, got {value}")
    return value


def check_float(value: Any, field: str, minimum: float | None = None, maximum: float | None = None, *,
                min_open: bool = False, max_open: bool = False, what: str | None = None) -> float:
    """``value`` as a finite ``float`` in the interval given (``min_open``/``max_open``: endpoint excluded).

    ``what`` is the expected value in words (``"a discount factor in (0, 1]"``); by default the
    message gives the interval.
    """
    lo = "(" if min_open else "["
    hi = ")" if max_open else "]"
    interval = f"{lo}{'-inf' if minimum is None else f'{minimum:g}'}, {'inf' if maximum is None else f'{maximum:g}'}{hi}"
    if what is None:
        what = "a finite number" if minimum is None and maximum is None else f"a number in {interval}"
    if isinstance(value, bool):
        raise ConfigError(field, f"expected {what}, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        raise ConfigError(field, f"expected {what}, got {value!r}") from None
    if (not math.isfinite(v) or (minimum is not None and (v < minimum or (min_open and v == minimum)))
            or (maximum is not None and (v > maximum or (max_open and v == maximum)))):
        raise ConfigError(field, f"expected {what}, got {v:g}")
    return v


def check_seed(value: Any, field: str = "seed", maximum: int | None = None) -> int:
    """A seed: an integer >= 0 (what :class:`numpy.random.SeedSequence` accepts), at most ``maximum``
    when given (``2**32 - 1`` for libraries that seed numpy's legacy generator, like stable-baselines3)."""
    what = "an integer >= 0" if maximum is None else f"an integer in [0, {maximum}]"
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ConfigError(field, f"expected a seed ({what}), got {value!r}")
    if value < 0 or (maximum is not None and value > maximum):
        raise ConfigError(field, f"expected a seed ({what}), got {int(value)}")
    return int(value)


#: Largest seed of the training scripts (numpy's legacy ``np.random.seed``, used by stable-baselines3).
MAX_LEGACY_SEED = 2 ** 32 - 1


def check_choice(value: Any, field: str, choices: Iterable[str]) -> str:
    """``value`` if it is one of ``choices``, else an error listing them."""
    choices = tuple(choices)
    if not isinstance(value, str) or value not in choices:
        raise ConfigError(field, f"expected one of {', '.join(choices)}; got {value!r}")
    return value
