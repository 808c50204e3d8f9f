"""petic-env: periodic event-triggered impulsive control of fully heterogeneous
stochastic multi-agent systems (Yang, An, Zhu), as a batched simulator and RL
environments.

The public names (:data:`__all__`) are imported on first use (PEP 562), so ``import petic_env`` and the
``petic`` commands import only what they run: ``petic simulate`` never imports the RL environments
(:mod:`petic_env.envs`, Gymnasium, PettingZoo). ``from petic_env import simulate`` and
``petic_env.ClosedLoop`` work as before.

The Gymnasium ids (:data:`petic_env.envs.GYM_IDS`) are registered when Gymnasium and :mod:`petic_env` are both
imported, in either order: ``import petic_env`` then ``gymnasium.make("petic_env/PETIC-Trigger-v0")``, and
``gymnasium.make("petic_env:petic_env/PETIC-Trigger-v0")`` from a fresh interpreter (Gymnasium imports the
module named before the colon), both work.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import types
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the lazy names, for type checkers and IDEs
    from petic_env.envs import env, parallel_env, register_envs
    from petic_env.errors import ConfigError, SimulationDiverged
    from petic_env.nonlinearity import Nonlinearity
    from petic_env.scenario import ControllerConfig, Follower, Leader, Scenario
    from petic_env.scenarios import BUILTIN_SCENARIOS, load_scenario
    from petic_env.simulate import ENGINES, ClosedLoop, SimulationResult, simulate
    from petic_env.tasks import FAMILIES, TASKS

__version__ = "0.2.0"

__all__ = [
    "BUILTIN_SCENARIOS",
    "ClosedLoop",
    "ConfigError",
    "ControllerConfig",
    "ENGINES",
    "Follower",
    "Leader",
    "Nonlinearity",
    "Scenario",
    "SimulationDiverged",
    "SimulationResult",
    "FAMILIES",
    "TASKS",
    "env",
    "load_scenario",
    "parallel_env",
    "register_envs",
    "simulate",
]

#: public name -> the module that defines it, imported on first access
_LAZY: dict[str, str] = {
    "BUILTIN_SCENARIOS": "petic_env.scenarios",
    "ClosedLoop": "petic_env.simulate",
    "ConfigError": "petic_env.errors",
    "ControllerConfig": "petic_env.scenario",
    "ENGINES": "petic_env.simulate",
    "Follower": "petic_env.scenario",
    "Leader": "petic_env.scenario",
    "Nonlinearity": "petic_env.nonlinearity",
    "Scenario": "petic_env.scenario",
    "SimulationDiverged": "petic_env.errors",
    "SimulationResult": "petic_env.simulate",
    "FAMILIES": "petic_env.tasks",
    "TASKS": "petic_env.tasks",
    "env": "petic_env.envs",
    "load_scenario": "petic_env.scenarios",
    "parallel_env": "petic_env.envs",
    "register_envs": "petic_env.envs",
    "simulate": "petic_env.simulate",
}


def __getattr__(name: str) -> Any:
    """A public name of :data:`__all__` (its module imported now), or a submodule (``petic_env.envs``).

    Parameters
    ----------
    name
        The attribute asked for.

    Returns
    -------
    Any
        The object; it is cached in this module's namespace, so the next access is a plain lookup.

    Raises
    ------
    AttributeError
        Neither a public name nor a submodule.
    """
    module = _LAZY.get(name)
    if module is not None:
        value = getattr(importlib.import_module(module), name)
        globals()[name] = value
        return value
    if name.startswith("__"):
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    try:  # a submodule: `import petic_env; petic_env.envs.PeticGymEnv` (the eager package imported envs)
        return importlib.import_module(f"{__name__}.{name}")
    except ModuleNotFoundError as exc:
        if exc.name != f"{__name__}.{name}":
            raise
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


class _Package(types.ModuleType):
    """This package's module type: the submodule :mod:`petic_env.simulate` does not hide the function.

    Importing a submodule binds it as an attribute of its package; ``petic_env.simulate`` is the function
    :func:`petic_env.simulate.simulate` (as when this package imported it eagerly), so that binding stores
    the function instead.
    """

    def __setattr__(self, name: str, value: Any) -> None:
        if name == "simulate" and isinstance(value, types.ModuleType) and value.__name__ == f"{__name__}.simulate":
            value = value.simulate
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


def _register_gym_ids() -> None:
    """Register the Gymnasium ids: importing :mod:`petic_env.envs` registers them (its last line).

    While :mod:`petic_env.envs` is itself being imported (it imports Gymnasium), this does nothing: the
    package registers the ids when it is complete.
    """
    try:
        importlib.import_module(f"{__name__}.envs")
    except Exception as exc:  # noqa: BLE001 - a broken env package must not break `import gymnasium`
        import warnings

        warnings.warn(f"petic_env: the Gymnasium ids petic_env/... were not registered ({exc!r})", RuntimeWarning,
                      stacklevel=2)


class _RegisterOnGymnasiumImport:
    """A ``sys.meta_path`` finder that, once Gymnasium is imported, registers the ids (:func:`_register_gym_ids`).

    It finds nothing itself: for ``gymnasium`` it asks the finders after it for the spec and wraps that spec's
    loader, so that the ids are registered right after ``gymnasium`` has run; then it leaves ``sys.meta_path``.
    """

    _petic = True

    def find_spec(self, fullname: str, path: Any = None, target: Any = None) -> Any:
        if fullname != "gymnasium":
            return None
        try:
            sys.meta_path.remove(self)
        except ValueError:  # pragma: no cover - removed by someone else
            pass
        spec = importlib.util.find_spec(fullname)
        loader = getattr(spec, "loader", None)
        if loader is None or not hasattr(loader, "exec_module"):
            return spec
        run = loader.exec_module

        def exec_module(module: types.ModuleType) -> None:
            run(module)
            _register_gym_ids()

        loader.exec_module = exec_module  # this spec's own loader object
        return spec


def _install_registration() -> None:
    """Register the Gymnasium ids now when Gymnasium is imported, else as soon as it is (idempotent)."""
    if "gymnasium" in sys.modules:
        _register_gym_ids()
    elif not any(getattr(f, "_petic", False) for f in sys.meta_path):
        sys.meta_path.insert(0, _RegisterOnGymnasiumImport())


_install_registration()
