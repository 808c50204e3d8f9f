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
         "reward_mode": ENV_ENGINES, "shield": ENV_ENGINES}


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
                reward_mode="integrated", shield=None)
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
