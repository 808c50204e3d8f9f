"""Scenario / controller configuration: validation, Assumption 2 report, file round trip,
and the per-axis block convention of the paper's example (petic_env/scenario.py)."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

import petic_env
from petic_env import ConfigError, ControllerConfig, Scenario
from petic_env.scenario import axis_blocks_to_matrix, axis_permutation


# ---------------------------------------------------------------------- helpers
def assert_config_error(field: str, fn, *args, match: str | None = None, **kwargs) -> ConfigError:
    """``fn`` raises ConfigError whose field is ``field`` and whose message starts with it."""
    with pytest.raises(ConfigError) as info:
        fn(*args, **kwargs)
    err = info.value
    assert err.field == field, f"expected field {field!r}, got {err.field!r} ({err})"
    assert str(err).startswith(f"{field}: ")
    if match is not None:
        assert match in str(err), str(err)
    return err


@pytest.fixture()
def base_dict(linear_scenario, controller_factory) -> dict:
    """File mapping of a valid 2-follower linear scenario with one controller preset ``test``."""
    sc = linear_scenario(controller=controller_factory(2))
    d = sc.to_dict()
    Scenario.from_dict(d)  # valid as is
    return copy.deepcopy(d)


def with_change(d: dict, path: tuple, value) -> dict:
    d = copy.deepcopy(d)
    node = d
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return d


def _get(d: dict, path: tuple):
    for key in path:
        d = d[key]
    return d


def without(d: dict, path: tuple) -> dict:
    d = copy.deepcopy(d)
    node = d
    for key in path[:-1]:
        node = node[key]
    del node[path[-1]]
    return d


# ---------------------------------------------------------------------- validation
F0, F1 = "followers[agent_0]", "followers[agent_1]"
CT = "controllers.test"

SHAPE_CASES = [
    # (path in the file mapping, new value, expected field, expected text)
    (("followers", 0, "C"), [[0, 1, 0], [0, 0, 1]], f"{F0}.C", "square"),
    (("followers", 0, "D"), np.eye(3).tolist(), f"{F0}.D", "shape (2, 2)"),
    (("followers", 0, "Xi"), np.eye(3, 2).tolist(), f"{F0}.Xi", "shape (2, n0)"),
    (("followers", 0, "Xi"), np.eye(2, 3).tolist(), f"{F0}.Xi", "expected shape (2, 2)"),
    (("followers", 0, "Phi"), np.eye(2, 3).tolist(), f"{F0}.Phi", "shape (m, 2)"),
    (("followers", 0, "Theta"), np.eye(3, 2).tolist(), f"{F0}.Theta", "shape (2, 2)"),
    (("followers", 0, "offset"), [0.0, 0.0, 0.0], f"{F0}.offset", "length 2"),
    (("followers", 0, "initial_state"), [0.0, 0.0, 0.0], f"{F0}.initial_state", "length 2"),
    (("leader", "C"), [[0, 1, 0], [0, 0, 1]], "leader.C", "square"),
    (("leader", "D"), np.eye(3).tolist(), "leader.D", "shape (2, 2)"),
    (("leader", "initial_state"), [1.0], "leader.initial_state", "length 2"),
    (("adjacency",), np.zeros((3, 3)).tolist(), "adjacency", "shape (2, 2)"),
    (("pinning",), [1.0, 0.0, 0.0], "pinning", "length 2"),
]


@pytest.mark.parametrize(("path", "value", "field", "text"), SHAPE_CASES,
                         ids=[c[2] + ":" + c[3] for c in SHAPE_CASES])
def test_wrong_shapes_name_the_field(base_dict, path, value, field, text):
    """Every wrongly shaped matrix/vector is a ConfigError naming that field."""
    assert_config_error(field, Scenario.from_dict, with_change(base_dict, path, value), match=text)


def test_followers_must_share_virtual_dimension(base_dict):
    """All Phi_i have the same number of rows m; a follower with m = 3 is rejected."""
    d = with_change(base_dict, ("followers", 1, "Phi"), np.eye(3, 2).tolist())
    d = with_change(d, ("followers", 1, "Theta"), np.eye(2, 3).tolist())
    assert_config_error(f"{F1}.Phi", Scenario.from_dict, d, match="m = 2")


def test_rank_of_phi_must_equal_n_i(base_dict):
    """Assumption 4: rank(Phi_i) = n_i."""
    d = with_change(base_dict, ("followers", 0, "Phi"), [[1, 0], [1, 0], [0, 0]])
    d = with_change(d, ("followers", 0, "Theta"), np.eye(2, 3).tolist())
    assert_config_error(f"{F0}.Phi", Scenario.from_dict, d, match="rank")


def test_theta_must_be_a_left_inverse(base_dict):
    """Assumption 4: Theta_i Phi_i = I_{n_i}."""
    d = with_change(base_dict, ("followers", 0, "Theta"), [[2, 0], [0, 1]])
    assert_config_error(f"{F0}.Theta", Scenario.from_dict, d, match="Theta_i Phi_i = I_2")


def test_virtual_dimension_at_least_n_i(base_dict):
    """m >= n_i."""
    d = with_change(base_dict, ("followers", 0, "Phi"), [[1, 0]])
    d = with_change(d, ("followers", 0, "Theta"), [[1], [0]])
    assert_config_error(f"{F0}.Phi", Scenario.from_dict, d, match="m = 1 must be >= n_i = 2")


@pytest.mark.parametrize(("key", "value", "text"), [
    ("adjacency", [[1.0, 1.0], [0.5, 0.0]], "a_ii = 0"),
    ("adjacency", [[0.0, -1.0], [0.5, 0.0]], "non-negative"),
    ("pinning", [1.0, -0.1], "non-negative"),
    ("pinning", [0.0, 0.0], "B != 0"),
])
def test_graph_weights(base_dict, key, value, text):
    """a_ii = 0, a_ij >= 0, b_i >= 0 and B != 0 (section II-B)."""
    assert_config_error(key, Scenario.from_dict, with_change(base_dict, (key,), value), match=text)


@pytest.mark.parametrize(("key", "value", "text"), [
    ("trigger_weight", -1.0, "positive definite"),
    ("trigger_weight", np.diag([1.0, 1.0, -0.5, 1.0]).tolist(), "positive definite"),
    ("trigger_weight", [[1.0, 0.5, 0, 0], [0, 1.0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "symmetric"),
    ("trigger_weight", np.eye(3).tolist(), "(mN, mN)"),
    ("trigger_weight", np.ones((2, 3)).tolist(), "square matrix"),
    ("sampling_period", 0.0, "Delta > 0"),
    ("sampling_period", -0.1, "Delta > 0"),
    ("sampling_period", 0.015, "whole multiple of dt"),
    ("sampling_period", 0.004, "whole multiple of dt"),
    ("initial_threshold", 0.99, "psi_1 >= 1"),
    ("trigger_threshold", 0.5, "psi_2 >= 1"),
    ("decay_rate", 0.0, "gamma > 0"),
    ("decay_rate", -1.0, "gamma > 0"),
    ("actuation_delay", 0.1, "Assumption 8"),
    ("actuation_delay", 0.25, "Assumption 8"),
    ("actuation_delay", -0.01, "tau_s >= 0"),
    ("alpha", -1.0, "alpha >= 0"),
    ("energy_offset", -1.0, "tau >= 0"),
    ("gains", [-0.3, -0.3, -0.3], "expected 2 gains"),
    ("impulse_form", "multiplicative", "additive"),
])
def test_controller_parameters(base_dict, key, value, text):
    """Controller constraints of section III (P > 0, Delta > 0 a multiple of dt, psi >= 1,
    gamma > 0, tau_s < Delta) are ConfigErrors naming controllers.<preset>.<field>."""
    d = with_change(base_dict, ("controllers", "test", key), value)
    assert_config_error(f"{CT}.{key}", Scenario.from_dict, d, match=text)


def test_controller_direct_construction_names_controller_fields(controller_factory):
    """Built in code, the prefix is ``controller.``; the size of P is checked against a scenario."""
    assert_config_error("controller.trigger_threshold", controller_factory, 2, trigger_threshold=0.9)
    assert_config_error("controller.actuation_delay", controller_factory, 2, sampling_period=0.1,
                        actuation_delay=0.1)
    c = controller_factory(4, trigger_weight=np.eye(3), sampling_period=0.009)  # fine on its own
    assert c.trigger_weight.shape == (3, 3)
    sc = petic_env.load_scenario("uav_ugv")
    assert_config_error("controller.trigger_weight", sc.validate_controller, c, match="(24, 24)")
    assert_config_error("controller.gains", sc.validate_controller, controller_factory(2))


@pytest.mark.parametrize(("path", "field"), [
    (("horizn",), "horizn"),
    (("followers", 0, "Phii"), "followers[0].Phii"),
    (("leader", "x0"), "leader.x0"),
    (("controllers", "test", "sampling_perod"), f"{CT}.sampling_perod"),
    (("followers", 1, "nonlinearity", "amplitudes"), "followers[1].nonlinearity.amplitudes"),
])
def test_unknown_keys(base_dict, path, field):
    """A typo in any mapping is rejected with the dotted path of the unknown key."""
    assert path[-1] not in _get(base_dict, path[:-1])
    assert_config_error(field, Scenario.from_dict, with_change(base_dict, path, 1.0), match="unknown key")


@pytest.mark.parametrize(("path", "field"), [
    (("controllers", "test", "alpha"), f"{CT}.alpha"),
    (("leader",), "leader"),
    (("followers", 0, "Xi"), "followers[0].Xi"),
])
def test_missing_required_keys(base_dict, path, field):
    assert_config_error(field, Scenario.from_dict, without(base_dict, path), match="missing")


def test_unknown_nonlinearity_kind(base_dict):
    d = with_change(base_dict, ("followers", 0, "nonlinearity"), {"kind": "cosine"})
    assert_config_error("followers[0].nonlinearity.kind", Scenario.from_dict, d, match="cosine")
    d = with_change(base_dict, ("leader", "nonlinearity"), "cosine")
    assert_config_error("leader.nonlinearity.kind", Scenario.from_dict, d)


def test_nonlinearity_indices_must_fit_the_state(base_dict):
    d = with_change(base_dict, ("followers", 0, "nonlinearity"),
                    {"kind": "sine", "amplitude": [1.0], "frequency": [1.0], "inputs": [0], "outputs": [2]})
    assert_config_error(f"{F0}.nonlinearity.outputs", Scenario.from_dict, d, match="[0, 1]")


@pytest.mark.parametrize(("path", "field"), [
    (("followers", 0, "C", 0, 1), "followers[0].C"),
    (("followers", 1, "Phi", 1, 1), "followers[1].Phi"),
    (("followers", 0, "offset", 0), f"{F0}.offset"),
    (("leader", "initial_state", 1), "leader.initial_state"),
    (("pinning", 0), "pinning"),
    (("adjacency", 0, 1), "adjacency"),
    (("controllers", "test", "alpha"), f"{CT}.alpha"),
    (("controllers", "test", "gains", 0), f"{CT}.gains"),
    (("controllers", "test", "trigger_weight"), f"{CT}.trigger_weight"),
    (("dt",), "dt"),
    (("followers", 0, "power"), f"{F0}.power"),
])
def test_nan_entries(base_dict, path, field):
    """NaN anywhere is rejected, naming the field."""
    assert_config_error(field, Scenario.from_dict, with_change(base_dict, path, float("nan")))


@pytest.mark.parametrize(("key", "value"), [("noise", "correlated"), ("energy_model", "quadratic"),
                                            ("dt", 0.0), ("horizon", -1.0), ("update_cost", -0.5)])
def test_scenario_level_fields(base_dict, key, value):
    assert_config_error(key, Scenario.from_dict, with_change(base_dict, (key,), value))


def test_paper_H_together_with_adjacency_is_rejected(base_dict):
    d = with_change(base_dict, ("paper_H",), [[1, 0], [0, 1]])
    assert_config_error("paper_H", Scenario.from_dict, d, match="not both")


def test_invalid_paper_H_names_the_file_key(base_dict):
    """ConfigError's contract: the message starts with the offending field of the file."""
    d = without(without(base_dict, ("adjacency",)), ("pinning",))
    d["paper_H"] = [[1, -1], [0, 1]]  # negative off-diagonal: a_12 < 0
    assert_config_error("paper_H", Scenario.from_dict, d)


def test_replace_rejects_unknown_fields(uav_ugv):
    assert_config_error("nosie", uav_ugv.replace, nosie="shared")
    c = uav_ugv.controller("petic")
    assert_config_error("controller.gain", c.replace, gain=[0.0])
    assert_config_error("controller", uav_ugv.controller, "petic-typo")


# ---------------------------------------------------------------------- Assumption 2
def test_assumption2_is_reported_not_raised(uav_ugv, linear_scenario):
    """Assumption 2 (Xi C0 = C Xi, Xi D0 = D Xi) is a report; residuals are max-abs entries."""
    rep = uav_ugv.assumption2()
    assert rep.holds is False
    assert rep.per_agent() == [False] * 4
    # UAV x-axis block: C_i - C_0 = [[0, 0], [-0.9, 0.9]] -> residual 0.9; UGV: 0.8.
    assert rep.drift_residual == pytest.approx((0.9, 0.9, 0.8, 0.8))
    for f in uav_ugv.followers:
        assert np.abs(f.Xi @ uav_ugv.leader.D - f.D @ f.Xi).max() > 0
    ok = linear_scenario()
    assert ok.assumption2().holds
    # a violating linear scenario constructs fine and is flagged for that agent only
    bad = linear_scenario(followers=[dict(initial_state=[1.0, 0.0]),
                                     dict(initial_state=[0.0, 1.0], C=[[0.0, 1.0], [-2.0, 0.0]])])
    assert bad.assumption2().per_agent() == [True, False]
    assert not bad.assumption2().holds


def test_assumption2_with_a_selection_xi(linear_scenario):
    """Xi selecting a block of the leader satisfies Assumption 2 when C_i, D_i are that block."""
    C0 = np.zeros((3, 3))
    C0[:2, :2] = [[0.0, 1.0], [-1.0, -0.2]]
    C0[2, 2] = 0.7
    D0 = np.zeros((3, 3))
    D0[:2, :2] = [[0.0, 0.3], [0.0, 0.2]]
    D0[2, 2] = 0.5
    Xi = np.eye(2, 3)
    sc = linear_scenario(C0=C0, D0=D0, leader_x0=[1.0, 0.0, 1.0], followers=[
        dict(C=C0[:2, :2], D=D0[:2, :2], Xi=Xi, Phi=np.eye(2), Theta=np.eye(2), initial_state=[1, 1]),
        dict(C=C0[:2, :2], D=D0[:2, :2] + 1e-3, Xi=Xi, Phi=np.eye(2), Theta=np.eye(2),
             initial_state=[1, 1])])
    rep = sc.assumption2()
    assert rep.per_agent() == [True, False]
    assert rep.diffusion_residual[1] == pytest.approx(1e-3)


# ---------------------------------------------------------------------- the built-in example
def test_builtin_matches_the_printed_example(uav_ugv):
    """Section IV: two UAVs (n = 6), two UGVs (n = 4), m = 6, step 0.003, tau_i = tau + beta_i t,
    and the printed PETIC parameters."""
    assert uav_ugv.follower_dims == [6, 6, 4, 4]
    assert uav_ugv.virtual_dim == 6 and uav_ugv.leader.dim == 6
    assert uav_ugv.dt == 0.003 and uav_ugv.noise == "shared" and uav_ugv.energy_model == "linear"
    assert [f.power for f in uav_ugv.followers] == [0.005, 0.005, 0.0047, 0.0047]
    np.testing.assert_array_equal(uav_ugv.leader.initial_state[:3], [1.55, -1.5, 10.01])
    np.testing.assert_array_equal(uav_ugv.followers[2].initial_state, [10.51, -7.7, 2, -2.92])
    np.testing.assert_array_equal(uav_ugv.followers[0].offset, [3, 3, 0, 0, 0, 0])
    c = uav_ugv.controller("petic")
    np.testing.assert_array_equal(c.gains, [-1.51, -2.38, -3.41, -1.10])
    assert (c.alpha, c.energy_offset, c.sampling_period) == (12.34, 0.003, 0.009)
    assert (c.initial_threshold, c.trigger_threshold, c.decay_rate) == (1.4, 1.001, 0.0019)
    np.testing.assert_array_equal(c.weight_matrix(24), 0.95 * np.eye(24))
    d = uav_ugv.controller("petic-delay")
    assert d.actuation_delay == 0.04 and d.impulse_form == "reset"
    ugv = uav_ugv.followers[2]
    sel = np.eye(6)[[0, 1, 3, 4]]
    np.testing.assert_array_equal(ugv.Xi, sel)
    np.testing.assert_array_equal(ugv.Theta, sel)
    np.testing.assert_array_equal(ugv.Phi, sel.T)


# ---------------------------------------------------------------------- axis conventions
def test_axis_permutation_is_the_documented_reordering():
    """Pi maps (eta_x, v_x, eta_y, v_y, eta_z, v_z) to (eta_x, eta_y, eta_z, v_x, v_y, v_z)."""
    Pi = axis_permutation(3)
    x_axis = np.array([10.0, 11.0, 20.0, 21.0, 30.0, 31.0])  # (eta, v) per axis
    np.testing.assert_array_equal(Pi @ x_axis, [10.0, 20.0, 30.0, 11.0, 21.0, 31.0])
    np.testing.assert_array_equal(Pi @ Pi.T, np.eye(6))


def test_axis_blocks_to_matrix_hand_example():
    """Blocks [[a, b], [c, d]] (x) and [[e, f], [g, h]] (y) on (eta_x, eta_y, v_x, v_y)."""
    a, b, c, d, e, f, g, h = range(1, 9)
    M = axis_blocks_to_matrix([[[a, b], [c, d]], [[e, f], [g, h]]])
    expected = np.array([[a, 0, b, 0],
                         [0, e, 0, f],
                         [c, 0, d, 0],
                         [0, g, 0, h]], dtype=float)
    np.testing.assert_array_equal(M, expected)
    assert_config_error("blocks[1]", axis_blocks_to_matrix, [np.eye(2), np.eye(3)])
    assert_config_error("blocks", axis_blocks_to_matrix, [])


def test_example_kinematics_d_eta_is_v(uav_ugv):
    """With the per-axis blocks converted, d eta/dt = v for every agent (leader too):
    top-left n/2 block of C is 0 and top-right is I; D's top-right is diag(d_i) as printed."""
    agents = [uav_ugv.leader, *uav_ugv.followers]
    for agent in agents:
        n = agent.C.shape[0]
        h = n // 2
        np.testing.assert_array_equal(agent.C[:h, :h], np.zeros((h, h)))
        np.testing.assert_array_equal(agent.C[:h, h:], np.eye(h))
        np.testing.assert_array_equal(agent.D[:h, :h], np.zeros((h, h)))
    np.testing.assert_array_equal(uav_ugv.leader.D[:3, 3:], 0.01 * np.eye(3))
    np.testing.assert_array_equal(uav_ugv.followers[0].D[:3, 3:], np.diag([1.5, 1.9, 1.7]))
    np.testing.assert_array_equal(uav_ugv.followers[3].D[:2, 3 - 1:], np.diag([1.5, 1.9]))
    # velocity rows of the UAV x axis: dv_x = (-0.9 eta_x + 0.9 v_x) dt
    C1 = uav_ugv.followers[0].C
    assert C1[3, 0] == -0.9 and C1[3, 3] == 0.9 and C1[3, 1] == 0 and C1[3, 4] == 0


# ---------------------------------------------------------------------- files
@pytest.mark.parametrize("suffix", [".yaml", ".yml", ".json"])
def test_file_round_trip(tmp_path, uav_ugv, linear_scenario, controller_factory, suffix):
    """save then load gives the same mapping (to_dict), for the builtin and a custom scenario."""
    custom = linear_scenario(controller=controller_factory(2, trigger_weight=np.diag([1.0, 2.0, 3.0, 4.0]),
                                                           actuation_delay=0.03, impulse_form="reset"),
                             noise="independent", energy_model="per_update", update_cost=0.25)
    for sc in (uav_ugv, custom):
        path = tmp_path / f"{sc.name}{suffix}"
        sc.save(path)
        loaded = Scenario.load(path)
        assert loaded.to_dict() == sc.to_dict()
        assert petic_env.load_scenario(path).to_dict() == sc.to_dict()
        for a, b in zip(loaded.followers, sc.followers, strict=True):
            np.testing.assert_array_equal(a.Phi, b.Phi)
    if suffix == ".json":
        assert json.loads((tmp_path / f"{custom.name}.json").read_text())["noise"] == "independent"


def test_builtin_file_loads(uav_ugv):
    from petic_env.scenarios import BUILTIN_SCENARIOS, builtin_path

    assert "uav_ugv" in BUILTIN_SCENARIOS
    assert Scenario.load(builtin_path("uav_ugv")).to_dict() == uav_ugv.to_dict()
    assert petic_env.load_scenario("uav_ugv") is uav_ugv  # cached


def test_unsupported_suffix_and_missing_files(tmp_path, uav_ugv):
    assert_config_error("path", uav_ugv.save, tmp_path / "scenario.toml")
    txt = tmp_path / "scenario.txt"
    txt.write_text("{}")
    assert_config_error("scenario", Scenario.load, txt, match="scenario.txt")
    assert_config_error("scenario", Scenario.load, tmp_path / "missing.yaml", match="not found")
    assert_config_error("scenario", petic_env.load_scenario, "uav-ugv")
    assert_config_error("scenario", petic_env.load_scenario, str(txt))


def test_controller_round_trip(uav_ugv):
    for name, c in uav_ugv.controllers.items():
        again = ControllerConfig.from_dict(c.to_dict(), name)
        assert again.to_dict() == c.to_dict() and again.name == name


# ---------------------------------------------------------------------- hostile input (issue 25)
from petic_env.errors import MAX_ERROR_LENGTH, NAME_PATTERN  # noqa: E402

HOSTILE_NAMES = ["a/b", "x/../../ESCAPED", "..", "a\x00b", "\u202eevil", "\x1b[31m", "", "a" * 200, "a b", "a\n"]
NAME_RULE_TEXT = "expected a name of 1 to 64 characters: an ASCII letter or digit, then letters, digits"


def _no_raw_controls(text: str) -> bool:
    return all(ch.isprintable() for ch in text)


@pytest.mark.parametrize("name", HOSTILE_NAMES)
@pytest.mark.parametrize(("path", "field"), [
    (("followers", 1, "name"), "followers[1].name"),
    (("followers", 0, "kind"), "followers[0].kind"),
    (("leader", "name"), "leader.name"),
    (("name",), "name"),
])
def test_hostile_names_are_refused_naming_the_field(base_dict, name, path, field):
    err = assert_config_error(field, Scenario.from_dict, with_change(base_dict, path, name), match=NAME_RULE_TEXT)
    assert _no_raw_controls(str(err)) and len(str(err)) <= MAX_ERROR_LENGTH


@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_hostile_preset_names_are_refused(base_dict, name):
    d = copy.deepcopy(base_dict)
    d["controllers"] = {name: d["controllers"]["test"]}
    with pytest.raises(ConfigError) as info:
        Scenario.from_dict(d)
    err = info.value
    assert err.field.startswith("controllers[") and str(err).startswith(f"{err.field}: {NAME_RULE_TEXT}")
    assert _no_raw_controls(str(err)) and len(str(err)) <= MAX_ERROR_LENGTH


@pytest.mark.parametrize("value", [7, None, True, ["uav"]])
def test_names_must_be_strings(base_dict, value):
    assert_config_error("followers[1].name", Scenario.from_dict, with_change(base_dict, ("followers", 1, "name"), value),
                        match="expected a name")


@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_hostile_names_are_refused_by_the_python_api(linear_scenario, controller_factory, name):
    sc = linear_scenario(controller=controller_factory(2))
    f = sc.followers[0]
    fields = {k: getattr(f, k) for k in f.__dataclass_fields__}
    with pytest.raises(ConfigError, match=r"^follower\.name: expected a name"):
        type(f)(**{**fields, "name": name})
    with pytest.raises(ConfigError, match=r"^followers\[agent_0\]\.kind: expected a name"):
        type(f)(**{**fields, "kind": name})
    with pytest.raises(ConfigError, match=r"^leader\.name: expected a name"):
        type(sc.leader)(C=sc.leader.C, D=sc.leader.D, initial_state=sc.leader.initial_state, name=name)
    assert_config_error("name", sc.replace, name=name, match=NAME_RULE_TEXT)
    c = next(iter(sc.controllers.values()))
    assert_config_error("controller.name", c.replace, name=name, match=NAME_RULE_TEXT)
    assert_config_error("controllers", sc.replace, controllers={name: c}, match=NAME_RULE_TEXT)


def test_every_builtin_and_generated_name_is_safe(uav_ugv):
    from petic_env.scenarios.generated import generated_scenario

    names = [uav_ugv.name, uav_ugv.leader.name, *uav_ugv.agent_names, *(f.kind for f in uav_ugv.followers),
             *uav_ugv.controllers]
    for graph in ("ring", "random"):
        sc = generated_scenario(6, graph)
        names += [sc.name, *sc.agent_names, *sc.controllers]
    assert all(NAME_PATTERN.fullmatch(n) and ".." not in n for n in names), names


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_hostile_names_in_a_file_are_one_line_naming_field_and_file(tmp_path, base_dict, suffix, name):
    import yaml

    p = tmp_path / f"s{suffix}"
    d = with_change(base_dict, ("followers", 1, "name"), name)
    p.write_text(yaml.safe_dump(d) if suffix == ".yaml" else json.dumps(d), encoding="utf-8")
    before = sorted(tmp_path.rglob("*"))
    with pytest.raises(ConfigError) as info:
        Scenario.load(p)
    text = str(info.value)
    assert text.startswith(f"followers[1].name: {NAME_RULE_TEXT}") and text.endswith(f"(in {p})")
    assert _no_raw_controls(text) and len(text) <= MAX_ERROR_LENGTH
    assert sorted(tmp_path.rglob("*")) == before


@pytest.fixture(scope="module")
def small_result():
    from conftest import make_controller, make_linear_scenario

    from petic_env.simulate import simulate

    sc = make_linear_scenario(controller=make_controller(2), horizon=0.3)
    return simulate(sc, next(iter(sc.controllers)), paths=1, seed=0)


@pytest.mark.parametrize("name", ["a/b", "x/../../ESCAPED", "a\x00b", "\u202eevil", "\x1b[31m", "a\n", "a\\b",
                                  "a\u2066b", "a" * 300])
def test_write_figures_refuses_hostile_names_and_writes_nothing(tmp_path, small_result, name):
    """Defence in depth: a result built by hand (or read back) with names no scenario accepts."""
    import dataclasses

    from petic_env.plotting import write_figures

    out = tmp_path / "plots" / "inner"
    result = dataclasses.replace(small_result, agent_names=[small_result.agent_names[0], name])
    with pytest.raises(ConfigError, match=r"^outdir: refusing to write the figure .*nothing was written"):
        write_figures(result, out)
    assert list(tmp_path.rglob("*")) == []  # neither the folder nor a file anywhere under tmp_path
    with pytest.raises(ConfigError, match="^outdir: refusing"):
        write_figures(small_result, out, prefix=name + "/")
    assert list(tmp_path.rglob("*")) == []


def test_write_figures_refuses_a_symlink_out_of_the_folder(tmp_path, small_result):
    from petic_env.plotting import write_figures

    out = tmp_path / "plots"
    out.mkdir()
    (tmp_path / "elsewhere").mkdir()
    (out / "mean_square.png").symlink_to(tmp_path / "elsewhere" / "x.png")
    with pytest.raises(ConfigError, match="mean_square.png"):
        write_figures(small_result, out)
    assert sorted(p.name for p in out.iterdir()) == ["mean_square.png"]
    assert list((tmp_path / "elsewhere").iterdir()) == []


def test_write_figures_writes_every_file_inside_the_folder(tmp_path, small_result):
    from petic_env.plotting import write_figures

    out = tmp_path / "plots"
    paths = write_figures(small_result, out, prefix="run-1_")
    assert {p.parent for p in paths} == {out} and len(paths) == len(set(paths))
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == sorted(p.name for p in paths)
    assert {"run-1_error_agent_0.png", "run-1_error_agent_1.png", "run-1_mean_square.png"} <= {p.name for p in paths}


def test_zero_followers_name_followers(base_dict):
    assert_config_error("followers", Scenario.from_dict, with_change(base_dict, ("followers",), []),
                        match="expected at least one follower")
    d = {k: v for k, v in base_dict.items() if k not in ("adjacency", "pinning")}
    assert_config_error("followers", Scenario.from_dict, {**d, "followers": [], "paper_H": [[1]]},
                        match="expected at least one follower")


def test_dt_larger_than_the_horizon_is_refused(base_dict, linear_scenario):
    d = with_change(base_dict, ("horizon",), 0.005)
    assert_config_error("dt", Scenario.from_dict, d, match="expected dt <= horizon = 0.005")
    assert_config_error("dt", linear_scenario, dt=0.5, horizon=0.1, match="got dt = 0.5")
    sc = linear_scenario(dt=0.1, horizon=0.1)  # one whole step is fine
    assert sc.dt == sc.horizon


@pytest.mark.parametrize(("path", "value", "field", "text"), [
    (("horizon",), "5", "horizon", "expected a number, got the string '5'"),
    (("dt",), "0.01", "dt", "expected a number, got the string '0.01'"),
    (("update_cost",), True, "update_cost", "expected a number, got the bool True"),
    (("adjacency",), [[0, "1e3"], [0.5, 0]], "adjacency[0][1]", "expected a number, got the string '1e3'"),
    (("pinning",), [1.0, "0"], "pinning[1]", "expected a number, got the string '0'"),
    (("leader", "C"), [[0, 1], [b"1", 0]], "leader.C[1][0]", "expected a number, got the bytes b'1'"),
    (("followers", 0, "initial_state"), [True, 0.0], "followers[agent_0].initial_state[0]",
     "expected a number, got the bool True"),
    (("followers", 0, "power"), "0.1", "followers[agent_0].power", "got the string '0.1'"),
    (("controllers", "test", "alpha"), "2000", "controllers.test.alpha", "expected a number, got the string '2000'"),
    (("controllers", "test", "trigger_weight"), "0.5", "controllers.test.trigger_weight",
     "expected a number, got the string '0.5'"),
    (("controllers", "test", "gains"), ["-1", -1], "controllers.test.gains[0]", "got the string '-1'"),
    (("adjacency",), {"scaled_identity": "2", "size": 2}, "adjacency.scaled_identity", "got the string '2'"),
    (("adjacency",), {"identity": "2"}, "adjacency.identity", "expected an integer, got the string '2'"),
])
def test_numbers_only_as_numbers(base_dict, path, value, field, text):
    assert_config_error(field, Scenario.from_dict, with_change(base_dict, path, value), match=text)


def test_quoted_number_in_a_yaml_matrix_is_refused(tmp_path, base_dict):
    import yaml

    p = tmp_path / "s.yaml"
    text = yaml.safe_dump(base_dict, default_flow_style=None).replace("- [0.0, 1.0]", "- [0.0, '1e3']", 1)
    assert "'1e3'" in text
    p.write_text(text)
    with pytest.raises(ConfigError, match=r"^adjacency\[0\]\[1\]: expected a number, got the string '1e3' \(in "):
        Scenario.load(p)
    p.write_text(text.replace("'1e3'", "1e0"))  # an unquoted exponent is a number (YAML 1.2, like JSON)
    assert Scenario.load(p).adjacency[0, 1] == 1.0
