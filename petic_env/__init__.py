"""petic-env: periodic event-triggered impulsive control of fully heterogeneous
stochastic multi-agent systems (Yang, An, Zhu), as a batched simulator and RL
environments."""

import petic_env.engines  # noqa: F401, I001 - first: installs the compiled engines' cache locator
from petic_env.envs import env, parallel_env, register_envs
from petic_env.errors import ConfigError, SimulationDiverged
from petic_env.nonlinearity import Nonlinearity
from petic_env.scenario import ControllerConfig, Follower, Leader, Scenario
from petic_env.scenarios import BUILTIN_SCENARIOS, load_scenario
from petic_env.simulate import ENGINES, ClosedLoop, SimulationResult, simulate

register_envs()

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
    "env",
    "load_scenario",
    "parallel_env",
    "register_envs",
    "simulate",
]
