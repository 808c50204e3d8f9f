"""skrl's IPPO / MAPPO as learned methods of the suite (train/skrl_marl.py, ``ippo-threshold`` / ``mappo-threshold``).

In the default run (not ``slow``): every training run is a few hundred env steps of the paper's task (about a
second each).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("skrl")

from petic_env.errors import ConfigError  # noqa: E402
from train import skrl_marl, suite  # noqa: E402
from train.common import load_policy, run_finished, run_info, symlog, to_box  # noqa: E402

TINY = dict(task="paper", rollouts=64, checkpoint_freq=128, hidden=16, learning_epochs=2, mini_batches=2,
            progress=False, resume=True)


def _params(path: Path) -> dict:
    import torch

    data = torch.load(path, map_location="cpu", weights_only=False)
    return {(a, m, k): v.clone() for a, mods in data.items() for m, sd in mods.items() if m != "optimizer"
            for k, v in sd.items() if torch.is_tensor(v)}


def _states(n: int, seed: int = 0) -> np.ndarray:
    """Centralised states of the paper's threshold view (4 followers x 16 observations + t/T), of all scales."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 4 * 16 + 1)) * 10.0 ** rng.integers(-3, 6, size=(n, 1))
    return x.astype(np.float32)


@pytest.mark.parametrize("algorithm", ["ippo", "mappo"])
def test_tiny_run_writes_resumes_and_loads(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, algorithm: str) -> None:
    a = skrl_marl.Args(algorithm=algorithm, total_timesteps=300, run_dir=str(tmp_path), run_name="r", seed=3, **TINY)
    run = skrl_marl.train(a)
    info = json.loads((run / "run.json").read_text())
    assert info["kind"] == "skrl" and info["algorithm"] == algorithm and info["view"] == "threshold"
    assert info["num_agents"] == 4 and info["obs_dim"] == 16 and info["agents"] == ["uav_0", "uav_1", "ugv_0", "ugv_1"]
    assert info["action_rescale"] == {"low": [1.0] * 4, "high": [2.0] * 4} and info["obs_transform"] == "symlog"
    assert info["args"]["seed"] == 3 and info["env_kwargs"]["team_reward"] is True
    run_info(run)  # load_policy's checks pass
    ckpts = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert ckpts == ["agent_128_steps.pt", "agent_256_steps.pt", "agent_300_steps.pt"]
    assert run_finished(run) and (run / "learning_curve.csv").is_file()
    before = _params(run / "agent.pt")
    assert {m for _, m, _ in before} == ({"policy", "value", "value_preprocessor"})

    # the same command again: resumes from the 300-step checkpoint and trains nothing
    from skrl.trainers.torch import SequentialTrainer

    def refuse(self: object) -> None:
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(SequentialTrainer, "train", refuse)
    mtime = (run / "checkpoints" / "agent_300_steps.pt").stat().st_mtime_ns
    skrl_marl.train(a)
    after = _params(run / "agent.pt")
    assert before.keys() == after.keys() and all(np.array_equal(before[k], after[k]) for k in before)
    assert (run / "checkpoints" / "agent_300_steps.pt").stat().st_mtime_ns == mtime

    # the deployed policy: each follower's Gaussian mean, mapped onto [1, 2] and clipped there
    pol = load_policy(run, deterministic=True)
    x = _states(64)
    act = pol.compute_action(x)
    assert act.shape == (64, 4) and act.dtype == np.float32 and np.all(np.isfinite(act))
    assert np.all((act >= 1.0) & (act <= 2.0))
    assert np.array_equal(act, pol.compute_action(x.copy()))
    import torch

    for k, agent in enumerate(pol.agents):
        mean = pol.policies[agent].net(torch.as_tensor(symlog(x[:, 16 * k:16 * (k + 1)]))).detach().numpy()
        np.testing.assert_allclose(act[:, k], to_box(mean, 1.0, 2.0)[:, 0], rtol=0, atol=1e-6)
    one = pol.compute_action({"ugv_1": x[0, 48:64]})
    assert one.keys() == {"ugv_1"} and one["ugv_1"].shape == (1,) and one["ugv_1"][0] == act[0, 3]
    with pytest.raises(ConfigError, match="centralised state of 65"):
        pol.compute_action(x[:, :64])
    # stochastic: seeded samples, inside the box, not the mean
    sto = load_policy(run, deterministic=False)
    sto.seed(1)
    s1 = sto.compute_action(x)
    sto.seed(1)
    assert np.array_equal(s1, sto.compute_action(x)) and not np.array_equal(s1, act)
    assert np.all((s1 >= 1.0) & (s1 <= 2.0))


def test_resumed_run_equals_the_uninterrupted_one(tmp_path: Path) -> None:
    """Stopped after the first 128-step segment and resumed, a run ends with the uninterrupted run's parameters
    (every segment is seeded by (seed, segment) and ends with an update, and the optimizer state is restored)."""
    whole = skrl_marl.train(skrl_marl.Args(algorithm="ippo", total_timesteps=256, run_dir=str(tmp_path),
                                           run_name="whole", **TINY))
    skrl_marl.train(skrl_marl.Args(algorithm="ippo", total_timesteps=128, run_dir=str(tmp_path), run_name="cut",
                                   **TINY))
    cut = skrl_marl.train(skrl_marl.Args(algorithm="ippo", total_timesteps=256, run_dir=str(tmp_path),
                                         run_name="cut", **TINY))
    a, b = _params(whole / "agent.pt"), _params(cut / "agent.pt")
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    first = _params(cut / "checkpoints" / "agent_128_steps.pt")
    assert not all(np.array_equal(first[k], b[k]) for k in b)  # the second segment did train


@pytest.mark.parametrize("kwargs, field", [({"algorithm": "qmix"}, "algorithm"), ({"action_mode": "trigger"},
                                           "action_mode"), ({"task": "nosuch"}, "task"), ({"rollouts": 1}, "rollouts"),
                                           ({"gamma": 0.0}, "gamma"), ({"run_name": "a/b"}, "run_name")])
def test_bad_arguments_name_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError) as err:
        skrl_marl.Args(**kwargs)
    assert err.value.field == field


def test_suite_methods_and_job(tmp_path: Path) -> None:
    assert {"ippo-threshold", "mappo-threshold"} <= set(suite.METHODS)
    assert not {"ippo-threshold", "mappo-threshold"} & set(suite.DEFAULT_METHODS)
    args = suite.Args(methods=("ippo-threshold", "mappo-threshold"), tasks="paper", transfer="", seeds=(4,),
                      lambdas=(0.4,), total_timesteps=64, n_steps=16, out=str(tmp_path / "suite"))
    for method, algorithm in (("ippo-threshold", "ippo"), ("mappo-threshold", "mappo")):
        script, job = suite.training_job(args, method, "paper", 0.4, 4)
        assert script == "skrl_marl" and isinstance(job, skrl_marl.Args)
        assert job.algorithm == algorithm and job.action_mode == "threshold" and job.task == "paper"
        assert job.total_timesteps == args.total_timesteps and job.rollouts == args.n_steps  # ppo-threshold's budget
        assert job.gamma == args.gamma and job.learning_rate == args.learning_rate and job.seed == 4
        assert job.tracking_weight == 1.0 and job.communication_weight == pytest.approx(0.1)  # lambda / N
        assert job.resume and job.run_name == suite.run_name(method, "paper", 0.4, 4)
    ppo_job = suite.training_job(args, "ppo-threshold", "paper", 0.4, 4)[1]
    assert ppo_job.total_timesteps == job.total_timesteps
    # the suite's own training and evaluation of one run (2 test episodes)
    run = Path(suite._train_job(suite.training_job(args, "mappo-threshold", "paper", 0.4, 4)))
    assert run == tmp_path / "suite" / "runs" / "mappo-threshold_paper_lam0.4_s4" and run_finished(run)
    row = suite.evaluate_run(args, "mappo-threshold", "paper", 0.4, 4, run, [10_001, 10_002])
    assert row["method"] == "mappo-threshold" and row["episodes"] == 2
    assert np.isfinite(row["messages_per_follower_per_s"]["mean"]) and np.isfinite(row["sq_integral"]["mean"])
