"""Errors raised by petic-env, and small validation helpers that name the field."""

from __future__ import annotations

import math
import re
import unicodedata
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

__all__ = ["MAX_ERROR_LENGTH", "MAX_LEGACY_SEED", "NAME_PATTERN", "NAME_RULE", "ConfigError", "Interrupted",
           "SimulationDiverged", "UnknownArgumentError", "as_matrix", "as_vector", "check_choice", "check_float",
           "check_int", "check_keys", "check_name", "check_numeric", "check_seed", "safe_text"]

#: Longest error message (``FIELD: MESSAGE``) a :class:`ConfigError` carries; a longer one is cut in the middle.
MAX_ERROR_LENGTH = 500
_BIDI = frozenset(range(0x202A, 0x202F)) | frozenset(range(0x2066, 0x206A))
_UNSAFE_CATEGORIES = frozenset({"Cc", "Cf", "Cs", "Zl", "Zp"})


def _is_unsafe(ch: str) -> bool:
    o = ord(ch)
    if 0x20 <= o < 0x7F:
        return False
    return o in _BIDI or unicodedata.category(ch) in _UNSAFE_CATEGORIES


def _escape(text: str) -> str:
    return "".join(ch.encode("unicode_escape", "backslashreplace").decode("ascii") if _is_unsafe(ch) else ch
                   for ch in text)


def safe_text(text: str, limit: int | None = MAX_ERROR_LENGTH) -> str:
    """``text`` safe to print on one terminal line: escaped and at most ``limit`` characters.

    Control and format characters (Unicode categories Cc and Cf, among them the
    bidirectional embeddings, overrides and isolates U+202A-202E and
    U+2066-2069), lone surrogates and line or paragraph separators are written
    as Python escapes (``\\x1b``, ``\\n``, ``\\u202e``): a message never moves the
    cursor, changes colours, reorders the line or spans two lines. A longer text
    keeps its head and its tail (where `` (in FILE)`` goes) around a note giving
    the length of the whole text.

    Parameters
    ----------
    text
        Any text.
    limit
        Longest result in characters, or ``None`` for no limit.

    Returns
    -------
    str
        The escaped (and perhaps shortened) text.
    """
    text = str(text)
    if text.isprintable() and (limit is None or len(text) <= limit):  # fast path, in C: nothing to escape
        return text
    if limit is not None and len(text) > limit:  # escape only what is kept (a 254 MB message costs little)
        return _cut(text, limit, len(text))
    text = _escape(text)
    return text if limit is None or len(text) <= limit else _cut(text, limit, len(text))


def _cut(text: str, limit: int, total: int) -> str:
    """Head and tail of ``text`` (escaped) around a note giving the ``total`` length, at most ``limit`` long."""
    tail = min(80, limit // 4)
    tail_e = _escape(text[len(text) - tail:])[-tail:] if tail else ""
    note = f" ... [{total} characters, cut to {limit}] ... "
    head_e = _escape(text[:limit])[:max(0, limit - len(note) - len(tail_e))]
    return (head_e + note + tail_e)[:limit]


class ConfigError(ValueError):
    """Invalid scenario, controller or argument.

    The message always starts with the dotted path of the offending field
    (``followers[2].Theta``) and says what was expected.
    """

    def __init__(self, field: str, message: str) -> None:
        self.field = safe_text(field, 200)
        super().__init__(safe_text(f"{self.field}: {message}"))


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
            text = safe_text(field)
            self.field = text.split(":", 1)[0]
            Exception.__init__(self, text)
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


def _kind_of(value: Any) -> str:
    """``the string '1e3'``, ``the bool True``: what a value is, in words, shortly."""
    if isinstance(value, str):
        return f"the string {_short_repr(str(value))}"
    if isinstance(value, bytes | bytearray):
        return f"the bytes {_short_repr(bytes(value))}"
    if isinstance(value, bool | np.bool_):
        return f"the bool {bool(value)}"
    return f"{type(value).__name__} {_short_repr(value)}"


def _short_repr(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _not_a_number(value: Any) -> bool:
    return isinstance(value, str | bytes | bytearray | bool | np.bool_ | np.str_ | np.bytes_)


def check_numeric(value: Any, field: str) -> None:
    """Raise naming the first string, bytes or bool inside the nested lists ``value`` (``field[0][1]``).

    numpy converts ``"1e3"`` to 1000 and ``True`` to 1; a file must give numbers as numbers.

    Parameters
    ----------
    value
        A number, a (nested) list or tuple of them, or an array.
    field
        The field it came from, named in the error (with the index of the entry).

    Raises
    ------
    ConfigError
        ``FIELD[i][j]: expected a number, got the string '1e3'``.
    """
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "biufc":
            if value.dtype.kind == "b":
                raise ConfigError(field, "expected numbers, got an array of bools")
            return
        if value.dtype.kind in "SUV":
            raise ConfigError(field, f"expected numbers, got an array of {value.dtype} (strings)")
    if _not_a_number(value):
        raise ConfigError(field, f"expected a number, got {_kind_of(value)}")
    stack: list[tuple[Any, str]] = [(value, field)]
    while stack:
        item, where = stack.pop()
        if isinstance(item, np.ndarray) and item.dtype != object:
            check_numeric(item, where)
        elif isinstance(item, list | tuple | np.ndarray):
            if set(map(type, item)) <= _PLAIN_NUMBERS:  # fast path (in C): a row of plain numbers
                continue
            for k, x in enumerate(item):
                if _not_a_number(x):
                    raise ConfigError(f"{where}[{k}]", f"expected a number, got {_kind_of(x)}")
            stack.extend((x, f"{where}[{k}]") for k, x in reversed(list(enumerate(item)))
                         if isinstance(x, list | tuple | np.ndarray))


_PLAIN_NUMBERS = frozenset({int, float, np.float64, np.float32, np.int64, np.int32})


def as_matrix(value: Any, field: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Convert ``value`` to a finite float64 2-D array, checking the shape.

    Strings, bytes and bools (anywhere in the nested lists) are refused: numbers must be numbers.
    """
    check_numeric(value, field)
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ConfigError(field, f"expected a numeric matrix, got {_short_repr(value, 160)}") from exc
    if arr.ndim != 2:
        raise ConfigError(field, f"expected a 2-D matrix, got an array of shape {arr.shape}")
    if shape is not None and arr.shape != shape:
        raise ConfigError(field, f"expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(field, "expected finite entries, found NaN or inf")
    arr.setflags(write=False)
    return arr


def as_vector(value: Any, field: str, length: int | None = None) -> np.ndarray:
    """Convert ``value`` to a finite float64 1-D array, checking the length.

    Strings, bytes and bools are refused: numbers must be numbers.
    """
    check_numeric(value, field)
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ConfigError(field, f"expected a numeric vector, got {_short_repr(value, 160)}") from exc
    if arr.ndim != 1:
        raise ConfigError(field, f"expected a 1-D vector, got an array of shape {arr.shape}")
    if length is not None and arr.shape[0] != length:
        raise ConfigError(field, f"expected length {length}, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(field, "expected finite entries, found NaN or inf")
    arr.setflags(write=False)
    return arr


#: Names that become file names (scenario, leader, follower, follower kind, controller preset): an ASCII letter or
#: digit, then up to 63 letters, digits, ``_ . + -``; never ``..``. No ``/``, space, NUL, control or bidi character.
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}")
NAME_RULE = ("1 to 64 characters: an ASCII letter or digit, then letters, digits, '_', '.', '+' or '-', "
             "with no '..'")


def check_name(value: Any, field: str) -> str:
    """``value`` if it is a safe name (:data:`NAME_PATTERN`, no ``..``): it is used in file names.

    Parameters
    ----------
    value
        The name.
    field
        The field it came from (``followers[2].name``), named in the error.

    Returns
    -------
    str
        ``value``.

    Raises
    ------
    ConfigError
        For a non-string, or a string outside the safe set (``a/b``, ``..``, NUL, control or
        bidirectional characters, empty, longer than 64 characters).
    """
    if not isinstance(value, str):
        raise ConfigError(field, f"expected a name ({NAME_RULE}), got {_kind_of(value)}")
    if NAME_PATTERN.fullmatch(value) is None or ".." in value:
        shown = _short_repr(value)
        if len(value) > 64:
            shown += f" ({len(value)} characters)"
        raise ConfigError(field, f"expected a name of {NAME_RULE}; got {shown}")
    return value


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
        elif _not_a_number(value):
            raise ConfigError(field, f"expected an integer, got {_kind_of(value)}")
        else:
            raise ConfigError(field, f"expected an integer, got {_short_repr(value, 160)}")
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
    message gives the interval. A string (``"1e3"``), bytes or a bool is refused, not converted:
    callers that read text (command-line options) convert it first.
    """
    lo = "(" if min_open else "["
    hi = ")" if max_open else "]"
    interval = f"{lo}{'-inf' if minimum is None else f'{minimum:g}'}, {'inf' if maximum is None else f'{maximum:g}'}{hi}"
    if what is None:
        what = "a finite number" if minimum is None and maximum is None else f"a number in {interval}"
    if _not_a_number(value):  # float('1e3') would take it: a string is refused, not converted
        raise ConfigError(field, f"expected {what}, got {_kind_of(value)}")
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        raise ConfigError(field, f"expected {what}, got {_short_repr(value, 160)}") from None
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
