"""Error messages that are safe to print, safe names, and numbers only as numbers (issue 25)."""

from __future__ import annotations

import unicodedata

import numpy as np
import pytest

from petic_env.errors import (
    MAX_ERROR_LENGTH,
    NAME_PATTERN,
    ConfigError,
    UnknownArgumentError,
    as_matrix,
    as_vector,
    check_float,
    check_int,
    check_name,
    safe_text,
)

HOSTILE_CHARS = ["\x00", "\x1b", "\x07", "\r", "\n", "\t", "\x7f", "\x85", "\u202a", "\u202b", "\u202c", "\u202d",
                 "\u202e", "\u2066", "\u2067", "\u2068", "\u2069", "\u200b", "\u200f", "\ufeff", "\u2028", "\u2029",
                 "\ud800", "\U000e0001"]


def _raw_unsafe(text: str) -> list[str]:
    return [ch for ch in text if unicodedata.category(ch) in ("Cc", "Cf", "Cs", "Zl", "Zp")
            or 0x202A <= ord(ch) <= 0x202E or 0x2066 <= ord(ch) <= 0x2069]


@pytest.mark.parametrize("ch", HOSTILE_CHARS)
def test_config_error_escapes_control_and_bidi_characters(ch):
    exc = ConfigError(f"followers[{ch}].name", f"got {ch}x{ch}")
    text = str(exc)
    assert _raw_unsafe(text) == [] and _raw_unsafe(exc.field) == []
    assert "\n" not in text
    escaped = ch.encode("unicode_escape", "backslashreplace").decode("ascii")
    assert text == f"followers[{escaped}].name: got {escaped}x{escaped}"
    text.encode("utf-8")  # no lone surrogate left: printable on any UTF-8 terminal


def test_config_error_keeps_plain_and_non_ascii_text():
    assert str(ConfigError("leader.C", "expected shape (2, 2), got (3, 3) — é ü 漢")) == \
        "leader.C: expected shape (2, 2), got (3, 3) — é ü 漢"


@pytest.mark.parametrize("size", [MAX_ERROR_LENGTH + 1, 10_000, 254_000_000])
def test_config_error_caps_its_length_and_keeps_the_tail(size):
    exc = ConfigError("description", "x" * size + " (in my.yaml)")
    text = str(exc)
    assert len(text) <= MAX_ERROR_LENGTH
    assert text.startswith("description: xxx")
    assert text.endswith("x (in my.yaml)")  # the file named at the end survives
    assert f"[{size + len('description: ') + len(' (in my.yaml)')} characters, cut to {MAX_ERROR_LENGTH}]" in text


def test_config_error_caps_an_escaped_message():
    text = str(ConfigError("f", "\x1b" * 400))
    assert len(text) <= MAX_ERROR_LENGTH and "\x1b" not in text and text.startswith("f: \\x1b\\x1b")


def test_config_error_caps_a_huge_field():
    exc = ConfigError("a" * 10_000, "m")
    assert len(exc.field) <= 200 and len(str(exc)) <= MAX_ERROR_LENGTH


def test_unknown_argument_error_with_one_argument_is_escaped_too():
    exc = UnknownArgumentError("make: unexpected keyword argument 'x\x1b[2J'")
    assert "\x1b" not in str(exc) and exc.field == "make" and isinstance(exc, TypeError)
    assert "unexpected keyword argument 'frameskip'" in str(UnknownArgumentError(
        "GymEnv: got an unexpected keyword argument 'frameskip'"))


def test_safe_text_without_limit_escapes_only():
    assert safe_text("a\u202eb" * 1000, None) == "a\\u202eb" * 1000


# ---------------------------------------------------------------------- names
VALID_NAMES = ["uav_0", "ugv_3", "leader", "custom", "petic", "petic-delay", "certified", "certified-delay",
               "linear-test", "generated_ring_8", "agent_0", "f", "bench", "a.b", "v1.2+x", "0", "A" * 64]
HOSTILE_NAMES = ["a/b", "x/../../ESCAPED", "..", ".", "a..b", "a\x00b", "\u202eevil", "\x1b[31m", "", " ", "a b",
                 "-rf", ".hidden", "_x", "a\\b", "a\n", "é", "A" * 65, "a" * 200, "a:b", "a*", "a$b"]


@pytest.mark.parametrize("name", VALID_NAMES)
def test_check_name_accepts_safe_names(name):
    assert check_name(name, "followers[0].name") == name


@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_check_name_refuses_hostile_names(name):
    with pytest.raises(ConfigError) as info:
        check_name(name, "followers[2].name")
    text = str(info.value)
    assert text.startswith("followers[2].name: expected a name of 1 to 64 characters")
    assert "'_', '.', '+' or '-'" in text and "no '..'" in text
    assert _raw_unsafe(text) == [] and len(text) <= MAX_ERROR_LENGTH
    assert NAME_PATTERN.fullmatch(name) is None or ".." in name


@pytest.mark.parametrize("value", [5, None, b"uav", ["uav"], True])
def test_check_name_refuses_non_strings(value):
    with pytest.raises(ConfigError, match=r"^leader\.name: expected a name .* got "):
        check_name(value, "leader.name")


# ---------------------------------------------------------------------- numbers
@pytest.mark.parametrize("fn", [lambda v: as_matrix([[1.0, v]], "M"), lambda v: as_vector([1.0, v], "M")])
@pytest.mark.parametrize("value, what", [("1e3", "the string '1e3'"), (b"1", "the bytes b'1'"),
                                         (True, "the bool True"), (np.str_("2"), "the string '2'")])
def test_matrices_and_vectors_refuse_strings_bytes_and_bools(fn, value, what):
    with pytest.raises(ConfigError) as info:
        fn(value)
    assert str(info.value).startswith("M[") and f"expected a number, got {what}" in str(info.value)


def test_matrix_names_the_entry_of_a_string():
    with pytest.raises(ConfigError, match=r"^leader\.C\[1\]\[0\]: expected a number, got the string '1e3'$"):
        as_matrix([[1, 2], ["1e3", 4]], "leader.C")
    with pytest.raises(ConfigError, match=r"^leader\.C: expected a number, got the string '1e3'$"):
        as_matrix("1e3", "leader.C")
    with pytest.raises(ConfigError, match="array of bools"):
        as_matrix(np.eye(2) > 0, "leader.C")
    with pytest.raises(ConfigError, match="strings"):
        as_matrix(np.array([["1", "2"]]), "leader.C")


def test_matrices_accept_numbers_of_every_numeric_type():
    M = as_matrix([[1, 2.5], [np.float32(3), np.int64(4)]], "M")
    assert M.dtype == np.float64 and M.tolist() == [[1, 2.5], [3, 4]]
    assert as_matrix(np.eye(3, dtype=np.int32), "M").shape == (3, 3)
    assert as_vector((1, 2), "v").tolist() == [1.0, 2.0]


@pytest.mark.parametrize("value, what", [("1e3", "the string '1e3'"), ("5", "the string '5'"),
                                         (b"5", "the bytes b'5'"), (bytearray(b"5"), "the bytes b'5'"),
                                         (np.str_("5"), "the string '5'")])
def test_check_float_and_check_int_refuse_strings(value, what):
    with pytest.raises(ConfigError, match=f"^dt: expected a finite number, got {what}$"):
        check_float(value, "dt")
    with pytest.raises(ConfigError, match=f"^n: expected an integer, got {what}$"):
        check_int(value, "n")


def test_check_float_and_check_int_still_take_numbers():
    assert check_float(np.float32(0.5), "x") == 0.5 and check_float(3, "x") == 3.0
    assert check_int(np.int64(3), "n") == 3 and check_int(4.0, "n") == 4
    with pytest.raises(ConfigError, match="got the bool True"):
        check_float(True, "x")
