"""What each engine implements, per registry, and the check that refuses anything else (issue 22).

Every registry of :data:`petic_env.laws.REGISTRIES` maps each variant name explicitly to its implementation:

=================  ==========================================================  ==============================
registry           name -> implementation                                      dispatch
=================  ==========================================================  ==============================
``nonlinearity``   ``none``/``linear``: folded into the drift matrix            :func:`.nonlinearity.kind_code`,
                   (:data:`.nonlinearity.MATRIX_KINDS`); the rest: one         :func:`.nonlinearity.elementwise`
                   :class:`~.nonlinearity.ElementwiseKind` each
``trigger``        :data:`.trigger.TRIGGER_CODES` (name -> code of             :func:`.trigger.fires`
                   :func:`~.trigger.fires`)
``impulse_form``   :data:`.impulse.IMPULSE_FORM_CODES`                          :func:`.impulse.impulse_jump`
``scheme``         :data:`.sde.SCHEME_CODES`                                    :func:`.sde.euler_maruyama`,
                                                                               :func:`.sde.milstein`
``action_mode``,   the env step's codes (``envs/kernel.py``, ``envs/core.py``)  the env step
``reward_term``,
``reward_mode``,
``shield``
``petm_threshold`` ``relative``/``mixed``: the plan's :math:`\\varepsilon`           :func:`.trigger.petm_fires`
                   (``ControllerConfig.trigger_offset``)
``process_noise``  ``multiplicative``, ``additive``: the plan's :math:`\\mathcal{G}`    :func:`.sde.exogenous`
                   (``Follower.additive_noise``)
``leader_input``   ``none``, ``sinusoidal``: the plan's :math:`u_0(t)`              :func:`.sde.sinusoid`,
                   (``Scenario.leader_input``)                                 :func:`.sde.exogenous`
=================  ==========================================================  ==============================

The last three are chosen by the scenario and the controller, not by an argument: :func:`feature_variants`
(through :data:`FEATURE_SELECTORS`) says which of their variants a configuration selects, and every engine passes
that to :func:`check_implements` with the rest.

A registry says which variants *exist*; an engine *declares* which it implements, as a literal set per
registry. The five declarations form one table, here: :data:`REFERENCE_IMPLEMENTS`, :data:`FAST_IMPLEMENTS`
and :data:`TORCH_IMPLEMENTS` for the simulation engines (``IMPLEMENTS`` of
:class:`petic_env.simulate.ClosedLoop`, :mod:`petic_env.engines.fast` and :mod:`petic_env.engines.torch_engine`
are these objects), :data:`ENV_NUMBA_IMPLEMENTS` / :data:`ENV_NUMPY_IMPLEMENTS` for the env step; each entry
says which code it describes. So a formula-level variant (its formula in its law's module, read through that
law's dispatch by every engine) is two files: the law's module and its name in the entries of this table.
When an engine is built for a configuration, before any step, it calls :func:`check_implements` with the variants that configuration
selects; a variant that is registered but not declared raises :class:`UnimplementedVariant` naming the
registry, the variant and the engine. Adding a variant to a registry therefore fails loudly on every engine
until each engine both implements it and lists it -- it never runs as another variant.

The dispatch sites have no default branch: :func:`.trigger.fires` and :func:`.impulse.impulse_jump` raise
on a code they do not know, and the compiled nonlinearity dispatch returns NaN (which the divergence rule
stops and reports) for a code that is not an elementwise kind. In compiled code these are a second line:
the check guarantees that only declared variants reach a plan, so unknown codes never reach compiled code.

Declarations are names, not derived from the registries (a derived set would grow with the registry and
hide the missing implementation). One exception: :data:`EVERY_ELEMENTWISE_KIND` in a ``nonlinearity``
declaration stands for every :class:`~.nonlinearity.ElementwiseKind` of the registry, since such an entry
carries its own formula ``g`` that every engine calls through the compiled dispatch built from the registry
(``docs/architecture.md``, "a nonlinearity kind").
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Mapping
from typing import Any

from petic_env.errors import ConfigError

__all__ = ["ENV_NUMBA_IMPLEMENTS", "ENV_NUMPY_IMPLEMENTS", "EVERY_ELEMENTWISE_KIND", "FAST_IMPLEMENTS",
           "FEATURE_SELECTORS", "REFERENCE_IMPLEMENTS", "TORCH_IMPLEMENTS", "UnimplementedVariant", "check_env_engine",
           "check_implements", "declarations", "feature_variants", "implemented", "scenario_kinds"]

#: In a ``nonlinearity`` declaration: every :class:`~petic_env.laws.nonlinearity.ElementwiseKind` registered.
EVERY_ELEMENTWISE_KIND = "<every ElementwiseKind>"

#: The configuration field that selects each registry's variant (for the error's field).
FIELDS = {"nonlinearity": "nonlinearity.kind", "trigger": "trigger", "impulse_form": "controller.impulse_form",
          "scheme": "scheme", "action_mode": "action_mode", "reward_term": "reward_term", "reward_mode": "reward",
          "shield": "shield", "petm_threshold": "controller.trigger_offset", "process_noise": "followers.additive_noise",
          "leader_input": "leader_input", "channel": "packet_loss", "channel_delay": "message_delay",
          "graph_process": "switching"}


class UnimplementedVariant(ConfigError, NotImplementedError):
    """A registered variant that an engine does not implement (a :class:`ConfigError` and a
    :class:`NotImplementedError`), raised when the engine is built, before any step.

    Attributes
    ----------
    registry, variant, engine
        The registry (a key of :data:`petic_env.laws.REGISTRIES`), the variant's name and the engine's name.
    """

    def __init__(self, registry: str, variant: str, engine: str, implemented: Collection[str]) -> None:
        self.registry, self.variant, self.engine = registry, variant, engine
        super().__init__(FIELDS.get(registry, registry),
                         f"{registry} variant {variant!r} is registered but engine {engine!r} does not implement it "
                         f"(it implements {sorted(implemented)}); implement it there and add it to the engine's "
                         f"declaration (docs/architecture.md, 'How to add ...')")


def implemented(implements: Mapping[str, Collection[str]], registry: str) -> frozenset[str]:
    """The variants of ``registry`` that a declaration ``implements`` covers (:data:`EVERY_ELEMENTWISE_KIND`
    expanded to the elementwise kinds registered now)."""
    names = set(implements.get(registry, ()))
    if EVERY_ELEMENTWISE_KIND in names:
        from petic_env.laws import nonlinearity as nl_law

        names.discard(EVERY_ELEMENTWISE_KIND)
        names.update(k.name for k in nl_law.ELEMENTWISE)
    return frozenset(names)


def check_implements(engine: str, implements: Mapping[str, Collection[str]],
                     **variants: str | Iterable[str] | None) -> None:
    """Refuse a configuration that selects a variant ``engine`` does not implement.

    Parameters
    ----------
    engine
        The engine's name, for the message (``fast``, ``torch``, ``reference``, ``env-numba``, ``env-numpy``).
    implements
        The engine's declaration: registry name -> the variant names it implements.
    **variants
        Registry name (a key of :data:`petic_env.laws.REGISTRIES`) -> the variant (or variants) the
        configuration selects; ``None`` selects nothing (``shield=None``).

    Raises
    ------
    ConfigError
        For a name that is not a registry, or a variant that is not registered in it.
    UnimplementedVariant
        For a registered variant that ``implements`` does not list.
    """
    from petic_env import laws

    for registry, chosen in variants.items():
        if registry not in laws.REGISTRIES:
            raise ConfigError("registry", f"expected one of {tuple(laws.REGISTRIES)}, got {registry!r}")
        if chosen is None:
            continue
        names = (chosen,) if isinstance(chosen, str) else tuple(chosen)
        have = implemented(implements, registry)
        for name in names:
            if name not in laws.REGISTRIES[registry]:
                raise ConfigError(FIELDS[registry], f"expected one of {tuple(laws.REGISTRIES[registry])}, got {name!r}")
            if name not in have:
                raise UnimplementedVariant(registry, name, engine, have)


def _petm_threshold(scenario: Any, controller: Any) -> str:
    """``mixed`` for :math:`\\varepsilon > 0` (``controller.trigger_offset``), else ``relative``."""
    return "mixed" if getattr(controller, "trigger_offset", 0.0) > 0 else "relative"


def _process_noise(scenario: Any, controller: Any) -> tuple[str, ...]:
    """``multiplicative`` always, and ``additive`` when some follower has :math:`G_i \\ne 0`."""
    add = any(f.has_additive_noise for f in scenario.followers)
    return ("multiplicative", "additive") if add else ("multiplicative",)


def _leader_input(scenario: Any, controller: Any) -> str:
    """``sinusoidal`` for a leader input with some amplitude not 0, else ``none``."""
    li = scenario.leader_input
    return "sinusoidal" if li is not None and li.active else "none"


#: registry -> the function ``(scenario, controller) -> variant(s)`` that says which variant a configuration
#: selects, for the registries chosen by the scenario and the controller (:func:`feature_variants`)
FEATURE_SELECTORS: dict[str, Any] = {"petm_threshold": _petm_threshold, "process_noise": _process_noise,
                                     "leader_input": _leader_input}


def feature_variants(scenario: Any, controller: Any) -> dict[str, str | tuple[str, ...]]:
    """The variants of ``petm_threshold``, ``process_noise`` and ``leader_input`` that ``scenario`` and
    ``controller`` select, as keyword arguments of :func:`check_implements`."""
    return {name: select(scenario, controller) for name, select in FEATURE_SELECTORS.items()}


def scenario_kinds(scenario: Any) -> tuple[str, ...]:
    """The nonlinearity kinds a scenario uses (leader and followers, in order, without repeats)."""
    kinds = [scenario.leader.nonlinearity.kind] + [f.nonlinearity.kind for f in scenario.followers]
    return tuple(dict.fromkeys(kinds))


# ---------------------------------------------------------------------- the simulation engines' declarations
# (three literal entries on purpose, equal today: an engine claims a variant only by its own line; one file to edit)

#: The reference engine (:class:`petic_env.simulate.ClosedLoop` and ``simulate.py: _run_reference``; its
#: ``ClosedLoop.IMPLEMENTS``): the kinds of :class:`~petic_env.nonlinearity.StackedNonlinearity`, both forms of
#: ``ClosedLoop.apply_impulse``, both steps of :mod:`petic_env.dynamics`, and the rules of
#: ``simulate(engine="reference")``; the mixed threshold (``_run_reference`` and the env's ``PeticCore.decide``),
#: the additive noise and the leader input (:meth:`StackedModel.exogenous
#: <petic_env.dynamics.StackedModel.exogenous>`, phases in ``ClosedLoop.reset``).
REFERENCE_IMPLEMENTS: dict[str, frozenset[str]] = {
    "nonlinearity": frozenset({"none", "linear", EVERY_ELEMENTWISE_KIND}),
    "trigger": frozenset({"petm", "periodic", "none"}),
    "impulse_form": frozenset({"additive", "reset"}),
    "scheme": frozenset({"euler", "milstein"}),
    "petm_threshold": frozenset({"relative", "mixed"}),
    "process_noise": frozenset({"multiplicative", "additive"}),
    "leader_input": frozenset({"none", "sinusoidal"}),
}
#: The fast engine (:mod:`petic_env.engines.fast`, checked by its ``make_sim_plan`` before any step): the rules
#: of its ``rule`` (those of ``laws.trigger.RULES_READING_W`` compute W, 3 skips the instant, 2 fires always),
#: both forms of ``form``, both schemes of ``milstein``, every kind of the compiled dispatch.
FAST_IMPLEMENTS: dict[str, frozenset[str]] = {
    "nonlinearity": frozenset({"none", "linear", EVERY_ELEMENTWISE_KIND}),
    "trigger": frozenset({"petm", "periodic", "none"}),
    "impulse_form": frozenset({"additive", "reset"}),
    "scheme": frozenset({"euler", "milstein"}),
    "petm_threshold": frozenset({"relative", "mixed"}),
    "process_noise": frozenset({"multiplicative", "additive"}),
    "leader_input": frozenset({"none", "sinusoidal"}),
}
#: The torch engine (:mod:`petic_env.engines.torch_engine`, checked by ``run_torch`` before any step and before
#: torch is imported): the rules it computes W and fires for, both impulse forms, both schemes, every kind of
#: :func:`petic_env.laws.nonlinearity.term`.
TORCH_IMPLEMENTS: dict[str, frozenset[str]] = {
    "nonlinearity": frozenset({"none", "linear", EVERY_ELEMENTWISE_KIND}),
    "trigger": frozenset({"petm", "periodic", "none"}),
    "impulse_form": frozenset({"additive", "reset"}),
    "scheme": frozenset({"euler", "milstein"}),
    "petm_threshold": frozenset({"relative", "mixed"}),
    "process_noise": frozenset({"multiplicative", "additive"}),
    "leader_input": frozenset({"none", "sinusoidal"}),
}


# ---------------------------------------------------------------------- the env step's declarations
# (the env step's code is envs/kernel.py and envs/core.py; its declarations live here, see check_env_engine)

#: The compiled env step (``envs/kernel.py: EnvKernel``): ``rule`` codes action/petm/shielded, ``form`` of the
#: two forms, ``milstein`` of the two schemes, ``mode`` 0-3, the weights of ``reward()``, ``reward_mode``
#: 0 (integrated) and 1 (log), the terminal term (``wT``), the PETM shield (rule ``shielded``) and the gain
#: box (``gain_shield``).
ENV_NUMBA_IMPLEMENTS: dict[str, frozenset[str]] = {
    "nonlinearity": frozenset({"none", "linear", EVERY_ELEMENTWISE_KIND}),
    "trigger": frozenset({"action", "petm", "shielded"}),
    "impulse_form": frozenset({"additive", "reset"}),
    "scheme": frozenset({"euler", "milstein"}),
    "action_mode": frozenset({"trigger", "threshold", "gain", "impulse"}),
    "reward_term": frozenset({"tracking", "communication", "effort", "terminal"}),
    "reward_mode": frozenset({"integrated", "log"}),
    "shield": frozenset({"petm", "certified-gains", "petm+certified-gains"}),
    "petm_threshold": frozenset({"relative", "mixed"}),
    "process_noise": frozenset({"multiplicative", "additive"}),
    "leader_input": frozenset({"none", "sinusoidal"}),
    "channel": frozenset({"lossless"}),
    "channel_delay": frozenset({"none"}),
    "graph_process": frozenset({"fixed"}),
}
#: The numpy env step (``envs/core.py: PeticCore.step`` over :class:`petic_env.simulate.ClosedLoop`), which
#: also runs the lossy channel and the switching and proximity graphs (:mod:`petic_env.envs.network`).
ENV_NUMPY_IMPLEMENTS: dict[str, frozenset[str]] = {
    **ENV_NUMBA_IMPLEMENTS,
    "channel": frozenset({"lossless", "bernoulli"}),
    "channel_delay": frozenset({"none", "bounded"}),
    "graph_process": frozenset({"fixed", "markov", "proximity"}),
}


def check_env_engine(engine: str, *, scenario: Any, controller: Any, trigger: str, scheme: str, action_mode: str,
                     reward_mode: str, shield: str | None, channel: str = "lossless",
                     channel_delay: str = "none", graph_process: str = "fixed") -> None:
    """The env step's hook: refuse a configuration with a variant the env engine ``engine`` does not implement.

    Called once where an env engine is built, before any step: ``PeticCore.__init__`` calls it with
    ``EnvConfig.env_engine`` (``env-numba`` for the compiled step, ``env-numpy`` for the numpy path), ``trigger``
    the rule's name (:func:`petic_env.envs.config.firing_rule`) and the other arguments from the
    :class:`~petic_env.envs.config.EnvConfig` (``scheme``, ``action_mode``, ``reward``, ``shield``) and the
    core's scenario and controller. Every registered reward term enters ``reward()``, so
    all of them must be implemented.

    Raises
    ------
    UnimplementedVariant
        For a registered variant that :data:`ENV_NUMBA_IMPLEMENTS` / :data:`ENV_NUMPY_IMPLEMENTS` does not list.
    """
    from petic_env import laws

    decl = declarations()
    if engine not in ("env-numba", "env-numpy"):
        raise ConfigError("engine", f"expected 'env-numba' or 'env-numpy', got {engine!r}")
    check_implements(engine, decl[engine], nonlinearity=scenario_kinds(scenario), trigger=trigger,
                     impulse_form=controller.impulse_form, scheme=scheme, action_mode=action_mode,
                     reward_term=tuple(laws.REGISTRIES["reward_term"]), reward_mode=reward_mode, shield=shield,
                     channel=channel, channel_delay=channel_delay, graph_process=graph_process,
                     **feature_variants(scenario, controller))


def declarations() -> dict[str, Mapping[str, Collection[str]]]:
    """Every engine's declaration, by engine name (what ``tests/test_registries.py`` enumerates)."""
    return {"reference": REFERENCE_IMPLEMENTS, "fast": FAST_IMPLEMENTS, "torch": TORCH_IMPLEMENTS,
            "env-numba": ENV_NUMBA_IMPLEMENTS, "env-numpy": ENV_NUMPY_IMPLEMENTS}
