"""The environments' configuration: :class:`EnvConfig` (validated, frozen) and the safe-mode resolution.

Every argument of the PETIC environments (:func:`petic_env.parallel_env`, the Gymnasium views, the vector
envs) is a field of :class:`EnvConfig`, checked in ``__post_init__`` with an error naming the field; the safe
modes (``shield``, ``psi_bounds="certified"``) are resolved here against the preset's certificate
(:mod:`petic_env.shield`). :mod:`petic_env.envs.core` builds the batched env core from a config, and
:func:`firing_rule` / :func:`shield_parts` say which firing rule and safe-mode parts a config selects (one
table each, so a registered action mode or shield without an entry is refused by name).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import numpy as np

from petic_env import laws
from petic_env.dynamics import MODEL_LEVELS
from petic_env.engines.rows import HAVE_NUMBA
from petic_env.errors import ConfigError, check_float
from petic_env.laws import reward as reward_law
from petic_env.laws import sde as sde_law
from petic_env.laws import trigger as trigger_law
from petic_env.laws.reward import REWARD_MODES
from petic_env.scenario import ControllerConfig, Scenario
from petic_env.scenarios import load_scenario

__all__ = ["ACTION_MODES", "BACKENDS", "COORDINATIONS", "INFO_LEVELS", "OBS_CLIP", "OBS_TINY", "SHIELDS",
           "SHIELD_PARTS", "EnvConfig", "check_reset_options", "default_preset", "firing_rule", "shield_parts"]

ACTION_MODES = laws.ACTION_MODES
SHIELDS = laws.SHIELDS
#: which shields an action mode takes
_MODE_SHIELDS = {"trigger": ("petm",), "threshold": (), "gain": ("certified-gains",),
                 "impulse": ("petm", "certified-gains", "petm+certified-gains")}
BACKENDS = ("numba", "numpy")
COORDINATIONS = ("independent", "synchronous")
INFO_LEVELS = ("full", "lean", "none")
OBS_CLIP = reward_law.OBS_CLIP  # keeps float32 observations finite when a path runs away
OBS_TINY = reward_law.OBS_TINY  # smaller observation magnitudes become a signed zero


#: the keys of ``switching`` and their defaults
_SWITCHING = {"graphs": 2, "stay": 0.8, "drop": 0.5, "seed": 0}

_CHOICES = {"model": MODEL_LEVELS, "scheme": sde_law.SCHEMES, "backend": BACKENDS, "infos": INFO_LEVELS,
            "reward": REWARD_MODES}


def _check_choice(value: object, field_name: str, choices: Sequence[str], prefix: str = "") -> str:
    """``value`` if it is one of the strings ``choices``, else a :class:`ConfigError` listing them."""
    if not isinstance(value, str) or value not in choices:
        raise ConfigError(field_name, f"expected {prefix}one of {tuple(choices)}, got {value!r}")
    return value


def _check_bool(value: object, field_name: str) -> bool:
    """``value`` as a ``bool``: only ``True``/``False`` (numpy booleans too); ``"no"``, 0 and 1 are refused."""
    if not isinstance(value, bool | np.bool_):
        raise ConfigError(field_name, f"expected True or False, got {value!r}")
    return bool(value)


def _real(value: object, field_name: str, what: str) -> float:
    """``value`` as a ``float``: a Python or numpy integer or float (not a bool, a string or an array)."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigError(field_name, f"expected {what}, got {value!r}")
    try:
        return float(value)
    except OverflowError:
        raise ConfigError(field_name, f"expected {what}, got {value!r}") from None


def _pair(value: object, field_name: str, what: str) -> tuple[float, float]:
    """``(low, high)``: a tuple or list of two real numbers (:func:`_real`), as floats."""
    if not (isinstance(value, tuple | list) and len(value) == 2):
        raise ConfigError(field_name, f"expected {what}, got {value!r}")
    lo, hi = (_real(v, field_name, f"{what} of real numbers") for v in value)
    return lo, hi


def check_reset_options(options: object, valid: Sequence[str], unknown: str = "error",
                        ignored: Sequence[str] = ()) -> dict:
    """The ``options`` of a ``reset``: ``None`` (an empty dict) or a dict whose keys are in ``valid`` (which the
    caller reads) or ``ignored`` (accepted and not read, e.g. the ``reset_mask`` Gymnasium's vector envs pass
    on to every sub-env). Anything else raises :class:`ConfigError` naming ``options``; a key outside both
    raises one naming ``options.KEY`` and the valid keys, or with ``unknown="warn"`` is reported by a
    :class:`UserWarning` and ignored."""
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise ConfigError("options", f"expected None or a dict, got {type(options).__name__} {options!r:.80}")
    for key in options:
        if key in valid or key in ignored:
            continue
        takes = f"the valid keys are {sorted(set(valid) | set(ignored))}" if valid or ignored else \
            "this env takes no reset options"
        msg = f"unknown reset option {key!r}; {takes}"
        if unknown == "warn":
            import warnings

            warnings.warn(f"options.{key}: {msg}; ignored", UserWarning, stacklevel=3)
            continue
        raise ConfigError(f"options.{key}", msg)
    return options


#: what each safe mode (laws.SHIELDS) is made of: (the shield's PETM fires, a certified gain box)
SHIELD_PARTS = {"petm": (True, False), "certified-gains": (False, True), "petm+certified-gains": (True, True)}


def shield_parts(shield: str | None, engine: str = "env-numpy") -> tuple[bool, bool]:
    """``(petm, gain_box)`` of the safe mode ``shield`` (:data:`SHIELD_PARTS`; ``(False, False)`` for none).

    Raises
    ------
    petic_env.laws.registry.UnimplementedVariant
        For a registered shield that the env step does not implement.
    """
    if shield is None:
        return False, False
    if shield not in SHIELD_PARTS:
        from petic_env.laws.registry import UnimplementedVariant

        raise UnimplementedVariant("shield", shield, engine, SHIELD_PARTS)
    return SHIELD_PARTS[shield]


#: the firing rule (laws.trigger) of each action mode without a shield, and with the shield's PETM
_MODE_RULES = {"trigger": "action", "threshold": "petm", "gain": "petm", "impulse": "action"}


def firing_rule(config: EnvConfig, engine: str = "env-numpy") -> str:
    """The firing rule (:data:`petic_env.laws.trigger.TRIGGER_RULES`) the env step runs for ``config``:
    ``shielded`` under the shield's PETM, else its action mode's (``action`` for the trigger and impulse modes,
    ``petm`` where the action sets a threshold or gains).

    Raises
    ------
    petic_env.laws.registry.UnimplementedVariant
        For an action mode with no rule here (a registered mode the env ``engine`` does not implement).
    """
    if shield_parts(config.shield)[0]:
        return "shielded"
    if config.action_mode not in _MODE_RULES:
        from petic_env.laws.registry import UnimplementedVariant

        raise UnimplementedVariant("action_mode", config.action_mode, engine, _MODE_RULES)
    return _MODE_RULES[config.action_mode]


def default_preset(scenario: Scenario) -> str:
    """The analytic reference preset (:func:`petic_env.theory.default_preset`); an error without presets."""
    from petic_env.theory import default_preset as preset_of

    name = preset_of(scenario)
    if name is None:
        raise ConfigError("controller", "the scenario has no controller presets")
    return name


@dataclass(frozen=True, eq=False)
class EnvConfig:
    """Arguments of the PETIC environments (validated).

    Parameters
    ----------
    scenario
        Built-in name (``uav_ugv``), file path, or :class:`Scenario`.
    controller
        Reference :class:`ControllerConfig` or preset name (default
        :func:`default_preset`): supplies :math:`\\Delta`, :math:`k_i`,
        :math:`\\alpha, \\tau`, :math:`P`, :math:`\\gamma`, :math:`\\psi_1, \\psi_2`,
        delay and impulse form; actions replace what the mode controls.
    action_mode
        ``trigger`` (fire or not), ``threshold`` (:math:`\\psi_2` per agent), ``gain`` (:math:`k_i`), or
        ``impulse`` (what and when together: per agent ``[fire, k_i]``, fire when ``fire >= 0.5``, with its
        own gain in ``gain_bounds``; the PETIC itself is its reference policy).
    coordination
        ``independent``: each agent updates alone. ``synchronous``: if any agent
        fires, all do (the paper's PETM). ``None`` (default): ``synchronous`` when a safe mode is on
        (``shield`` or ``psi_bounds="certified"``, which certify full jumps only), else ``independent``;
        :attr:`coordination` holds the resolved value. An explicit ``independent`` with a safe mode is an error.
    horizon
        Episode length :math:`T` in seconds (default: the scenario's); the
        episode is truncated after the last sampling instant before the end of
        the :math:`\\lceil T/dt \\rceil`-step grid.
    tracking_weight, communication_weight, effort_weight
        :math:`w_y, w_c, w_u` of the reward (see :class:`PeticCore`): real numbers in
        :math:`[0, 10^6]` (:data:`~petic_env.laws.reward.WEIGHT_MAX`: one unit of a term, e.g. one message,
        then costs at most the reward bound :data:`~petic_env.laws.reward.REWARD_BOUND`); strings, NaN,
        inf and larger weights are refused.
    team_reward
        Every agent gets the sum of all agents' rewards (``True``/``False``; every boolean argument takes
        only Python or numpy booleans, and every numeric argument refuses strings).
    psi_bounds, gain_bounds
        Action bounds of the ``threshold`` and ``gain`` modes (and of ``impulse``'s gains).
        ``psi_bounds="certified"``: :math:`[1, \\bar\\psi_{\\max}]`, the largest thresholds the preset's
        certificate keeps at the safe modes' rate (a safe mode: synchronous coordination).
    model, scheme
        See :func:`~petic_env.simulate.simulate`.
    divergence_bound
        A path beyond this is stopped; the episode is truncated with ``diverged`` in infos, and on that
        step every agent's reward is :data:`~petic_env.laws.reward.DIVERGENCE_PENALTY` (:math:`-10^6`).
        Every reward is within :math:`\\pm 10^6` per agent (:func:`~petic_env.laws.reward.client_reward`).
    noise_block
        Sub-steps of Wiener increments drawn per generator call.
    backend
        ``numba`` (default when numba imports): one compiled call per step
        (:class:`~petic_env.envs.kernel.EnvKernel`); ``numpy``: the reference
        path of array operations. Both draw the same increments and agree to
        floating-point tolerance.
    max_cycles
        At most this many env steps (sampling periods) per episode, PettingZoo's
        MPE-style argument (``pettingzoo.test.max_cycles_test`` passes): the
        horizon becomes :math:`\\min(T, \\text{max\\_cycles}\\,\\Delta)`, so the
        episode is still truncated by the env itself, ``t/T`` of the global
        state reaches 1 at its end, and the last step integrates no sub-step
        when ``max_cycles`` binds (as when :math:`T` is a multiple of
        :math:`\\Delta`). ``None`` (default): the horizon alone.
    infos
        ``full`` (default): every info entry of the env's docstring. ``lean``:
        only ``diverged``, for learners behind wrappers that convert every info
        entry on every step (``docs/integrations.md`` measures the difference);
        ``none``: empty info dicts (a diverged path is then seen only as a
        truncation). The keys are the same at reset and at every step in each.
    reward
        The tracking cost of the reward: ``integrated`` (default: :math:`\\sum y_i^TP_{ii}y_i\\,dt` over the
        step) or ``log`` (the increase of :math:`\\ln y_i^TP_{ii}y_i` over the step: an episode's sum is the
        decades of decay, so it asks for convergence; :mod:`petic_env.laws.reward`).
    terminal_weight
        :math:`w_T \\in [0, 10^6]`: the last step's reward also charges :math:`w_T(\\ln q_i(T) - \\ln q_i(\\Delta))`.
    shield
        A safe learning mode (:mod:`petic_env.shield`, ``docs/environments.md``; coordination is then
        synchronous, since only full jumps are certified): ``petm`` (``trigger`` and
        ``impulse`` modes) -- the PETM with threshold ``shield_threshold`` and rate ``shield_decay_rate``
        fires whenever its condition holds, the policy can only add impulses, and Theorem 1 (2 with the
        delay) keeps holding whatever it does; ``certified-gains`` (``gain`` and ``impulse`` modes) -- a
        proposed gain vector outside the certified box (:func:`petic_env.shield.gain_box`) is replaced by
        the preset's certified gains for that impulse; ``petm+certified-gains`` (``impulse``): both.
        ``infos`` report ``shield_fired`` and ``gains_replaced``.
    shield_threshold, shield_decay_rate
        :math:`\\bar\\psi` and :math:`\\gamma_s` of the safe modes' PETM (the PETM of ``threshold``/``gain``
        modes too, when a safe mode is on). Default: the preset's certificate margin shared equally
        between :math:`\\ln\\bar\\psi`, the rate term (and, with ``certified-gains``, the gain box)
        (:meth:`petic_env.shield.Certificate.split`); a given pair must keep the certificate.
    action_clipping
        ``True`` (default): clip Box actions (``threshold``, ``gain``, ``impulse``) into their bounds
        (``psi_bounds``/``gain_bounds``, ``[0, 1]`` for ``impulse``'s fire entries) before the step, as
        Gymnasium's own continuous envs do (for clients that do not clip, e.g. skrl's Gaussian policies).
        ``False``: an out-of-range action is refused. NaN and inf are refused either way, with an error
        naming the agent (or env) and the value. No effect on ``trigger`` actions, which must be 0 or 1.
    packet_loss
        :math:`p \\in [0, 1)`: every message of an impulse (neighbour :math:`j \\to i` and leader
        :math:`\\to i`) is lost with probability :math:`p`, independently per link
        (:mod:`petic_env.laws.channel`); a lost message's term is not applied by its receiver, and it is
        counted as sent. ``0`` (default): the paper's lossless channel.
    switching
        ``None`` (default, the scenario's fixed graph) or a dict ``{"graphs": K, "stay": s, "drop": d,
        "seed": k}``: the scenario's graph split into ``K >= 2`` subgraphs (each edge kept in a subgraph with
        probability ``1 - d``, so a subgraph may lack a spanning tree; their union is the graph,
        :func:`petic_env.laws.graph.random_switching` seeded by ``seed``), switched once per sampling period
        by the Markov chain that stays with probability ``s`` and else moves to another graph uniformly
        (:func:`~petic_env.laws.graph.sticky_transition`), started from its stationary law.
        Defaults: ``stay=0.8``, ``drop=0.5``, ``seed=0``.
    proximity_radius
        ``None`` (default) or :math:`r > 0`: follower ``i`` hears ``j`` only while their positions are within
        :math:`r` (:func:`petic_env.laws.graph.proximity_adjacency`, the scenario's weights
        :math:`\bar a_{ij}` on those pairs; the leader links stay fixed). A follower's position is the
        first three entries of :math:`\\Phi_i x_i` (its physical position in the virtual frame, zeros on the
        axes it lacks).

    message_delay
        :math:`\\bar d \\in \\{0, \\dots, 64\\}` sampling periods: each neighbour's state in an impulse is the one
        it had :math:`d_{ij}` sampling instants before, :math:`d_{ij}` uniform on :math:`\\{0, \\dots, \\bar d\\}`
        and independent per message (:func:`petic_env.laws.channel.delayed_bracket`; the leader's term and the
        agent's own state are not delayed; before the episode's first instant the oldest state is used).
        ``0`` (default): no delay. Not with an actuation delay (the preset's ``actuation_delay`` must be 0).

    The four channel and graph options are not covered by Theorems 1-2 (a fixed graph, a lossless
    channel): the safe modes refuse them, and the compiled env step does not implement them (the numpy
    step does: ``backend="numpy"``; the numba one raises
    :class:`~petic_env.laws.registry.UnimplementedVariant`).
    """

    scenario: Scenario | str = "uav_ugv"
    controller: ControllerConfig | str | None = None
    action_mode: str = "trigger"
    coordination: str | None = None
    horizon: float | None = None
    tracking_weight: float = 1.0
    communication_weight: float = 0.01
    effort_weight: float = 0.0
    team_reward: bool = False
    psi_bounds: tuple[float, float] | str = (1.0, 2.0)
    gain_bounds: tuple[float, float] = (-5.0, 5.0)
    model: str = "analysis"
    scheme: str = "euler"
    divergence_bound: float = 1e12
    noise_block: int = 1024
    backend: str = "numba"
    max_cycles: int | None = None
    infos: str = "full"
    action_clipping: bool = True
    reward: str = "integrated"
    terminal_weight: float = 0.0
    shield: str | None = None
    shield_threshold: float | None = None
    shield_decay_rate: float | None = None
    packet_loss: float = 0.0
    switching: dict | None = None
    proximity_radius: float | None = None
    message_delay: int = 0
    resolved: ControllerConfig = field(init=False, repr=False)
    safe: dict | None = field(init=False, repr=False, default=None)

    @classmethod
    def from_kwargs(cls, config: dict, extra: Sequence[str] = ()) -> EnvConfig:
        """``EnvConfig(**config)``, with an unknown argument reported as
        :class:`~petic_env.errors.UnknownArgumentError` (a ``ConfigError`` and a ``TypeError``, worded as
        Python's "unexpected keyword argument") naming the valid arguments; ``extra`` are the caller's own.

        ``task=NAME`` (:data:`petic_env.tasks.TASKS`) stands for that task's scenario and arguments, the
        other arguments replacing the task's (:func:`petic_env.tasks.task_config`)."""
        from petic_env.errors import UnknownArgumentError

        if "task" in config:
            from petic_env.tasks import task_config

            config = task_config(config["task"], {k: v for k, v in config.items() if k != "task"})
        valid = [f.name for f in fields(cls) if f.init]
        unknown = [k for k in config if k not in valid]
        if unknown:
            import difflib

            name = unknown[0]
            close = difflib.get_close_matches(name, valid + list(extra), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise UnknownArgumentError(name, f"unexpected keyword argument {name!r}{hint}; valid arguments: "
                                             f"{', '.join(list(extra) + ['task'] + valid)}")
        return cls(**config)

    def __post_init__(self) -> None:
        scenario = self.scenario
        if isinstance(scenario, bool | np.bool_) or not isinstance(scenario, Scenario | str | os.PathLike):
            raise ConfigError("scenario", f"expected a built-in scenario name, a file path or a Scenario, "
                                          f"got {scenario!r}")
        if not isinstance(scenario, Scenario):
            scenario = load_scenario(scenario)
        object.__setattr__(self, "scenario", scenario)
        ctrl = self.controller
        if ctrl is None:
            ctrl = default_preset(scenario)
        if isinstance(ctrl, str):
            ctrl = scenario.controller(ctrl)
        if not isinstance(ctrl, ControllerConfig):
            raise ConfigError("controller", f"expected a preset name or a ControllerConfig, got {ctrl!r}")
        scenario.validate_controller(ctrl)
        object.__setattr__(self, "resolved", ctrl)
        _check_choice(self.action_mode, "action_mode", ACTION_MODES)
        if self.coordination is not None:
            _check_choice(self.coordination, "coordination", COORDINATIONS, "None or ")
        for name in ("model", "scheme", "backend", "infos", "reward"):
            _check_choice(getattr(self, name), name, _CHOICES[name])
        for name in ("team_reward", "action_clipping"):
            object.__setattr__(self, name, _check_bool(getattr(self, name), name))
        if self.horizon is not None:
            h = _real(self.horizon, "horizon", "a positive horizon in seconds or None")
            if not (math.isfinite(h) and h > 0):
                raise ConfigError("horizon", f"expected a positive horizon in seconds, got {self.horizon}")
            object.__setattr__(self, "horizon", h)
        if self.horizon is not None and self.horizon / scenario.dt > 2.0 ** 53:  # step counts stay exact int64
            raise ConfigError("horizon", f"expected at most 2**53 steps of dt = {scenario.dt:g} s "
                              f"({2.0 ** 53 * scenario.dt:.3g} s), got {self.horizon!r}")
        what = f"a weight in [0, {reward_law.WEIGHT_MAX:g}] (a real number; see WEIGHT_MAX in petic_env.laws.reward)"
        for name in ("tracking_weight", "communication_weight", "effort_weight", "terminal_weight"):
            value = _real(getattr(self, name), name, what)
            object.__setattr__(self, name, check_float(value, name, 0.0, reward_law.WEIGHT_MAX, what=what))
        div = _real(self.divergence_bound, "divergence_bound", "a positive bound")
        if not div > 0:
            raise ConfigError("divergence_bound", f"expected a positive bound, got {self.divergence_bound!r}")
        object.__setattr__(self, "divergence_bound", div)
        for name in ("shield_threshold", "shield_decay_rate"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _real(getattr(self, name), name, "a real number or None"))
        if self.shield is not None:
            _check_choice(self.shield, "shield", SHIELDS, "None or ")
        if self.coordination is None:  # the safe modes certify full jumps only
            safe = self.shield is not None or (isinstance(self.psi_bounds, str) and self.psi_bounds == "certified")
            object.__setattr__(self, "coordination", "synchronous" if safe else "independent")
        m = self.max_cycles  # before the safe modes, which read the episode length
        if m is not None and (isinstance(m, bool | np.bool_) or not isinstance(m, int | np.integer) or m < 1):
            raise ConfigError("max_cycles", f"expected a positive integer (env steps per episode) or None, got {m!r}")
        if m is not None:
            object.__setattr__(self, "max_cycles", int(m))
        if not (isinstance(self.psi_bounds, str) and self.psi_bounds == "certified"):
            object.__setattr__(self, "psi_bounds", _pair(self.psi_bounds, "psi_bounds", "(low, high) or 'certified'"))
        object.__setattr__(self, "gain_bounds", _pair(self.gain_bounds, "gain_bounds", "(low, high)"))
        self._check_channel_and_graph()
        self._resolve_safe_modes()
        big = float(np.finfo(np.float32).max)  # the action spaces are float32 Boxes: their bounds must be finite there
        lo, hi = self.psi_bounds
        if not (1.0 <= lo < hi <= big):
            raise ConfigError("psi_bounds", f"expected 1 <= low < high <= {big:.4g} (psi >= 1; float32 action "
                                            f"bounds), got {self.psi_bounds}")
        lo, hi = self.gain_bounds
        if not (-big <= lo < hi <= big):
            raise ConfigError("gain_bounds", f"expected finite low < high within +-{big:.4g} (float32 action "
                                             f"bounds), got {self.gain_bounds}")
        nb = self.noise_block
        if isinstance(nb, bool | np.bool_) or not isinstance(nb, int | np.integer) or nb < 1:
            raise ConfigError("noise_block", f"expected a positive integer, got {self.noise_block!r}")
        object.__setattr__(self, "noise_block", int(nb))
        if self.backend == "numba" and not HAVE_NUMBA:
            object.__setattr__(self, "backend", "numpy")

    def _check_channel_and_graph(self) -> None:
        """Validate ``packet_loss``, ``switching`` and ``proximity_radius`` (one graph process at most)."""
        from petic_env.laws import channel as channel_law
        from petic_env.laws import graph as graph_law

        object.__setattr__(self, "packet_loss",
                           channel_law.check_packet_loss(_real(self.packet_loss, "packet_loss",
                                                               "a loss probability in [0, 1)")))
        if self.proximity_radius is not None:
            r = _real(self.proximity_radius, "proximity_radius", "a radius > 0 or None")
            object.__setattr__(self, "proximity_radius", graph_law.check_radius(r, "proximity_radius"))
        sw = self.switching
        if sw is not None:
            if not isinstance(sw, dict):
                raise ConfigError("switching", f"expected None or a dict with keys {sorted(_SWITCHING)}, got {sw!r}")
            for key in sw:
                if key not in _SWITCHING:
                    raise ConfigError(f"switching.{key}", f"unknown key {key!r}; expected {sorted(_SWITCHING)}")
            full = {**_SWITCHING, **sw}
            K = full["graphs"]
            if isinstance(K, bool | np.bool_) or not isinstance(K, int | np.integer) or K < 2:
                raise ConfigError("switching.graphs", f"expected an integer K >= 2, got {K!r}")
            stay = _real(full["stay"], "switching.stay", "a probability in [0, 1]")
            drop = _real(full["drop"], "switching.drop", "a probability in (0, 1]")
            check_float(stay, "switching.stay", 0.0, 1.0)
            check_float(drop, "switching.drop", 0.0, 1.0, min_open=True)
            seed = full["seed"]
            if isinstance(seed, bool | np.bool_) or not isinstance(seed, int | np.integer) or seed < 0:
                raise ConfigError("switching.seed", f"expected a non-negative integer, got {seed!r}")
            object.__setattr__(self, "switching", {"graphs": int(K), "stay": stay, "drop": drop, "seed": int(seed)})
            if self.proximity_radius is not None:
                raise ConfigError("switching", "one graph process at a time: switching or proximity_radius")
        object.__setattr__(self, "message_delay", channel_law.check_message_delay(self.message_delay))
        if self.message_delay and self.resolved.actuation_delay > 0:
            raise ConfigError("message_delay", f"a delayed channel with an actuation delay (preset "
                                               f"{self.resolved.name!r}: tau_s = {self.resolved.actuation_delay:g}) "
                                               "is not implemented; use a preset without actuation delay")
        if self.shield is not None or isinstance(self.psi_bounds, str):
            used = [n for n in ("packet_loss", "switching", "proximity_radius", "message_delay")
                    if getattr(self, n) not in (None, 0.0, 0)]
            if used:
                raise ConfigError(used[0], "the safe modes keep Theorems 1-2, which assume a fixed graph and a "
                                           "lossless channel; this option leaves them")

    @property
    def channel(self) -> str:
        """The channel variant (:data:`petic_env.laws.channel.CHANNELS`): ``bernoulli`` with loss, else
        ``lossless``."""
        return "bernoulli" if self.packet_loss > 0 else "lossless"

    @property
    def channel_delay(self) -> str:
        """The channel's delay variant (:data:`petic_env.laws.channel.CHANNEL_DELAYS`): ``bounded`` with
        ``message_delay > 0``, else ``none``."""
        return "bounded" if self.message_delay > 0 else "none"

    @property
    def graph_process(self) -> str:
        """The graph variant (:data:`petic_env.laws.graph.GRAPH_PROCESSES`): ``markov``, ``proximity`` or
        ``fixed``."""
        return "markov" if self.switching is not None else "proximity" if self.proximity_radius is not None \
            else "fixed"

    def _resolve_safe_modes(self) -> None:
        """Check the safe modes and fill :attr:`safe` (threshold, rate, certified box, gains) from the certificate."""
        certified_psi = isinstance(self.psi_bounds, str)  # "certified": the other strings are refused by _pair
        if self.shield is not None and self.action_mode not in _MODE_SHIELDS:
            from petic_env.laws.registry import UnimplementedVariant

            raise UnimplementedVariant("action_mode", self.action_mode, self.env_engine, _MODE_SHIELDS)
        if self.shield is not None and self.shield not in _MODE_SHIELDS[self.action_mode]:
            raise ConfigError("shield", f"action_mode {self.action_mode!r} takes shield "
                                        f"{_MODE_SHIELDS[self.action_mode] or 'None'}, got {self.shield!r}")
        if certified_psi and self.action_mode != "threshold":
            raise ConfigError("psi_bounds", "'certified' bounds are for action_mode='threshold'")
        given = [n for n in ("shield_threshold", "shield_decay_rate") if getattr(self, n) is not None]
        if self.shield is None and not certified_psi:
            if given:
                raise ConfigError(given[0], "needs a safe mode (shield=... or psi_bounds='certified')")
            return
        if self.shield_threshold is not None and not shield_parts(self.shield)[0]:
            raise ConfigError("shield_threshold", f"is the threshold of the shield's PETM: it needs shield='petm' or "
                                                  f"'petm+certified-gains', got shield={self.shield!r}"
                                                  + (" (psi_bounds='certified' sets the action box instead)"
                                                     if certified_psi else ""))
        if self.coordination != "synchronous":
            raise ConfigError("coordination", f"the safe modes need coordination='synchronous' (the default None "
                                              f"picks it), got {self.coordination!r}: Theorems 1-2 certify "
                                              "full jumps only (a partial impulse of some followers expands W; "
                                              "petic_env.shield)")
        from petic_env import shield as sh

        c = self.resolved
        cert = sh.certify(self.scenario, c, self.T)
        petm_shield, gains_shield = shield_parts(self.shield, self.env_engine)
        thr_free = petm_shield or certified_psi
        parts = 1 + thr_free + gains_shield  # the rate, the threshold, the gain box share the margin
        if cert.margin <= 0:
            raise ConfigError("controller", f"preset {c.name!r} is not certified (margin {cert.margin:.4g} <= 0), so "
                                            "no safe mode can keep Theorem 1/2; see petic check")
        gamma = cert.margin / (parts * cert.rate_factor * cert.Delta) if self.shield_decay_rate is None \
            else float(self.shield_decay_rate)
        if not (math.isfinite(gamma) and gamma > 0):
            raise ConfigError("shield_decay_rate", f"expected a rate > 0, got {self.shield_decay_rate!r}")
        rest = cert.margin - cert.rate_factor * gamma * cert.Delta  # what the rate leaves of the margin
        if thr_free:  # the threshold takes the rest, or half of it when the gain box shares it
            psi_max = math.exp(rest / (2 if gains_shield else 1))
            psi = psi_max if self.shield_threshold is None else float(self.shield_threshold)
        else:  # gain shield alone: the preset's threshold
            psi = psi_max = c.trigger_threshold
        if not (1.0 <= psi <= cert.max_threshold(gamma) + 1e-12):
            raise ConfigError("shield_threshold" if self.shield_threshold is not None else "shield_decay_rate",
                              f"threshold {psi:.6g} and rate {gamma:.6g} do not keep the certificate of preset "
                              f"{c.name!r}: at that rate thresholds up to {cert.max_threshold(gamma):.6g} do "
                              f"(the margin ln psi + {cert.rate_factor:g} gamma Delta <= {cert.margin:.4g})")
        box = None
        if gains_shield:
            lo, hi = sh.gain_box(self.scenario, c, psi, gamma, self.T)
            box = (lo, hi)
        if certified_psi:
            object.__setattr__(self, "psi_bounds", (1.0, float(psi_max)))
        object.__setattr__(self, "safe", {"threshold": float(psi), "decay_rate": float(gamma), "gain_box": box,
                                          "certificate": cert, "bound_constant": cert.bound_constant(gamma)})

    @property
    def env_engine(self) -> str:
        """The env engine of :data:`petic_env.laws.registry.declarations` this configuration runs on."""
        return "env-numba" if self.backend == "numba" and HAVE_NUMBA else "env-numpy"

    @property
    def action_width(self) -> int:
        """Action entries per agent: 2 for ``impulse`` (``[fire, k_i]``), else 1."""
        return 2 if self.action_mode == "impulse" else 1

    @property
    def action_bounds(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """``(low, high)`` of one agent's action entries (``trigger``: 0 and 1, the values allowed)."""
        mode = self.action_mode
        if mode == "trigger":
            return (0.0,), (1.0,)
        if mode == "threshold":
            return (self.psi_bounds[0],), (self.psi_bounds[1],)
        if mode == "gain":
            return (self.gain_bounds[0],), (self.gain_bounds[1],)
        return (0.0, self.gain_bounds[0]), (1.0, self.gain_bounds[1])

    @property
    def period_steps(self) -> int:
        """:math:`q = \\Delta / dt` sub-steps per env step (as :class:`~petic_env.simulate.ClosedLoop` rounds it)."""
        return trigger_law.sampling_steps(self.resolved.sampling_period, self.scenario.dt)

    @property
    def T(self) -> float:
        """The episode's horizon in seconds: ``horizon`` (default the scenario's), capped at
        ``max_cycles`` sampling periods when given."""
        T = self.scenario.horizon if self.horizon is None else float(self.horizon)
        if self.max_cycles is not None:
            T = min(T, self.max_cycles * self.period_steps * self.scenario.dt)
        return T

    @property
    def episode_steps(self) -> int:
        """Env steps per episode (``PeticCore.n_instants``): the sampling instants of the
        :math:`\\lceil T/dt \\rceil`-sub-step grid after the first observation at :math:`t = \\Delta`."""
        n_sub = sde_law.horizon_steps(self.T, self.scenario.dt)
        return n_sub // self.period_steps
