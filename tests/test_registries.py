"""A variant registered but implemented by no engine is refused by every engine that takes its registry (issue 22).

For each registry of :data:`petic_env.laws.REGISTRIES` a fixture registers a new variant -- in the registry and
in whatever the configuration's validation reads -- without implementing it anywhere; each engine must then
refuse the configuration when it is built, with :class:`~petic_env.laws.registry.UnimplementedVariant` naming the
variant and the engine, instead of running it as another variant.

The env step's cases (``env-numba``, ``env-numpy``) go through the hook
:func:`petic_env.laws.registry.check_env_engine`, called where the env engines are built
(``envs/core.py: PeticCore.__init__``), and the config's own tables (``envs/config.py``: the firing rule of
each action mode, the parts of each shield).
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

import petic_env as pe
from petic_env import laws
from petic_env.engines.rows import HAVE_NUMBA
from petic_env.errors import ConfigError, SimulationDiverged
from petic_env.laws import registry

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")

SC = pe.load_scenario("uav_ugv")
BENCH = SC.controller("certified")
NEW = "unimplemented-variant"
SIM_ENGINES = ["reference", "fast", "torch"]
ENV_ENGINES = ["env-numba", "env-numpy"]
#: the engines that take each registry
TAKES = {"nonlinearity": SIM_ENGINES + ENV_ENGINES, "trigger": SIM_ENGINES + ENV_ENGINES, "impulse_form": SIM_ENGINES + ENV_ENGINES,
         "scheme": SIM_ENGINES + ENV_ENGINES, "action_mode": ENV_ENGINES, "reward_term": ENV_ENGINES,
         "reward_mode": ENV_ENGINES, "shield": ENV_ENGINES,
         # chosen by the scenario and controller (laws.registry.feature_variants), taken by every engine
         "petm_threshold": SIM_ENGINES + ENV_ENGINES, "process_noise": SIM_ENGINES + ENV_ENGINES,
         "leader_input": SIM_ENGINES + ENV_ENGINES,
         # the env's network (EnvConfig.packet_loss / switching / proximity_radius), env engines only
         "channel": ENV_ENGINES, "channel_delay": ENV_ENGINES, "graph_process": ENV_ENGINES}
#: the env-only registries the EnvConfig selects through a property (EnvConfig.channel / graph_process)
NETWORK = ("channel", "channel_delay", "graph_process")
#: the registries whose variant the scenario and controller select (laws.registry.FEATURE_SELECTORS)
FEATURES = ("petm_threshold", "process_noise", "leader_input")


def _register(mp: pytest.MonkeyPatch, registry_name: str) -> None:
    """Register ``NEW`` in ``registry_name`` (and what validation reads), implemented nowhere."""
    mp.setitem(laws.REGISTRIES, registry_name, (*laws.REGISTRIES[registry_name], NEW))
    if registry_name == "nonlinearity":
        from petic_env import nonlinearity as nl_mod
        from petic_env.laws import nonlinearity as nl_law

        mp.setattr(nl_law, "MATRIX_KINDS", (*nl_law.MATRIX_KINDS, NEW))
        mp.setattr(nl_law, "KINDS", (*nl_law.KINDS, NEW))
        mp.setattr(nl_mod, "NONLINEARITY_KINDS", (*nl_mod.NONLINEARITY_KINDS, NEW))
    elif registry_name == "trigger":
        import sys

        from petic_env.laws import trigger as tl

        mp.setitem(tl.TRIGGER_CODES, NEW, max(tl.TRIGGER_CODES.values()) + 1)
        mp.setattr(tl, "TRIGGER_RULES", (*tl.TRIGGER_RULES, NEW))
        mp.setattr(tl, "SIMULATION_RULES", (*tl.SIMULATION_RULES, NEW))
        mp.setattr(sys.modules["petic_env.simulate"], "TRIGGERS", (*tl.SIMULATION_RULES, NEW))
    elif registry_name == "impulse_form":
        from petic_env import scenario
        from petic_env.laws import impulse as il

        mp.setitem(il.IMPULSE_FORM_CODES, NEW, max(il.IMPULSE_FORM_CODES.values()) + 1)
        mp.setattr(il, "IMPULSE_FORMS", (*il.IMPULSE_FORMS, NEW))
        mp.setattr(scenario, "IMPULSE_FORMS", (*scenario.IMPULSE_FORMS, NEW))
    elif registry_name == "scheme":
        import sys

        from petic_env import dynamics
        from petic_env.envs import config
        from petic_env.laws import sde

        mp.setitem(sde.SCHEME_CODES, NEW, max(sde.SCHEME_CODES.values()) + 1)
        for mod in (sde, dynamics, sys.modules["petic_env.simulate"]):
            mp.setattr(mod, "SCHEMES", (*sde.SCHEMES, NEW))
        mp.setitem(config._CHOICES, "scheme", (*sde.SCHEMES, NEW))
    elif registry_name == "action_mode":
        from petic_env.envs import config

        mp.setattr(laws, "ACTION_MODES", (*laws.ACTION_MODES, NEW))
        mp.setattr(config, "ACTION_MODES", (*config.ACTION_MODES, NEW))
    elif registry_name == "reward_term":
        from petic_env.laws import reward

        mp.setitem(reward.REWARD_TERMS, NEW, "unimplemented_weight")
    elif registry_name == "reward_mode":
        from petic_env.envs import config
        from petic_env.laws import reward

        mp.setattr(reward, "REWARD_MODES", (*reward.REWARD_MODES, NEW))
        mp.setitem(config._CHOICES, "reward", (*reward.REWARD_MODES, NEW))
    elif registry_name == "shield":
        from petic_env.envs import config

        mp.setattr(laws, "SHIELDS", (*laws.SHIELDS, NEW))
        mp.setattr(config, "SHIELDS", (*config.SHIELDS, NEW))
        mp.setitem(config._MODE_SHIELDS, "trigger", (*config._MODE_SHIELDS["trigger"], NEW))  # a shield of a mode
    elif registry_name in NETWORK:  # what EnvConfig selects: NEW, whatever its options
        from petic_env.envs import config

        mp.setattr(config.EnvConfig, registry_name, property(lambda self: NEW))
    elif registry_name in FEATURES:  # what the configuration selects: NEW, whatever the scenario and controller
        mp.setitem(registry.FEATURE_SELECTORS, registry_name, lambda scenario, controller: NEW)
    else:  # pragma: no cover - a new registry: give it a case here
        raise AssertionError(f"no case for registry {registry_name!r}")


def _sim_case(registry_name: str) -> tuple[pe.Scenario, pe.ControllerConfig, dict]:
    """The scenario, controller and simulate() arguments that select ``NEW`` in ``registry_name``."""
    sc, c, kw = SC, BENCH, {}
    if registry_name == "nonlinearity":
        from petic_env.nonlinearity import Nonlinearity

        fs = list(SC.followers)
        fs[1] = dataclasses.replace(fs[1], nonlinearity=Nonlinearity(kind=NEW))
        sc = SC.replace(followers=tuple(fs))
    elif registry_name == "trigger":
        kw["trigger"] = NEW
    elif registry_name == "impulse_form":
        c = dataclasses.replace(BENCH, impulse_form=NEW)
    elif registry_name == "scheme":
        kw["scheme"] = NEW
    return sc, c, kw


def _expect(engine: str, registry_name: str):  # noqa: ANN202
    return pytest.raises(registry.UnimplementedVariant, match=rf"{registry_name} variant '{NEW}'.*engine '{engine}'")


SIM_CASES = [(r, e) for r in laws.REGISTRIES for e in TAKES[r] if e in SIM_ENGINES]
# an env selects its rule through action_mode/shield: a new rule reaches the env only with a new mode, so its
# env case is the hook's (below)
ENV_CASES = [(r, e) for r in laws.REGISTRIES for e in TAKES[r] if e in ENV_ENGINES and r != "trigger"]


def test_every_registry_has_cases_and_every_engine_a_declaration():
    assert set(TAKES) == set(laws.REGISTRIES), "a new registry needs its cases in this file"
    decl = registry.declarations()
    assert set(decl) == set(SIM_ENGINES) | set(ENV_ENGINES)
    for engine, implements in decl.items():
        for name in implements:
            assert engine in TAKES[name], (engine, name)
            # a declaration lists registered variants only (the elementwise marker stands for registered kinds)
            assert registry.implemented(implements, name) <= set(laws.REGISTRIES[name]), (engine, name)
    for name, variants in laws.REGISTRIES.items():
        for engine in TAKES[name]:
            assert name in decl[engine], (engine, name)
        ran = set().union(*(registry.implemented(decl[e], name) for e in TAKES[name]))
        assert ran == set(variants), f"{name}: registered variants that no engine implements: {set(variants) - ran}"


def test_the_engines_check_against_the_declarations_of_the_table():
    """The simulation engines' ``IMPLEMENTS`` are the table's objects (``laws/registry.py``), so what the table says is
    what each engine's check reads: a name added to a table entry reaches that engine, and only that one."""
    from petic_env.engines import fast, torch_engine
    from petic_env.simulate import ClosedLoop

    assert ClosedLoop.IMPLEMENTS is registry.REFERENCE_IMPLEMENTS
    assert fast.IMPLEMENTS is registry.FAST_IMPLEMENTS
    assert torch_engine.IMPLEMENTS is registry.TORCH_IMPLEMENTS
    entries = [registry.REFERENCE_IMPLEMENTS, registry.FAST_IMPLEMENTS, registry.TORCH_IMPLEMENTS,
               registry.ENV_NUMBA_IMPLEMENTS, registry.ENV_NUMPY_IMPLEMENTS]
    assert len({id(e) for e in entries}) == len(entries)  # five entries, none shared


@pytest.mark.parametrize(("registry_name", "engine"), SIM_CASES)
def test_a_registered_but_unimplemented_variant_is_refused_by_each_simulation_engine(registry_name, engine,
                                                                                     monkeypatch):
    _register(monkeypatch, registry_name)
    sc, c, kw = _sim_case(registry_name)
    with _expect(engine, registry_name) as info, warnings.catch_warnings():
        warnings.simplefilter("ignore", SimulationDiverged)
        pe.simulate(sc, c, engine=engine, paths=3, seed=0, horizon=0.05, **{"trigger": "petm", **kw})
    assert (info.value.registry, info.value.variant, info.value.engine) == (registry_name, NEW, engine)
    assert isinstance(info.value, ConfigError) and isinstance(info.value, NotImplementedError)


def _env_config(registry_name: str, backend: str) -> dict:
    cfg: dict = {"backend": backend, "horizon": 0.1}
    if registry_name == "nonlinearity":
        cfg["scenario"] = _sim_case("nonlinearity")[0]
    elif registry_name == "impulse_form":
        cfg["scenario"] = SC.replace(controllers={**SC.controllers, "certified": dataclasses.replace(
            BENCH, impulse_form=NEW)})
    elif registry_name == "scheme":
        cfg["scheme"] = NEW
    elif registry_name == "action_mode":
        cfg["action_mode"] = NEW
    elif registry_name == "reward_mode":
        cfg["reward"] = NEW
    elif registry_name == "shield":
        cfg["shield"] = NEW
    return cfg


@pytest.mark.parametrize(("registry_name", "engine"), ENV_CASES)
def test_a_registered_but_unimplemented_variant_is_refused_by_each_env_engine(registry_name, engine, monkeypatch):
    from petic_env.envs.core import EnvConfig, PeticCore

    _register(monkeypatch, registry_name)
    with _expect(engine, registry_name):
        core = PeticCore(EnvConfig(**_env_config(registry_name, engine.split("-")[1])), num_envs=2)
        core.reset(np.ones(2, bool), [np.random.default_rng(b) for b in range(2)])
        core.step(np.zeros((2, core.N)))


@pytest.mark.parametrize(("registry_name", "engine"), ENV_CASES + [("trigger", e) for e in ENV_ENGINES])
def test_the_env_hook_refuses_a_registered_but_unimplemented_variant(registry_name, engine, monkeypatch):
    """:func:`check_env_engine`, the call the env step is to make, refuses each registry's new variant."""
    _register(monkeypatch, registry_name)
    args = dict(scenario=SC, controller=BENCH, trigger="action", scheme="euler", action_mode="trigger",
                reward_mode="integrated", shield=None, channel="lossless", channel_delay="none",
                graph_process="fixed")
    field = {"nonlinearity": "scenario", "impulse_form": "controller", "reward_mode": "reward_mode"}.get(
        registry_name, registry_name)
    if registry_name == "nonlinearity":
        args["scenario"] = _sim_case("nonlinearity")[0]
    elif registry_name == "impulse_form":
        args["controller"] = dataclasses.replace(BENCH, impulse_form=NEW)
    elif field in args:
        args[field] = NEW
    with _expect(engine, registry_name):
        registry.check_env_engine(engine, **args)


def test_the_check_names_an_unregistered_variant_and_a_registry_that_does_not_exist():
    with pytest.raises(ConfigError, match="trigger.*'burst'"):
        registry.check_implements("fast", registry.declarations()["fast"], trigger="burst")
    with pytest.raises(ConfigError, match="registry"):
        registry.check_implements("fast", registry.declarations()["fast"], colour="red")


def test_dispatch_has_no_default_branch():
    from petic_env.laws import impulse, sde, trigger

    with pytest.raises(ValueError, match="no firing rule"):
        trigger.fires(max(trigger.TRIGGER_CODES.values()) + 1, np.ones(3), 1.0, 1.0, 0.0)
    with pytest.raises(ValueError, match="no impulse form"):
        impulse.impulse_jump(np.ones(3), 1.0, np.ones(3), max(impulse.IMPULSE_FORM_CODES.values()) + 1)
    for code_of, name in ((trigger.rule_code, "burst"), (impulse.form_code, "hybrid"), (sde.scheme_code, "heun")):
        with pytest.raises(ConfigError, match=name):
            code_of(name)
    # the compiled nonlinearity dispatch: NaN (stopped by the divergence rule), not 0, for a code that is no kind
    from numba import njit

    from petic_env.laws import nonlinearity as nl_law

    bad = len(nl_law.ELEMENTWISE)
    assert np.isnan(njit(lambda c, v: nl_law.elementwise(c, v))(bad, 0.5))


# ---------------------------------------------------------------------- issue 23: the features' own refusals
def _additive(sc: pe.Scenario) -> pe.Scenario:
    return sc.replace(followers=tuple(dataclasses.replace(f, additive_noise=0.1 * np.eye(f.dim))
                                      for f in sc.followers))


def _maneuver(sc: pe.Scenario) -> pe.Scenario:
    from petic_env.scenario import LeaderInput

    return sc.replace(leader_input=LeaderInput(amplitude=[0.5], frequency=[1.0], rows=[0]))


FEATURE_CASES = [  # (registry, variant, scenario, controller) selecting the variant
    ("petm_threshold", "mixed", SC, BENCH.replace(trigger_offset=0.1)),
    ("process_noise", "additive", _additive(SC), BENCH),
    ("leader_input", "sinusoidal", _maneuver(SC), BENCH),
]


def test_the_features_select_their_variants_and_nothing_when_off():
    assert registry.feature_variants(SC, BENCH) == {"petm_threshold": "relative", "process_noise": ("multiplicative",),
                                                    "leader_input": "none"}
    for name, variant, sc, c in FEATURE_CASES:
        chosen = registry.feature_variants(sc, c)[name]
        assert variant == chosen or variant in chosen


@pytest.mark.parametrize("engine", SIM_ENGINES)
@pytest.mark.parametrize(("registry_name", "variant", "sc", "c"), FEATURE_CASES, ids=[f[0] for f in FEATURE_CASES])
def test_a_simulation_engine_lacking_a_feature_refuses_it_by_name(registry_name, variant, sc, c, engine, monkeypatch):
    """An engine whose declaration lacks the mixed threshold, the additive noise or the leader input refuses a
    configuration that selects it (naming registry, variant and engine), before any step; it never runs the
    scenario without it."""
    decl = registry.declarations()[engine]
    monkeypatch.setitem(decl, registry_name, frozenset(decl[registry_name]) - {variant})
    with pytest.raises(registry.UnimplementedVariant, match=rf"{registry_name} variant '{variant}'.*engine '{engine}'"):
        pe.simulate(sc, c, engine=engine, paths=2, seed=0, horizon=0.05)


@pytest.mark.parametrize("engine", ENV_ENGINES)
@pytest.mark.parametrize(("registry_name", "variant", "sc", "c"), FEATURE_CASES, ids=[f[0] for f in FEATURE_CASES])
def test_an_env_engine_lacking_a_feature_refuses_it_by_name(registry_name, variant, sc, c, engine, monkeypatch):
    from petic_env.envs.core import EnvConfig, PeticCore

    decl = registry.declarations()[engine]
    monkeypatch.setitem(decl, registry_name, frozenset(decl[registry_name]) - {variant})
    sc = sc.replace(controllers={**sc.controllers, "certified": c})
    with pytest.raises(registry.UnimplementedVariant, match=rf"{registry_name} variant '{variant}'.*engine '{engine}'"):
        PeticCore(EnvConfig(scenario=sc, backend=engine.split("-")[1], horizon=0.1), num_envs=2)


@pytest.mark.parametrize(("option", "value", "registry_name", "variant"),
                         [("packet_loss", 0.1, "channel", "bernoulli"),
                          ("message_delay", 2, "channel_delay", "bounded"),
                          ("switching", {"graphs": 2}, "graph_process", "markov"),
                          ("proximity_radius", 5.0, "graph_process", "proximity")])
def test_the_compiled_env_step_refuses_the_network_options_by_name(option, value, registry_name, variant):
    """The compiled env step does not implement the lossy channel nor the time-varying graphs: it refuses them
    naming the registry, the variant and the engine (the numpy step runs them)."""
    from petic_env.envs.core import EnvConfig, PeticCore

    with _expect_variant("env-numba", registry_name, variant):
        PeticCore(EnvConfig(backend="numba", horizon=0.1, **{option: value}), num_envs=2)
    core = PeticCore(EnvConfig(backend="numpy", horizon=0.1, **{option: value}), num_envs=2)
    core.reset(np.ones(2, bool), [np.random.default_rng(b) for b in range(2)])
    core.step(np.ones((2, core.N)))


def _expect_variant(engine: str, registry_name: str, variant: str):  # noqa: ANN202
    return pytest.raises(registry.UnimplementedVariant, match=rf"{registry_name} variant '{variant}'.*engine '{engine}'")
