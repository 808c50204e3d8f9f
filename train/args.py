"""Command-line parsing of a dataclass of arguments (help text in ``field(metadata={"help": ...})``).

Like CleanRL's ``tyro.cli``: every field becomes ``--field-name``; booleans get
``--flag/--no-flag``; tuples and lists take several values. The dataclass
validates itself in ``__post_init__``; a :class:`~petic_env.errors.ConfigError`
about a field is re-raised naming its option (``--gamma``).
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from collections.abc import Mapping, Sequence
from typing import Any, TypeVar

from petic_env.errors import ConfigError, check_float

T = TypeVar("T")


def apply_quick(args: Any, quick: Mapping[str, Any]) -> None:
    """``--quick``: the fields of the dataclass ``args`` left at their defaults take the values of ``quick``
    (a field the user set keeps its value); ``args.quick`` must be a bool (else a
    :class:`~petic_env.errors.ConfigError` naming ``quick``)."""
    if not isinstance(args.quick, bool):
        raise ConfigError("quick", f"expected a bool, got {args.quick!r}")
    if args.quick:
        defaults = {f.name: f.default for f in dataclasses.fields(args)}
        for name, value in quick.items():
            if getattr(args, name) == defaults[name]:
                setattr(args, name, value)


def parse(cls: type[T], argv: Sequence[str] | None = None, description: str | None = None) -> T:
    """Parse ``argv`` into an instance of the dataclass ``cls``."""
    parser = build_parser(cls, description)
    ns = parser.parse_args(argv)
    hints = typing.get_type_hints(cls)
    values: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.init:
            v = getattr(ns, f.name)
            if typing.get_origin(hints[f.name]) is tuple and isinstance(v, list):
                v = tuple(v)
            values[f.name] = v
    try:
        return cls(**values)
    except ConfigError as exc:  # name the option the user typed
        names = {f.name for f in dataclasses.fields(cls)}
        head = exc.field.split(".", 1)[0].split("[", 1)[0]
        if head in names and exc.field == head:
            raise ConfigError("--" + head.replace("_", "-"), str(exc).split(": ", 1)[1]) from None
        raise


def build_parser(cls: type, description: str | None = None) -> argparse.ArgumentParser:
    """The ``argparse`` parser of the dataclass ``cls`` (one option per field)."""
    parser = argparse.ArgumentParser(description=description or cls.__doc__,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        name = "--" + f.name.replace("_", "-")
        kind = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        help_ = f.metadata.get("help", "")
        origin = typing.get_origin(kind)
        args_ = typing.get_args(kind)
        if kind is bool:
            parser.add_argument(name, action=argparse.BooleanOptionalAction, default=default, help=help_)
        elif origin in (tuple, list):
            elem = args_[0] if args_ else str
            parser.add_argument(name, type=elem, nargs="+", default=default, help=help_)
        elif origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
            elem = next(a for a in args_ if a is not type(None))
            parser.add_argument(name, type=elem, default=default, help=help_)
        else:
            parser.add_argument(name, type=kind, default=default, help=help_)
    return parser


def env_options(args: Any) -> dict[str, Any]:
    """The env arguments the training scripts share, from their ``Args``: ``controller`` and ``horizon`` when set,
    and the reward and safe-mode options (``reward``, ``terminal_weight``, ``shield``, ``shield_threshold``,
    ``shield_decay_rate``, ``psi_bounds``) where ``args`` has them and they differ from the env's defaults."""
    kw: dict[str, Any] = {}
    if getattr(args, "controller", ""):
        kw["controller"] = args.controller
    if getattr(args, "horizon", 0) > 0:
        kw["horizon"] = args.horizon
    if getattr(args, "reward", "integrated") != "integrated":
        kw["reward"] = args.reward
    for name in ("terminal_weight", "shield_threshold", "shield_decay_rate"):
        if getattr(args, name, 0) > 0:
            kw[name] = getattr(args, name)
    for name in ("shield", "psi_bounds"):
        if getattr(args, name, ""):
            kw[name] = getattr(args, name)
    return kw


def check_training(args: Any) -> None:
    """The checks the SB3 training scripts' ``Args`` share (horizon, reward and shield weights, budgets, PPO's step
    size and discount, seed, checkpoint interval, run folder and name); each error names its field."""
    from petic_env.errors import check_int

    check_horizon(args.horizon)
    check_weights(args, "communication_weight", "tracking_weight", "effort_weight", "terminal_weight", "ent_coef",
                  "shield_threshold", "shield_decay_rate")
    check_int(args.total_timesteps, "total_timesteps", 1)
    check_int(args.num_envs, "num_envs", 1)
    check_int(args.n_steps, "n_steps", 1)
    check_run(args)


def check_run(args: Any) -> None:
    """The checks every training script's ``Args`` shares (SB3's and skrl's): the step size, the discount, the
    seed, the checkpoint interval, the run folder and its name; each error names its field."""
    from petic_env.errors import MAX_LEGACY_SEED, check_int, check_seed

    check_float(args.learning_rate, "learning_rate", 0.0, min_open=True, what="a step size > 0")
    check_float(args.gamma, "gamma", 0.0, 1.0, min_open=True, what="a discount factor in (0, 1]")
    check_seed(args.seed, "seed", MAX_LEGACY_SEED)
    check_int(args.checkpoint_freq, "checkpoint_freq", 1)
    if not args.run_dir:
        raise ConfigError("run_dir", "expected a folder path, got an empty string")
    if "/" in args.run_name or args.run_name in (".", ".."):
        raise ConfigError("run_name", f"expected a folder name (no '/'), got {args.run_name!r}")


def check_weights(args: Any, *names: str) -> None:
    """Reward weights: finite numbers >= 0."""
    for name in names:
        check_float(getattr(args, name), name, 0.0, what="a finite weight >= 0")


def check_horizon(value: float, field: str = "horizon") -> None:
    """An episode length in seconds, 0 meaning the scenario's."""
    check_float(value, field, 0.0, what="an episode length in seconds >= 0 (0: the scenario's)")


#: Most sampling instants of one episode the scripts accept (an episode of 10^7 steps takes hours).
MAX_EPISODE_INSTANTS = 10 ** 7


def check_episode(env_kwargs: dict[str, Any], episodes: int = 1, bytes_per_instant: int = 0,
                  field: str = "--horizon") -> None:
    """Refuse, before the work, an episode longer than :data:`MAX_EPISODE_INSTANTS` sampling instants,
    and a recording of ``episodes * instants * bytes_per_instant`` bytes beyond the available memory."""
    import math
    import os

    from petic_env.envs.core import EnvConfig

    cfg = EnvConfig(**env_kwargs)
    delta = cfg.resolved.sampling_period
    ratio = cfg.T / delta
    if not ratio <= MAX_EPISODE_INSTANTS:  # also inf
        instants = ratio
    else:
        instants = math.floor(ratio)
    if instants > MAX_EPISODE_INSTANTS:
        raise ConfigError(field, f"an episode of {cfg.T:g} s has {instants:.3g} sampling instants (Delta = "
                          f"{delta:g} s); expected at most {MAX_EPISODE_INSTANTS:.0e} (T <= "
                          f"{MAX_EPISODE_INSTANTS * delta:g} s)")
    need = episodes * instants * bytes_per_instant
    try:
        avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return
    if need > avail:
        raise ConfigError("--episodes", f"recording {episodes} episodes of {instants} sampling instants needs "
                          f"{need / 2 ** 30:.3g} GiB, more than the {avail / 2 ** 30:.3g} GiB available; expected "
                          "fewer --episodes or a shorter --horizon")
