"""BenchMARL (the ``[benchmarl]`` extra, its own environment): the PETIC task under BenchMARL's own algorithms."""

from __future__ import annotations

import pytest

pytest.importorskip("benchmarl")

from benchmarl.algorithms import IppoConfig, MaddpgConfig, MappoConfig, QmixConfig  # noqa: E402
from benchmarl.experiment import Experiment, ExperimentConfig  # noqa: E402
from benchmarl.models.mlp import MlpConfig  # noqa: E402

from petic_env.integrations.benchmarl import DEFAULT_CONFIG, PeticTask  # noqa: E402


def _tiny(tmp_path) -> ExperimentConfig:  # noqa: ANN001
    cfg = ExperimentConfig.get_from_yaml()
    cfg.loggers, cfg.evaluation, cfg.render, cfg.create_json = [], False, False, False
    cfg.max_n_frames = 400
    cfg.on_policy_collected_frames_per_batch, cfg.on_policy_n_envs_per_worker = 200, 2
    cfg.on_policy_n_minibatch_iters, cfg.on_policy_minibatch_size = 1, 100
    cfg.off_policy_collected_frames_per_batch, cfg.off_policy_n_envs_per_worker = 200, 2
    cfg.off_policy_n_optimizer_steps, cfg.off_policy_train_batch_size, cfg.off_policy_memory_size = 2, 32, 1000
    cfg.save_folder, cfg.checkpoint_at_end = str(tmp_path), False
    return cfg


@pytest.mark.parametrize("algorithm,task", [(MappoConfig, "TRIGGER"), (QmixConfig, "TRIGGER"),
                                            (MaddpgConfig, "THRESHOLD"), (IppoConfig, "GAIN")])
def test_benchmarl_runs_the_task(algorithm, task, tmp_path):
    t = PeticTask[task].get_task({"controller": "petic-delay", "horizon": 1.0, "infos": "lean"})
    model = MlpConfig.get_from_yaml()
    exp = Experiment(task=t, algorithm_config=algorithm.get_from_yaml(), model_config=model,
                     critic_model_config=model, seed=0, config=_tiny(tmp_path))
    exp.run()
    assert exp.total_frames == 400 and exp.n_iters_performed == 2
    assert exp.task.max_steps(None) == 11  # 1 s at Delta = 0.09


def test_default_task_config():
    task = PeticTask.TRIGGER.get_from_yaml()
    assert task.config == DEFAULT_CONFIG and task.supports_discrete_actions() and task.has_state()
    assert PeticTask.GAIN.get_from_yaml().supports_continuous_actions()
    assert task.max_steps(None) == 555
