"""Tests of petic_env.safeio."""

from __future__ import annotations

import json
import time
from unittest import mock

import pytest
import yaml

from petic_env.errors import ConfigError
from petic_env.safeio import MAX_STRUCTURED_BYTES, MAX_STRUCTURED_DEPTH, read_structured
from petic_env.scenario import Scenario
from petic_env.scenarios import builtin_path

# ====================================================================== structured input (read_structured, issue 25)
BOMB = "".join([
    'a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]\n',
    *(f"{b}: &{b} [{', '.join([f'*{a}'] * 9)}]\n" for a, b in zip("abcdefgh", "bcdefghi", strict=True)),
])


def _one_line_error(path, field="scenario"):  # noqa: ANN001, ANN202
    with pytest.raises(ConfigError) as info:
        read_structured(path, field)
    text = str(info.value)
    assert "\n" not in text and len(text) <= 500, text
    return text


def test_size_cap_is_checked_before_reading(tmp_path):
    p = tmp_path / "huge.yaml"
    with open(p, "wb") as fh:
        fh.truncate(200 * 1024 * 1024)  # sparse: costs no disk
    t0 = time.perf_counter()
    with mock.patch("builtins.open", side_effect=AssertionError("opened")) as opened:
        text = _one_line_error(p)
    assert time.perf_counter() - t0 < 1.0 and not opened.called
    assert text == (f"scenario: {p} is {200 * 1024 * 1024} bytes, more than the limit of {MAX_STRUCTURED_BYTES} "
                    "bytes (MAX_STRUCTURED_BYTES) for a YAML or JSON file; it was not read")


def test_size_cap_bounds_what_is_read_from_a_device_or_pipe(tmp_path):
    p = tmp_path / "zero.yaml"
    p.symlink_to("/dev/zero")
    text = _one_line_error(p)
    assert f"{p} holds more than the limit of {MAX_STRUCTURED_BYTES} bytes" in text


def test_file_at_the_size_cap_is_read(tmp_path):
    p = tmp_path / "ok.yaml"
    p.write_bytes(b"a: 1\n" + b"#" * (MAX_STRUCTURED_BYTES - 6) + b"\n")
    assert p.stat().st_size == MAX_STRUCTURED_BYTES
    assert read_structured(p) == {"a": 1}


@pytest.mark.parametrize("where", ["description", "matrix"])
def test_alias_bomb_is_refused_at_once_with_a_short_message(tmp_path, where):
    data = yaml.safe_load(builtin_path("uav_ugv").read_text())
    p = tmp_path / "bomb.yaml"
    text = yaml.safe_dump({k: v for k, v in data.items() if k not in ("description", "adjacency")})
    p.write_text(BOMB + text + ("description: *i\n" if where == "description" else "adjacency: [*i]\n"))
    t0 = time.perf_counter()
    with pytest.raises(ConfigError) as info:
        Scenario.load(p)
    assert time.perf_counter() - t0 < 0.5
    assert str(info.value) == (f"scenario: {p}:1:4: YAML anchor &a refused: anchors and aliases are not allowed "
                               "(write the value out)")


@pytest.mark.parametrize("text, where, what", [
    ("a: 1\nb: *x\n", "2:4", "YAML alias *x refused"),
    ("a: !!str &x 1\n", "1:4", "YAML anchor &x refused"),
    ("- &x [1, 2]\n", "1:3", "YAML anchor &x refused"),
    ("base: &x {a: 1}\nb:\n  <<: *x\n", "1:7", "YAML anchor &x refused"),
    ("? &k a\n: 1\n", "1:3", "YAML anchor &k refused"),
])
def test_anchors_and_aliases_are_refused_anywhere(tmp_path, text, where, what):
    p = tmp_path / "a.yaml"
    p.write_text(text)
    assert _one_line_error(p).startswith(f"scenario: {p}:{where}: {what}: anchors and aliases are not allowed")


def test_duplicate_yaml_keys_are_refused_naming_key_and_lines(tmp_path):
    p = tmp_path / "d.yaml"
    p.write_text("horizon: 1\ndt: 0.1\nhorizon: 2\n")
    assert _one_line_error(p) == (f"scenario: {p}:3:1: duplicate key 'horizon' (first at line 1); each key may "
                                  "appear once in a mapping")
    p.write_text("leader:\n  C: [[1]]\n  D: [[0]]\n  C: [[2]]\n")
    assert f"{p}:4:3: duplicate key 'C' (first at line 2)" in _one_line_error(p)
    p.write_text("a: {x: 1, x: 2}\n")
    assert f"{p}:1:11: duplicate key 'x'" in _one_line_error(p)
    p.write_text("1: a\n1.0: b\n")  # equal keys written differently
    assert "duplicate key 1.0" in _one_line_error(p)


def test_duplicate_json_keys_are_refused_naming_key_and_lines(tmp_path):
    p = tmp_path / "d.json"
    p.write_text('{"horizon": 1,\n "dt": 0.1,\n "horizon": 2}')
    assert _one_line_error(p) == (f"scenario: {p}:3:2: duplicate key 'horizon' (first at line 1); each key may "
                                  "appear once in a JSON object")
    p.write_text('{"followers": [\n  {"name": "a"},\n  {"name": "b", "kind": "x",\n   "name": "c"}]}')
    assert f"{p}:4:4: duplicate key 'name' (first at line 3)" in _one_line_error(p)
    # a key spelled with escapes is the same key; a key-like string inside a value or a nested object is not one
    p.write_text('{"a": {"horizon": 0}, "b": "\\"horizon\\": 1", "horizon": 1,\n"ho\\u0072izon": 2}')
    assert f"{p}:2:1: duplicate key 'horizon' (first at line 1)" in _one_line_error(p)
    p.write_text('{"x": [1, {"y": 1, "y": 2}]}')
    assert f"{p}:1:20: duplicate key 'y' (first at line 1)" in _one_line_error(p)


@pytest.mark.parametrize("suffix, text", [
    (".yaml", "[" * (MAX_STRUCTURED_DEPTH + 1) + "]" * (MAX_STRUCTURED_DEPTH + 1)),
    (".yaml", "a:\n" + "".join("  " * k + "- \n" for k in range(1, 200))),
    (".yaml", "[" * 100_000 + "]" * 100_000),
    (".yaml", "{a: " * 100_000 + "1" + "}" * 100_000),
    (".json", "[" * (MAX_STRUCTURED_DEPTH + 1) + "]" * (MAX_STRUCTURED_DEPTH + 1)),
    (".json", '{"a": ' * 5_000 + "1" + "}" * 5_000),
    (".json", "[" * 100_000 + "]" * 100_000),
])
def test_deep_nesting_is_a_config_error(tmp_path, suffix, text):
    p = tmp_path / f"deep{suffix}"
    p.write_text(text)
    assert f"nested too deeply (more than {MAX_STRUCTURED_DEPTH} levels" in _one_line_error(p)


def test_nesting_up_to_the_cap_is_read(tmp_path):
    d = MAX_STRUCTURED_DEPTH
    for suffix in (".yaml", ".json"):
        p = tmp_path / f"ok{suffix}"
        p.write_text("[" * d + "1" + "]" * d)
        data = read_structured(p)
        for _ in range(d - 1):
            data = data[0]
        assert data == [1]


def test_json_brackets_inside_strings_do_not_count_as_nesting(tmp_path):
    p = tmp_path / "s.json"
    p.write_text(json.dumps({"description": "[" * 1000 + '\\"{' * 100}))
    assert read_structured(p) == {"description": "[" * 1000 + '\\"{' * 100}


@pytest.mark.parametrize("literal, where", [("NaN", "1:19"), ("Infinity", "1:19"), ("-Infinity", "1:19")])
def test_json_nan_and_infinity_are_refused(tmp_path, literal, where):
    p = tmp_path / "n.json"
    p.write_text('{"a": "NaN", "b": ' + literal + "}")
    assert _one_line_error(p) == (f"scenario: {p}:{where}: {literal} is not JSON (a number must be finite; NaN and "
                                  "Infinity are refused)")


def test_yaml_numbers_with_an_exponent_are_numbers_and_quoted_ones_strings(tmp_path):
    p = tmp_path / "n.yaml"
    p.write_text("a: 1e3\nb: -2.5E-3\nc: '1e3'\nd: \"5\"\ne: 1_000\nf: 0.5\n")
    assert read_structured(p) == {"a": 1000.0, "b": -0.0025, "c": "1e3", "d": "5", "e": 1000, "f": 0.5}


def test_yaml_tags_the_safe_loader_cannot_build_are_refused_by_name(tmp_path):
    p = tmp_path / "t.yaml"
    p.write_text('leader: 1\nhorizon: !!python/object/apply:os.system ["echo PWNED"]\n')
    assert _one_line_error(p) == (f"scenario: {p}:2:10: YAML tag 'tag:yaml.org,2002:python/object/apply:os.system' "
                                  "refused: expected plain data (mappings, lists, strings, numbers, true/false, null)")
    p.write_text("? [a, b]\n: 1\n")
    assert _one_line_error(p) == f"scenario: {p}:1:3: YAML error: while constructing a mapping found unhashable key"


def test_builtin_scenario_is_read_by_the_strict_loader():
    data = read_structured(builtin_path("uav_ugv"))
    assert data == yaml.safe_load(builtin_path("uav_ugv").read_text())


@pytest.mark.parametrize("name, content, text", [  # the messages of tests/test_cli.py keep their form
    ("bad.yaml", b"leader: [1, 2\nfoo: }", "bad.yaml:2:4: YAML syntax error"),
    ("ctl.yaml", 'é: "\x01"'.encode(), "ctl.yaml:1:5: YAML does not allow the character '\\x01' (U+0001)"),
    ("tag.yaml", b"a: !!python/object/apply:os.system [echo]\n",
     "tag.yaml:1:4: YAML tag 'tag:yaml.org,2002:python/object/apply:os.system' refused"),
    ("bad.json", b'{"a": 1,\n "x": ]}', "bad.json:2:7: JSON syntax error: Expecting value"),
])
def test_syntax_errors_keep_file_line_and_column(tmp_path, name, content, text):
    p = tmp_path / name
    p.write_bytes(content)
    assert text in _one_line_error(p)


# ---------------------------------------------------------------------- output locks held by another process
def tree(folder):  # noqa: ANN001, ANN201
    """Every file under ``folder`` (the lock file included) with its bytes, and every folder."""
    return {str(p.relative_to(folder)): p.read_bytes() if p.is_file() else None for p in sorted(folder.rglob("*"))}


def one_line(err):  # noqa: ANN001, ANN201
    """The one error line of a command's stderr (warnings aside); fails on a traceback or more lines."""
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("warning:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_lock_taken_by_another_process_is_refused_and_the_file_kept(tmp_path, other_run_holds):
    from petic_env.safeio import LOCK_NAME, lock_output_dir, output_session

    pid = other_run_holds(tmp_path)
    before = tree(tmp_path)
    assert before[LOCK_NAME] == f"{pid}\n".encode()
    with pytest.raises(ConfigError, match=rf"^--out: {tmp_path} is in use by another petic run \(pid {pid}\)"):
        with output_session():
            lock_output_dir(tmp_path, "--out")
    assert tree(tmp_path) == before


def _refuse(x):  # noqa: ANN001, ANN202 - a task that fails (module level: its cache key pickles it)
    raise ConfigError("x", f"refused {x}")


def test_failed_run_removes_the_cache_folders_it_created(tmp_path):
    """``map_tasks`` creates its cache folder through safeio: a run that fails before a result is cached leaves
    no empty ``cache/`` (nor ``cache/simulate-<hash>/``) behind; a cache that existed stays."""
    from petic_env.distributed import map_tasks
    from petic_env.safeio import output_session

    cache = tmp_path / "new" / "cache" / "simulate-x"
    with pytest.raises(Exception, match="refused"), output_session():
        map_tasks(_refuse, [1], backend="local", cache_dir=cache)
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "kept").mkdir()
    with pytest.raises(Exception, match="refused"), output_session():
        map_tasks(_refuse, [1], backend="local", cache_dir=tmp_path / "kept" / "simulate-x")
    assert [p.name for p in tmp_path.iterdir()] == ["kept"] and list((tmp_path / "kept").iterdir()) == []
    with output_session():
        assert map_tasks(abs, [-1, 2], backend="local", cache_dir=cache) == [1, 2]
    assert len(list(cache.glob("*.pkl"))) == 2
