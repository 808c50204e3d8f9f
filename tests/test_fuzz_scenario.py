"""Property-based tests of the scenario loader: any file, any mapping, any damage to the shipped scenario.

The contract (``docs/scenario-format.md``): loading either returns a valid :class:`Scenario` (every
matrix finite) or raises :class:`~petic_env.errors.ConfigError` naming a field (never an empty
name) -- no other exception type, whatever the input.
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import yaml
from fuzzing import JSONISH, fuzz_settings  # tests/ is on sys.path
from hypothesis import given
from hypothesis import strategies as st

from petic_env.errors import ConfigError
from petic_env.scenario import Scenario
from petic_env.scenarios import builtin_path

BASE = yaml.safe_load(builtin_path("uav_ugv").read_text())


def _leaf_paths(data, prefix=()):  # noqa: ANN001, ANN202
    yield prefix
    if isinstance(data, dict):
        for k, v in data.items():
            yield from _leaf_paths(v, (*prefix, k))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            yield from _leaf_paths(v, (*prefix, i))


PATHS = [p for p in _leaf_paths(BASE) if p]


def _check_outcome(make) -> None:  # noqa: ANN001
    try:
        sc = make()
    except ConfigError as exc:
        assert exc.field, f"empty field name in {exc}"
        assert str(exc).startswith(f"{exc.field}: ")
        return
    assert isinstance(sc, Scenario)
    for arr in (sc.adjacency, sc.pinning, sc.leader.C, sc.leader.D, sc.leader.initial_state,
                *(getattr(f, k) for f in sc.followers for k in ("C", "D", "Xi", "Phi", "Theta", "initial_state"))):
        assert np.all(np.isfinite(arr))
    again = Scenario.from_dict(sc.to_dict())  # what loads also saves and loads back
    assert again.to_dict() == sc.to_dict()


@fuzz_settings(150)
@given(data=st.data())
def test_damaged_builtin_scenario(data):
    """Replace (or delete) one entry anywhere in the shipped scenario by an arbitrary value."""
    d = copy.deepcopy(BASE)
    path = data.draw(st.sampled_from(PATHS), label="path")
    parent = d
    for k in path[:-1]:
        parent = parent[k]
    if isinstance(parent, dict) and data.draw(st.booleans(), label="delete"):
        del parent[path[-1]]
    else:
        parent[path[-1]] = data.draw(JSONISH, label="value")
    _check_outcome(lambda: Scenario.from_dict(d))


@fuzz_settings(100)
@given(value=JSONISH)
def test_arbitrary_mappings(value):
    _check_outcome(lambda: Scenario.from_dict(value))


@fuzz_settings(100)
@given(extra=st.dictionaries(st.sampled_from(sorted(Scenario._KEYS)), JSONISH, max_size=3))
def test_arbitrary_top_level_fields(extra):
    d = {**copy.deepcopy(BASE), **extra}
    _check_outcome(lambda: Scenario.from_dict(d))


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
@fuzz_settings(100)
@given(raw=st.one_of(st.binary(max_size=300),
                     st.text(max_size=300).map(lambda t: t.encode("utf-8", "surrogatepass"))))
def test_arbitrary_file_bytes(tmp_path_factory, suffix, raw):
    path = tmp_path_factory.mktemp("fuzz") / f"scenario{suffix}"
    path.write_bytes(raw)
    _check_outcome(lambda: Scenario.load(path))


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
@fuzz_settings(60)
@given(data=st.data())
def test_damaged_file_text(tmp_path_factory, suffix, data):
    """The shipped scenario as text with a slice cut out or replaced: a syntax error names file:line:column."""
    text = yaml.safe_dump(BASE) if suffix == ".yaml" else json.dumps(BASE, indent=1)
    a = data.draw(st.integers(0, len(text)), label="start")
    b = data.draw(st.integers(a, min(len(text), a + 40)), label="end")
    text = text[:a] + data.draw(st.text(max_size=5), label="insert") + text[b:]
    path = tmp_path_factory.mktemp("fuzz") / f"scenario{suffix}"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    _check_outcome(lambda: Scenario.load(path))


# ---------------------------------------------------------------------- hostile input (issue 25)
import re  # noqa: E402

from petic_env.errors import NAME_PATTERN  # noqa: E402

NAME_SPOTS = [("name",), ("leader", "name"), ("followers", 0, "name"), ("followers", 3, "kind"), ("controllers",)]


@fuzz_settings(150)
@given(data=st.data())
def test_arbitrary_names(data):
    """Any text as a name: refused (ConfigError), or accepted and then safe by the documented pattern."""
    spot = data.draw(st.sampled_from(NAME_SPOTS), label="spot")
    name = data.draw(st.one_of(st.text(max_size=80), st.from_regex(r"[A-Za-z0-9_.+/\\-]{0,70}", fullmatch=True)),
                     label="name")
    d = copy.deepcopy(BASE)
    if spot == ("controllers",):
        d["controllers"] = {name: d["controllers"]["petic"]}
    else:
        parent = d
        for k in spot[:-1]:
            parent = parent[k]
        parent[spot[-1]] = name
    _check_outcome(lambda: Scenario.from_dict(d))
    try:
        sc = Scenario.from_dict(d)
    except ConfigError as exc:
        assert all(ch.isprintable() for ch in str(exc)) and len(str(exc)) <= 500
        return
    names = [sc.name, sc.leader.name, *sc.agent_names, *(f.kind for f in sc.followers), *sc.controllers]
    assert name in names
    assert NAME_PATTERN.fullmatch(name) and ".." not in name and "/" not in name


YAML_TEXT = yaml.safe_dump(BASE, sort_keys=False, default_flow_style=None)
LINES = YAML_TEXT.splitlines()
VALUE_LINES = [i for i, line in enumerate(LINES) if re.match(r"^\s*(- )?[A-Za-z_]\w*: \S", line)]
NUMBER_LINES = [i for i in VALUE_LINES if isinstance(yaml.safe_load(LINES[i].split(": ", 1)[1]), int | float)
                and not isinstance(yaml.safe_load(LINES[i].split(": ", 1)[1]), bool)]


def _with_value(i: int, value: str) -> list[str]:
    lines = list(LINES)
    key, _ = lines[i].split(": ", 1)
    lines[i] = f"{key}: {value}"
    return lines


def _load_text(tmp_path_factory, text: str):  # noqa: ANN001, ANN202
    path = tmp_path_factory.mktemp("fuzz") / "scenario.yaml"
    path.write_text(text, encoding="utf-8")
    return lambda: Scenario.load(path)


@fuzz_settings(60)
@given(data=st.data())
def test_yaml_anchors_and_aliases_anywhere_are_refused(tmp_path_factory, data):
    i = data.draw(st.sampled_from(VALUE_LINES), label="line")
    value = LINES[i].split(": ", 1)[1]
    anchor = data.draw(st.from_regex(r"[A-Za-z0-9_]{1,12}", fullmatch=True), label="anchor")
    how = data.draw(st.sampled_from(["anchor", "alias", "both"]), label="how")
    if how == "anchor":
        lines = _with_value(i, f"&{anchor} {value}")
    elif how == "alias":
        lines = _with_value(i, f"*{anchor}")
    else:
        j = data.draw(st.sampled_from([j for j in VALUE_LINES if j > i] or [i]), label="alias line")
        lines = _with_value(i, f"&{anchor} {value}")
        key, _ = lines[j].split(": ", 1)
        lines[j] = f"{key}: *{anchor}"
    load = _load_text(tmp_path_factory, "\n".join(lines) + "\n")
    with pytest.raises(ConfigError, match=r"YAML (anchor|alias) .* refused|YAML syntax error"):
        load()


@fuzz_settings(60)
@given(data=st.data())
def test_yaml_duplicate_keys_nesting_and_quoted_numbers(tmp_path_factory, data):
    """A line duplicated, a value nested in brackets, a number quoted: a ConfigError or a valid scenario."""
    i = data.draw(st.sampled_from(VALUE_LINES), label="line")
    how = data.draw(st.sampled_from(["duplicate", "nest", "quote", "scalar"]), label="how")
    lines = list(LINES)
    if how == "duplicate":
        lines.insert(i + 1, re.sub(r"^(\s*)- ", r"\1  ", lines[i]))  # the same key again, in the same mapping
        load = _load_text(tmp_path_factory, "\n".join(lines) + "\n")
        with pytest.raises(ConfigError, match="duplicate key"):
            load()
        return
    if how == "nest":
        k = data.draw(st.integers(1, 200), label="depth")
        lines = _with_value(i, "[" * k + LINES[i].split(": ", 1)[1] + "]" * k)
    elif how == "quote":
        i = data.draw(st.sampled_from(NUMBER_LINES), label="number line")
        lines = _with_value(i, repr(str(yaml.safe_load(LINES[i].split(": ", 1)[1]))))
        load = _load_text(tmp_path_factory, "\n".join(lines) + "\n")
        with pytest.raises(ConfigError, match="expected|got '"):
            load()
        return
    else:
        scalar = data.draw(st.text(max_size=12), label="scalar")
        lines = _with_value(i, json.dumps(scalar))  # any string, quoted
    _check_outcome(_load_text(tmp_path_factory, "\n".join(lines) + "\n"))
