"""A BenchMARL task for the PETIC ParallelEnv, so ``benchmarl`` runs it with its own algorithms and configs.

.. code-block:: python

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig
    from petic_env.integrations.benchmarl import PeticTask

    config = ExperimentConfig.get_from_yaml()
    config.loggers = ["csv"]  # BenchMARL's default, ["csv", "wandb"], needs wandb (not installed by BenchMARL)
    experiment = Experiment(task=PeticTask.TRIGGER.get_from_yaml(), algorithm_config=MappoConfig.get_from_yaml(),
                            model_config=MlpConfig.get_from_yaml(), critic_model_config=MlpConfig.get_from_yaml(),
                            seed=0, config=config)
    experiment.run()  # BenchMARL's default budget, 3M frames; docs/integrations.md has a smoke-test one

Tasks: ``TRIGGER`` (discrete: MAPPO, IPPO, QMIX, VDN, IQL, MASAC...), ``THRESHOLD`` and ``GAIN``
(continuous: MAPPO, IPPO, MADDPG, IDDPG, MASAC...). The env is wrapped by TorchRL's
``PettingZooWrapper`` with its default grouping (``uav`` and ``ugv``) and the global state
(``return_state=True``, for centralised critics and QMIX's mixer). ``get_task(config)`` takes the
arguments of :class:`~petic_env.envs.core.EnvConfig` (``action_mode`` is set by the task); the default
configuration (:data:`DEFAULT_CONFIG`, also what ``get_from_yaml()`` without a path gives) uses lean
infos. Needs the ``[benchmarl]`` extra (BenchMARL 1.5.2 pins TorchRL 0.11.1: its own environment).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

from benchmarl.environments.common import Task, _read_yaml_config
from benchmarl.environments.pettingzoo.common import PettingZooClass
from torchrl.envs import EnvBase, PettingZooWrapper

__all__ = ["DEFAULT_CONFIG", "PeticTask", "PeticTaskClass"]

#: the task configuration when none is given: the paper's example, lean infos
DEFAULT_CONFIG: dict[str, Any] = {"scenario": "uav_ugv", "infos": "lean"}

_MODES = {"TRIGGER": "trigger", "THRESHOLD": "threshold", "GAIN": "gain"}


class PeticTaskClass(PettingZooClass):
    """The PETIC env as a BenchMARL task (specs as BenchMARL's PettingZoo tasks: observation, state, info)."""

    def _env_config(self) -> dict[str, Any]:
        config = copy.deepcopy(self.config)
        config["action_mode"] = _MODES[self.name]
        return config

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None,
                    device: Any) -> Callable[[], EnvBase]:
        from petic_env.envs import parallel_env

        config = self._env_config()
        return lambda: PettingZooWrapper(env=parallel_env(**config), categorical_actions=True, device=device,
                                         seed=seed, return_state=True)

    def supports_continuous_actions(self) -> bool:
        return self.name in ("THRESHOLD", "GAIN")

    def supports_discrete_actions(self) -> bool:
        return self.name == "TRIGGER"

    def has_state(self) -> bool:
        return True

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        from petic_env.envs.core import EnvConfig

        return EnvConfig.from_kwargs(self._env_config()).episode_steps

    @staticmethod
    def env_name() -> str:
        return "petic"


class PeticTask(Task):
    """The PETIC tasks, one per action mode."""

    TRIGGER = None
    THRESHOLD = None
    GAIN = None

    @staticmethod
    def associated_class() -> type[PeticTaskClass]:
        return PeticTaskClass

    def get_from_yaml(self, path: str | None = None) -> PeticTaskClass:
        """The task with the configuration of the YAML file at ``path`` (keys of ``EnvConfig``), or
        :data:`DEFAULT_CONFIG` (BenchMARL's own task folder holds no PETIC files)."""
        config = dict(DEFAULT_CONFIG) if path is None else _read_yaml_config(path)
        return self.get_task(config=config)
