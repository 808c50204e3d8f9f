"""Batched environment core shared by the PettingZoo, Gymnasium and vector envs.

:class:`PeticCore` runs ``B`` independent environments as one
:class:`~petic_env.simulate.ClosedLoop` of ``B`` sample paths. Each env step is
one sampling period :math:`\\Delta` of the PETM:

1. at the sampling instant :math:`t = \\iota\\Delta` the agents that fire
   (by action, by their threshold or by the PETM) gather their neighbours'
   virtual states and apply their impulse (00)/(000);
2. the SDE is integrated over :math:`\\Delta` in ``dt`` sub-steps to the next
   sampling instant, where the next observation is taken (before any impulse).

The first observation is taken at :math:`t = \\Delta` (the paper's first
sampling instant; :math:`t_0 \\ne 0`). Every environment draws its Wiener
increments from its own generator in blocks, so a batch of ``B`` equals ``B``
single environments seeded alike, and a single environment equals
:func:`~petic_env.simulate.simulate` with ``paths=1`` on the same seed.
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
from petic_env.impulse import consensus_bracket
from petic_env.laws import impulse as impulse_law
from petic_env.laws import reward as reward_law
from petic_env.laws import sde as sde_law
from petic_env.laws import trigger as trigger_law
from petic_env.laws.reward import REWARD_MODES
from petic_env.scenario import ControllerConfig, Scenario
from petic_env.scenarios import load_scenario
from petic_env.simulate import ClosedLoop
from petic_env.trigger import lyapunov_W

__all__ = ["ACTION_MODES", "BACKENDS", "COORDINATIONS", "INFO_LEVELS", "EnvConfig", "NoiseStreams", "PeticCore",
           "check_reset_options", "default_preset"]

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
    resolved: ControllerConfig = field(init=False, repr=False)
    safe: dict | None = field(init=False, repr=False, default=None)

    @classmethod
    def from_kwargs(cls, config: dict, extra: Sequence[str] = ()) -> EnvConfig:
        """``EnvConfig(**config)``, with an unknown argument reported as
        :class:`~petic_env.errors.UnknownArgumentError` (a ``ConfigError`` and a ``TypeError``, worded as
        Python's "unexpected keyword argument") naming the valid arguments; ``extra`` are the caller's own."""
        from petic_env.errors import UnknownArgumentError

        valid = [f.name for f in fields(cls) if f.init]
        unknown = [k for k in config if k not in valid]
        if unknown:
            import difflib

            name = unknown[0]
            close = difflib.get_close_matches(name, valid + list(extra), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise UnknownArgumentError(name, f"unexpected keyword argument {name!r}{hint}; valid arguments: "
                                             f"{', '.join(list(extra) + valid)}")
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

    def _resolve_safe_modes(self) -> None:
        """Check the safe modes and fill :attr:`safe` (threshold, rate, certified box, gains) from the certificate."""
        certified_psi = isinstance(self.psi_bounds, str)  # "certified": the other strings are refused by _pair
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
        if self.shield_threshold is not None and self.shield not in ("petm", "petm+certified-gains"):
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
        gains_shield = self.shield in ("certified-gains", "petm+certified-gains")
        thr_free = self.shield in ("petm", "petm+certified-gains") or certified_psi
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
            raise ConfigError("shield_threshold" if thr_free else "shield_decay_rate",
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


class NoiseStreams:
    """Per-environment Wiener increments, drawn in blocks from each env's own generator.

    Each env's buffer holds what is left of its current block; :meth:`ensure`
    tops up, before a step, the envs with fewer than ``need`` increments left
    (the rest moves to the front and a new block of ``block`` sub-steps is
    drawn behind it), so a step never waits on a generator and the stream of
    increments is exactly the generator's sequence, whatever the block size.
    Refilling loops over the envs whose block is used up, once every
    ``block`` sub-steps, so the amortised cost per step is array work only.

    With ``compiled=True`` (the compiled env step) a refill of
    ``COMPILED_REFILL_MIN`` envs or more runs in one numba call over the envs in
    parallel threads (:func:`~petic_env.envs.kernel.refill_streams`, numba's
    own :class:`numpy.random.Generator` support: the same algorithm, so the
    same numbers, tested), instead of one generator call per env.
    """

    COMPILED_REFILL_MIN = 256

    def __init__(self, B: int, n_noise: int, dt: float, block: int, max_draw: int = 1,
                 compiled: bool = False) -> None:
        self.B, self.n_noise, self.block = B, n_noise, block
        self.compiled = bool(compiled)
        self._typed = None  # numba typed List mirroring self.rngs, built on the first compiled refill
        self._stale: list[int] = []  # its entries replaced in self.rngs since (synced before use)
        self._distinct = False  # whether every env of the typed List has its own generator
        self.max_draw = int(max_draw)
        self.sqrt_dt = math.sqrt(dt)
        self.rngs: list[np.random.Generator] = [np.random.default_rng() for _ in range(B)]
        self.buf = np.zeros((B, block + self.max_draw, n_noise))  # (B, L + q, n_noise)
        self.fill = np.zeros(B, dtype=np.int64)   # valid increments in buf[b]
        self.pos = np.zeros(B, dtype=np.int64)    # next unused one
        self._slack = -1  # a lower bound on min(fill - pos) after the pending draws (-1: unknown)

    def seed(self, index: int, rng: np.random.Generator) -> None:
        """Draw env ``index``'s increments from ``rng`` from now on; the same generator as before
        continues its stream (an unseeded reset), a new one discards what the old one drew."""
        if rng is self.rngs[index]:
            return
        self.rngs[index] = rng
        if self._typed is not None:
            self._stale.append(index)
        self.pos[index] = self.fill[index]  # discard what was drawn from the old stream
        self._slack = -1

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_typed"], state["_stale"] = None, []  # rebuilt from rngs when needed (a typed List does not pickle)
        return state

    def _typed_streams(self):  # noqa: ANN202 - numba typed List or None
        """The generators as a numba typed List for :func:`~petic_env.envs.kernel.refill_streams`, synced
        with :attr:`rngs`; ``None`` when envs share a generator (threads need one generator each)."""
        if self._typed is None or len(self._stale) > self.B // 4:
            from numba.typed import List

            self._typed = List(self.rngs)  # ~25 us per env; replacing an entry costs ~40 us
            self._distinct = len({id(g) for g in self.rngs}) == self.B
        elif self._stale:
            for i in self._stale:
                self._typed[i] = self.rngs[i]
            self._distinct = len({id(g) for g in self.rngs}) == self.B
        self._stale = []
        return self._typed if self._distinct else None

    def ready(self, need: int) -> bool:
        """Whether every env is known to have ``need`` increments left (then :meth:`ensure` only counts them)."""
        return self._slack >= need

    def uncount(self, need: int) -> None:
        """Undo the count of an :meth:`ensure` that found every env ready (:meth:`ready`), for a step that drew nothing."""
        self._slack += need

    def ensure(self, need: int) -> None:
        """Make at least ``need`` (``<= max_draw``) increments available to every env, for a draw of at most ``need``.

        Which envs are topped up depends only on their own consumption, so a
        batch of envs equals single envs seeded alike.
        """
        if self._slack >= need:  # every env still has enough: skip the scan
            self._slack -= need
            return
        left = self.fill - self.pos
        todo = np.flatnonzero(left < need)
        typed = self._typed_streams() if self.compiled and todo.size >= self.COMPILED_REFILL_MIN else None
        if typed is not None:
            from petic_env.envs.kernel import refill_streams

            refill_streams(typed, self.buf, self.pos, self.fill, todo, int(need), int(self.block))
            self._slack = int((self.fill - self.pos).min()) - need
            return
        for b in todo:  # amortised: once per `block` sub-steps per env
            p, f = self.pos[b], self.fill[b]
            rest = f - p
            if rest:
                self.buf[b, :rest] = self.buf[b, p:f]
            while rest < need:  # one block, or more when a block is shorter than a step
                self.rngs[b].standard_normal(out=self.buf[b, rest:rest + self.block])
                rest += self.block
            self.pos[b], self.fill[b] = 0, rest
            left[b] = rest
        self._slack = int(left.min()) - need

    def draw(self, active: np.ndarray) -> np.ndarray:
        """``(B, n_noise)`` increments; only ``active`` envs consume their stream (after :meth:`ensure`)."""
        if np.any(active & (self.pos >= self.fill)):
            self._slack = -1
            self.ensure(1)
            self._slack = -1
        dW = self.buf[np.arange(self.B), self.pos] * self.sqrt_dt
        self.pos += active
        return dW


class PeticCore:
    """``B`` PETIC environments stepped as one batched simulation.

    Observation of agent ``i`` (``obs_dim = 2m + 4``), all in the common virtual space:

    =============  ======  ================================================================
    slice          size    meaning
    =============  ======  ================================================================
    ``y``          m       own virtual state :math:`y_i(t)` (eq. (04))
    ``e``          m       local consensus error :math:`\\sum_j \\bar a_{ij}(y_i - y_j) + \\bar b_i y_i` (bracket of (00))
    ``weight``     1       energy weight :math:`e^{-\\alpha\\tau_i(t)}`
    ``since``      1       time since the agent's last update (since 0 before the first)
    ``ratio``      1       :math:`W(y(t)) / W(y(t_s^i))`, :math:`t_s^i` its last update (0 before the first)
    ``pending``    1       1 before the agent's first update (the PETM then uses :math:`\\psi_1`), else 0
    =============  ======  ================================================================

    Reward of agent ``i`` for a step:

    .. math::

        r_i = -\\Big(w_y \\sum_{\\text{sub-steps}} y_i^T P_{ii} y_i\\,dt
              + w_c\\,(\\text{sent}_i + \\text{received}_i)
              + w_u\\,|\\Delta z_i|^2\\Big)

    with :math:`P_{ii}` the ``(m, m)`` diagonal block of :math:`P`. An agent that
    fires receives one message per neighbour (and one from the leader if
    :math:`\\bar b_i > 0`); each neighbour sends one. Every engine passes each agent's reward through
    :func:`~petic_env.laws.reward.client_reward`: within :math:`\\pm 10^6`, and
    :data:`~petic_env.laws.reward.DIVERGENCE_PENALTY` (:math:`-10^6`) on the step a path diverges.
    """

    def __init__(self, config: EnvConfig, num_envs: int = 1) -> None:
        self.config = config
        self.scenario = sc = config.scenario
        self.controller = c = config.resolved
        if not isinstance(num_envs, int | np.integer) or isinstance(num_envs, bool) or num_envs < 1:
            raise ConfigError("num_envs", f"expected a positive integer, got {num_envs!r}")
        self.B = int(num_envs)
        from petic_env.simulate import check_memory

        needed = self.memory_estimate(config, self.B)
        check_memory(needed, what=f"{self.B:,} envs", field=self._memory_field(config, self.B, needed),
                     remedies=f"use fewer num_envs or a smaller noise_block (now {config.noise_block}; "
                              f"each env holds noise_block sub-steps of Wiener increments)")
        self.loop = ClosedLoop(sc, c, self.B, model=config.model, scheme=config.scheme,
                               divergence_bound=config.divergence_bound)
        self.N, self.m = self.loop.N, self.loop.m
        self.obs_dim = reward_law.observation_size(self.m)
        self.state_dim = self.N * self.obs_dim + 1
        self.q = self.loop.period_steps                      # Delta / dt
        self.n_steps = sde_law.horizon_steps(config.T, sc.dt)
        self.n_instants = self.n_steps // self.q             # decisions per episode
        if self.n_instants < 1:
            raise ConfigError("horizon", f"horizon {config.T} is shorter than one sampling period "
                              f"{c.sampling_period}")
        self.P = c.weight_matrix(self.N * self.m)            # (N m, N m)
        blocks = self.P.reshape(self.N, self.m, self.N, self.m)
        self.P_ii = np.stack([blocks[i, :, i, :] for i in range(self.N)])  # (N, m, m)
        self.neighbours = (sc.adjacency > 0).astype(np.int64)             # (N, N): i hears j
        dims = self.loop.space.dims
        self._membership = np.repeat(np.eye(self.N), dims, axis=0)        # (sum n_i, N): coordinate -> agent
        self.in_degree = self.neighbours.sum(axis=1) + (sc.pinning > 0)   # messages received per fire
        self._decision_constants(config)
        self.noise = NoiseStreams(self.B, self.loop.model.n_noise, sc.dt, config.noise_block, self.q,
                                  compiled=config.backend == "numba")
        self.loop.reset(np.random.default_rng(0))
        self._init_episode_state(np.ones(self.B, dtype=bool))
        self.kernel = None
        self._state: np.ndarray | None = None  # global state and W after the last kernel call
        self._W: np.ndarray | None = None
        if config.backend == "numba":
            from petic_env.envs.kernel import EnvKernel

            self.kernel = EnvKernel(self)
            self._run_kernel(0, None, np.zeros(self.B, dtype=bool))  # observation of the initial state

    @staticmethod
    def memory_estimate(config: EnvConfig, num_envs: int) -> int:
        """Bytes ``num_envs`` envs of ``config`` hold: mostly each env's block of Wiener increments
        (``noise_block`` sub-steps), then the state, its delay history and the per-agent episode arrays."""
        sc, c = config.scenario, config.resolved
        D = sc.leader.dim + sum(f.dim for f in sc.followers)
        N, m = sc.num_followers, sc.virtual_dim
        L = impulse_law.delay_grid(c.actuation_delay, sc.dt)[2]
        per_env = (PeticCore.noise_bytes(config) + 8 * D * (3 + L) + 8 * N * 20
                   + 4 * 2 * (N * reward_law.observation_size(m) + 1))
        return int(num_envs * per_env)

    @staticmethod
    def _memory_field(config: EnvConfig, num_envs: int, needed: int) -> str:
        """The argument a memory refusal names: ``noise_block`` when a block larger than the default is what
        makes the envs too big (they would fit with the default), else ``num_envs``."""
        default = next(f.default for f in fields(EnvConfig) if f.name == "noise_block")
        if config.noise_block <= default:
            return "num_envs"
        from petic_env.simulate import available_memory

        avail = available_memory()
        noise = num_envs * PeticCore.noise_bytes(config)
        at_default = needed - noise * (config.noise_block - default) // (config.noise_block + config.period_steps)
        return "noise_block" if avail is not None and at_default <= 0.8 * avail else "num_envs"

    @staticmethod
    def noise_bytes(config: EnvConfig) -> int:
        """Bytes of one env's block of Wiener increments (``noise_block`` plus one period of sub-steps)."""
        sc, c = config.scenario, config.resolved
        q = trigger_law.sampling_steps(c.sampling_period, sc.dt)
        n_noise = 1 if sc.noise == "shared" else sc.num_followers + 1
        return 8 * n_noise * (config.noise_block + q)

    def _decision_constants(self, config: EnvConfig) -> None:
        """The action mode's firing rule and the safe modes' constants (shared with the compiled step)."""
        c, safe = config.resolved, config.safe
        mode = config.action_mode
        self.mode_code = ACTION_MODES.index(mode)
        shielded = config.shield in ("petm", "petm+certified-gains")
        self.rule = trigger_law.rule_code("shielded" if shielded else "action" if mode in ("trigger", "impulse")
                                          else "petm")
        self.psi_after = float(safe["threshold"]) if safe and mode != "threshold" else float(c.trigger_threshold)
        self.gamma_gap = float(c.decay_rate - safe["decay_rate"]) if safe else 0.0  # PETM at the safe rate
        box = safe["gain_box"] if safe else None
        self.gain_box = (np.full(self.N, -np.inf), np.full(self.N, np.inf)) if box is None else box
        self.gain_shield = box is not None
        self.certified_gains = np.asarray(c.gains, dtype=np.float64)

    def agent_quads(self) -> np.ndarray:
        """:math:`q_i = y_i^T P_{ii} y_i` per env and agent, ``(B, N)`` (the ``log`` reward's quantity)."""
        y = self.loop.y
        return np.einsum("bim,imn,bin->bi", y, self.P_ii, y)

    # ------------------------------------------------------------------ episode state
    def _init_episode_state(self, mask: np.ndarray) -> None:
        B, N = self.B, self.N
        if not hasattr(self, "instant"):
            self.q_prev = np.ones((B, N))   # q_i at the last observation
            self.q_first = np.ones((B, N))  # q_i at the episode's first observation
            self.instant = np.zeros(B, dtype=np.int64)
            self.last_update_t = np.zeros((B, N))
            self.last_W = np.ones((B, N))
            self.psi = np.ones((B, N))
            self.pending = np.ones((B, N), dtype=bool)
            self.total_updates = np.zeros((B, N), dtype=np.int64)
            self.total_messages = np.zeros((B, N), dtype=np.int64)
            self.square_integral = np.zeros(B)
        self.instant[mask] = 0
        self.square_integral[mask] = 0.0
        self.last_update_t[mask] = 0.0
        self.pending[mask] = True
        self.psi[mask] = self.controller.initial_threshold
        self.total_updates[mask] = 0
        self.total_messages[mask] = 0

    def reset(self, mask: np.ndarray, seeds: Sequence[np.random.Generator | None] | None = None) -> None:
        """Reset the envs in ``mask`` to :math:`t = 0` and integrate to the first sampling instant.

        ``seeds[b]`` (a Generator) replaces env ``b``'s noise stream when given.
        """
        mask = np.asarray(mask, dtype=bool)
        if seeds is not None:
            for b in np.flatnonzero(mask):
                if seeds[b] is not None:
                    self.noise.seed(int(b), seeds[b])
        self.loop.reset_paths(mask)
        self._init_episode_state(mask)
        if self.kernel is not None:
            self._run_kernel(0, None, mask)
            return
        self.noise.ensure(self.q)
        y0 = self.loop.y
        W0 = lyapunov_W(y0, self.P, self.controller.decay_rate, 0.0)  # (B,)
        self.last_W[mask] = W0[mask, None]
        self._integrate(self.q, mask)
        q = self.agent_quads()
        self.q_prev[mask] = q[mask]
        self.q_first[mask] = q[mask]

    def _integrate(self, n: int, active: np.ndarray) -> np.ndarray:
        """``n`` sub-steps for the ``active`` envs; returns the tracking cost ``(B, N)``.

        Also accumulates :math:`\\int |y|^2 dt` of the episode in :attr:`square_integral` ``(B,)``.
        """
        cost = np.zeros((self.B, self.N))
        dt = self.scenario.dt
        for _ in range(n):
            self.loop.step(self.noise.draw(active & self.loop.alive), active)
            y = self.loop.y                                                     # (B, N, m)
            cost += reward_law.tracking_increment(np.einsum("bim,imn,bin->bi", y, self.P_ii, y), dt)
            self.square_integral += np.where(active & self.loop.alive,
                                             reward_law.tracking_increment(np.einsum("bim,bim->b", y, y), dt), 0.0)
        return np.where(active[:, None], cost, 0.0)

    # ------------------------------------------------------------------ observation
    def W(self) -> np.ndarray:
        """:math:`W(y(t))` per env, ``(B,)``."""
        if self._W is not None:
            return self._W
        return lyapunov_W(self.loop.y, self.P, self.controller.decay_rate, self.loop.t)  # (B,)

    def _run_kernel(self, phase: int, action: np.ndarray | None, mask: np.ndarray | None,
                    field_name: str = "action", scratch: bool = False) -> tuple:
        if mask is not None:
            mask = np.ascontiguousarray(mask, dtype=bool)
        out = self.kernel(self, phase, action, mask, scratch)
        if out[0] >= 0:  # an invalid action: nothing changed; the checker names it
            self.validate_action(action, field_name)
            raise AssertionError("the kernel and validate_action disagree on an action")  # pragma: no cover
        gs = out[4]
        self._state, self._W = gs, out[5]
        return out

    def observations(self) -> np.ndarray:
        """``(B, N, obs_dim)`` float32 observations (table in the class docstring)."""
        if self._state is not None:  # a view of the compiled step's global state
            return self._state[:, :self.N * self.obs_dim].reshape(self.B, self.N, self.obs_dim)
        loop = self.loop
        y = loop.y                                                               # (B, N, m)
        e = consensus_bracket(y, self._H)                                         # (B, N, m)
        t = loop.t[:, None]                                                      # (B, 1)
        with np.errstate(over="ignore", invalid="ignore"):
            ratio = reward_law.w_ratio(self.W()[:, None], self.last_W, OBS_CLIP)  # (B, N)
        obs = np.concatenate([y, e, loop.energy_weights()[..., None],
                              (t - self.last_update_t)[..., None], ratio[..., None],
                              self.pending[..., None].astype(float)], axis=2)
        # clipped, and no float32 subnormals: each one costs a network layer a microcode assist
        return reward_law.observation_entry(obs, OBS_CLIP).astype(np.float32)

    @property
    def _H(self) -> np.ndarray:
        """:math:`\\mathcal{L} + B`, the closed loop's."""
        return self.loop._H

    def global_state(self, obs: np.ndarray | None = None) -> np.ndarray:
        """``(B, N*obs_dim + 1)``: every agent's observation and :math:`t / T`."""
        if obs is None and self._state is not None:
            return self._state
        obs = self.observations() if obs is None else obs
        frac = (self.loop.t / self.config.T)[:, None].astype(np.float32)
        return np.concatenate([obs.reshape(self.B, -1), frac], axis=1)

    # ------------------------------------------------------------------ step
    def decide(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray]:
        """For a validated action (``(B, N)``; ``(B, 2N)`` ``[fire..., gains...]`` for ``impulse``): the fire mask
        ``(B, N)``, the gains override (or ``None``), and ``(B, N)`` flags of the shields: fired by the PETM alone,
        gains replaced by the certified ones."""
        mode, N = self.config.action_mode, self.N
        want = action[:, :N]                                                     # (B, N) the fire entries
        psi = self.psi
        if self.gamma_gap:  # the safe modes' PETM runs at their certified rate
            psi = trigger_law.rescaled_threshold(psi, self.gamma_gap, self.loop.t[:, None] - self.last_update_t)
        fire = trigger_law.fires(self.rule, self.W()[:, None], psi, self.last_W, want)  # (B, N)
        gains = action if mode == "gain" else action[:, N:] if mode == "impulse" else None
        if self.config.coordination == "synchronous":
            fire = np.broadcast_to(fire.any(axis=1, keepdims=True), fire.shape).copy()
        fire &= self.loop.alive[:, None]
        asked = trigger_law.fires(trigger_law.rule_code("action"), 0.0, 1.0, 1.0, want)
        shield_fired = fire & ~np.broadcast_to(asked.any(axis=1, keepdims=True), fire.shape) \
            if self.rule == trigger_law.rule_code("shielded") else np.zeros_like(fire)
        replaced = np.zeros_like(fire)
        if gains is not None and self.gain_shield:
            ok = impulse_law.gains_in_box(gains, *self.gain_box).all(axis=1, keepdims=True)  # (B, 1)
            gains = impulse_law.shielded_gains(gains, ok, self.certified_gains)
            replaced = fire & ~ok
        return fire, gains, shield_fired, replaced

    def step_arrays(self, action: np.ndarray, field_name: str = "action", scratch: bool = False) -> tuple:
        """The compiled step (``backend="numba"``) with its raw outputs (see :class:`EnvKernel.__call__
        <petic_env.envs.kernel.EnvKernel.__call__>`, also for ``scratch``); an invalid action raises
        :class:`ConfigError` and changes nothing."""
        a = action if (type(action) is np.ndarray and action.dtype == np.float64
                       and action.flags.c_contiguous) else np.ascontiguousarray(action, dtype=np.float64)
        return self._run_kernel(1, a, None, field_name, scratch)

    def step(self, action: np.ndarray, field_name: str = "action") -> dict[str, np.ndarray]:
        """Advance every env one sampling period; ``action`` is ``(B, N)`` (from :meth:`check_action`).

        Returns a dict of ``(B, N)`` arrays (``reward``, ``fired``, ``sent``,
        ``received``, ``step_messages`` = sent + received, ``effort``, ``tracking``, and the
        episode's ``updates`` and ``messages`` so far) and ``(B,)`` arrays (``env_reward``, the sum
        of the agents' rewards, or the team reward; ``t`` after the step; ``truncated``,
        ``diverged``). The arrays are the step's own (later steps do not change them).
        """
        if self.kernel is not None:
            _, out_f, out_i, out_b, _, _, out_e = self.step_arrays(action, field_name)
            return {"reward": out_f[:, 0], "fired": out_b[:, 2:], "sent": out_i[:, 1],
                    "received": out_i[:, 2], "step_messages": out_i[:, 3], "effort": out_f[:, 1],
                    "tracking": out_f[:, 2], "updates": out_i[:, 4], "messages": out_i[:, 5],
                    "env_reward": out_e[:, 0], "t": out_e[:, 1],
                    "truncated": out_b[:, 0], "diverged": out_b[:, 1],
                    "shield_fired": out_i[:, 6].astype(bool), "gains_replaced": out_i[:, 7].astype(bool)}
        self.noise.ensure(self.q)
        fire, gains, shield_fired, replaced = self.decide(action)
        t = self.loop.t.copy()
        jump = self.loop.apply_impulse(fire, gains=gains)                        # (B, sum n_i)
        effort = reward_law.effort_increment(jump) @ self._membership           # (B, N): |dz_i|^2
        fired_any = fire.any(axis=1)
        if fired_any.any():
            W_post = lyapunov_W(self.loop.y, self.P, self.controller.decay_rate, t)  # (B,)
            self.last_W = np.where(fire, W_post[:, None], self.last_W)
            new_psi = action if self.config.action_mode == "threshold" else self.psi_after
            self.psi = np.where(fire, new_psi, self.psi)
            self.last_update_t = np.where(fire, t[:, None], self.last_update_t)
            self.pending &= ~fire
        received = reward_law.received(fire, self.in_degree)                     # (B, N)
        sent = reward_law.sent_to(fire[:, :, None], self.neighbours[None]).sum(axis=1)  # (B, N): to firing a
        step_messages = reward_law.messages(sent, received)
        self.total_updates += fire
        self.total_messages += step_messages
        self.instant += 1
        last = self.instant >= self.n_instants
        # every env takes q sub-steps, except those on their last instant, which take
        # the remainder r of the ceil(T/dt)-step grid (0 <= r < q)
        r = self.n_steps - self.n_instants * self.q
        everyone = np.ones(self.B, dtype=bool)
        tracking = self._integrate(r, everyone) if r else np.zeros((self.B, self.N))
        tracking += self._integrate(self.q - r, ~last)
        c = self.config
        q = self.agent_quads()
        if c.reward == "log":
            tracking = reward_law.log_increase(self.q_prev, q)
        self.q_prev = q
        reward = reward_law.reward(c.tracking_weight, c.communication_weight, c.effort_weight, tracking,
                                   step_messages, effort)
        end = (last | ~self.loop.alive)[:, None]
        with np.errstate(invalid="ignore", over="ignore"):  # an overflowed path: its reward is the penalty
            reward = np.where(end, reward_law.with_terminal(reward, c.terminal_weight,
                                                            reward_law.log_increase(self.q_first, q)), reward)
        reward = reward_law.client_reward(reward, ~self.loop.alive[:, None])  # what clients see: bounded
        env_reward = reward.sum(axis=1)
        if c.team_reward:
            reward = np.broadcast_to(env_reward[:, None], reward.shape).copy()
        diverged = ~self.loop.alive
        return {"reward": reward, "fired": fire, "sent": sent, "received": received,
                "step_messages": step_messages, "effort": effort, "tracking": tracking,
                "updates": self.total_updates.copy(), "messages": self.total_messages.copy(),
                "env_reward": env_reward, "t": self.loop.t, "truncated": last | diverged, "diverged": diverged,
                "shield_fired": shield_fired, "gains_replaced": replaced}

    # ------------------------------------------------------------------ actions
    @property
    def action_shape(self) -> tuple[int, int]:
        """``(B, N)``, or ``(B, 2N)`` for ``impulse`` (the fire entries, then the gains)."""
        return (self.B, self.N * self.config.action_width)

    def check_action(self, action: np.ndarray, field_name: str = "action") -> np.ndarray:
        """The ``(B, N)`` (``impulse``: ``(B, 2N)``) action for :meth:`step`: fully checked here on the numpy
        path; on the compiled path only its shape (the kernel checks the values before it changes anything)."""
        if self.kernel is None:
            return self.validate_action(action, field_name)
        a = np.asarray(action)
        if a.shape != self.action_shape:
            raise ConfigError(field_name, f"expected shape {self.action_shape}, got {a.shape}")
        if a.dtype.kind not in "biuf":
            return self.validate_action(a, field_name)
        return a

    def validate_action(self, action: np.ndarray, field_name: str = "action") -> np.ndarray:
        """The checked action: finite, in range, integers 0/1 for ``trigger``."""
        a = np.asarray(action)
        if a.shape != self.action_shape:
            raise ConfigError(field_name, f"expected shape {self.action_shape}, got {a.shape}")
        mode = self.config.action_mode
        if a.dtype.kind not in "biuf":
            expected = "0 or 1" if mode == "trigger" else "floats"
            raise ConfigError(field_name, f"expected numbers ({expected}), got an array of {a.dtype} "
                                          f"({a.reshape(-1)[:4].tolist()})")
        if mode == "trigger":
            if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
                raise ConfigError(field_name, "NaN or inf in a trigger action; expected 0 or 1")
            ok = (a == 0) | (a == 1)
            if not np.all(ok):
                raise ConfigError(field_name, f"trigger actions must be 0 or 1, got {_entries(a, ~ok)}")
            return a.astype(np.int64)
        a = a.astype(np.float64)
        if not np.all(np.isfinite(a)):
            raise ConfigError(field_name, f"NaN or inf in the action: {_entries(a, ~np.isfinite(a))}")
        low, high = self.config.action_bounds
        lo, hi = np.repeat(low, self.N), np.repeat(high, self.N)  # (width N,): per entry
        bad = (a < lo) | (a > hi)
        if np.any(bad):
            what = f"[{low[0]}, {high[0]}]" if len(low) == 1 else \
                f"[{low[0]}, {high[0]}] (fire entries) and [{low[1]}, {high[1]}] (gains)"
            raise ConfigError(field_name, f"{mode} actions must lie in {what}, got {_entries(a, bad)}")
        return a


def _entries(a: np.ndarray, bad: np.ndarray) -> str:
    """The ``bad`` entries of a ``(B, N)`` action with their (env, agent) positions, integers shown as such."""
    idx = np.argwhere(bad)[:4]
    vals = [a[tuple(i)].item() for i in idx]
    vals = [int(v) if isinstance(v, float) and v.is_integer() else v for v in vals]
    where = ", ".join(f"{v!r} at {'agent ' + str(i[1]) if a.shape[0] == 1 else 'env, agent ' + str(tuple(i.tolist()))}"
                      for v, i in zip(vals, idx, strict=True))
    more = int(bad.sum()) - len(vals)
    return where + (f" (and {more} more)" if more > 0 else "")
