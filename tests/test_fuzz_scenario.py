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
