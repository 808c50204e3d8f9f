"""Built-in scenarios, shipped as data files next to this module."""

from __future__ import annotations

from functools import lru_cache
from importlib import resources
from pathlib import Path

from petic_env.errors import ConfigError
from petic_env.scenario import Scenario

__all__ = ["BUILTIN_SCENARIOS", "builtin_path", "load_scenario"]

BUILTIN_SCENARIOS = ("uav_ugv",)


def builtin_path(name: str) -> Path:
    """Path of the data file of built-in scenario ``name``."""
    if name not in BUILTIN_SCENARIOS:
        raise ConfigError("scenario", f"unknown built-in scenario {name!r}; expected one of "
                          f"{list(BUILTIN_SCENARIOS)} or a .yaml/.json file")
    return Path(str(resources.files(__name__).joinpath(f"{name}.yaml")))


@lru_cache(maxsize=8)
def _load_builtin(name: str) -> Scenario:
    return Scenario.load(builtin_path(name))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name (``uav_ugv``) or a scenario file (``.yaml``/``.json``)."""
    if isinstance(name_or_path, str) and name_or_path in BUILTIN_SCENARIOS:
        return _load_builtin(name_or_path)
    if not isinstance(name_or_path, str | Path) or "\x00" in str(name_or_path):
        raise ConfigError("scenario", f"expected a built-in scenario name ({', '.join(BUILTIN_SCENARIOS)}) or a "
                          f".yaml/.json file, got {name_or_path!r}")
    path = Path(name_or_path)
    if path.suffix.lower() not in (".yaml", ".yml", ".json"):
        raise ConfigError("scenario", f"unknown built-in scenario {str(name_or_path)!r}; expected one of "
                          f"{list(BUILTIN_SCENARIOS)} or a .yaml/.json file")
    return Scenario.load(path)
