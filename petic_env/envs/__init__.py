"""RL environments: PettingZoo parallel/AEC env, Gymnasium views and batched vector envs.

Importing this package registers the Gymnasium ids of :data:`GYM_IDS` (:func:`register_envs`); :mod:`petic_env`
imports it once Gymnasium is imported, so ``petic simulate`` never imports it.
"""

from petic_env.envs.core import ACTION_MODES, EnvConfig, PeticCore, default_preset
from petic_env.envs.gym_view import GYM_VIEWS, PeticGymEnv
from petic_env.envs.parallel import PeticParallelEnv, env, parallel_env
from petic_env.envs.registration import GYM_IDS, TASK_IDS, register_envs
from petic_env.envs.vector import PeticVectorEnv, make_sb3_vec_env

__all__ = [
    "ACTION_MODES",
    "GYM_IDS",
    "TASK_IDS",
    "GYM_VIEWS",
    "EnvConfig",
    "PeticCore",
    "PeticGymEnv",
    "PeticParallelEnv",
    "PeticVectorEnv",
    "default_preset",
    "env",
    "make_sb3_vec_env",
    "parallel_env",
    "register_envs",
]

register_envs()  # last: what `import petic_env` + `gymnasium.make("petic_env/...")` relies on
