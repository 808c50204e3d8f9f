"""RLlib multi-agent PPO (train/rllib_ppo.py) and its policies in train.evaluation.

The metrics env is tested in the default run; training, checkpoints, resume
and loading need Ray (``-m ray``) and take a few tiny iterations each.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from agents import make_reference_policy
from petic_env.envs import PeticGymEnv
from petic_env.envs.gym_view import view_config
from petic_env.errors import ConfigError
from train.evaluation import METRICS, evaluate_policy, policy_bound
from train.rllib_ppo import EPISODE_METRICS_KEY, PeticMetricsParallelEnv, eval_view

TINY = ["--horizon", "0.1", "--train-batch-size", "64", "--minibatch-size", "32", "--num-epochs", "1",
        "--hidden", "8", "8", "--num-env-runners", "0", "--checkpoint-every", "1"]


@pytest.mark.parametrize("coordination", ["independent", "synchronous"])
def test_metrics_env_equals_evaluate_policy(coordination):
    """The metrics logged in training are those of petic compare for the same seed and actions."""
    kw = {"horizon": 0.3, "team_reward": True}
    env = PeticMetricsParallelEnv(action_mode="trigger", coordination=coordination, **kw)
    policy = make_reference_policy("petm", env)
    obs, _ = env.reset(seed=123)
    while env.agents:
        obs, _, _, _, infos = env.step(policy.compute_action(obs))
    got = next(iter(infos.values()))[EPISODE_METRICS_KEY]
    assert set(got) == set(METRICS)
    view = eval_view("trigger", coordination)
    ref_policy = make_reference_policy("petm", PeticGymEnv(view, **kw))
    # the bound of a learned policy (the metrics env does not know the policy), not the PETM's own certificate
    ref = evaluate_policy(ref_policy, view, kw, [123], bound=policy_bound(view_config(view, kw), None, "learned"))
    for m in METRICS:
        np.testing.assert_allclose(got[m], ref[m][0], rtol=1e-12, equal_nan=True, err_msg=m)


def test_eval_view():
    assert eval_view("trigger", "independent") == "agent_trigger"
    assert eval_view("trigger", "synchronous") == "trigger"
    assert eval_view("threshold", "independent") == "threshold"


# ---------------------------------------------------------------------- with Ray
@pytest.fixture(scope="module")
def ray_local():
    pytest.importorskip("ray")
    pytest.importorskip("ray.rllib")
    from petic_env.distributed import init_ray

    return init_ray(None, num_cpus=2)


@pytest.mark.ray
def test_per_kind_train_checkpoint_resume_evaluate(ray_local, tmp_path, capsys):
    from train import rllib_ppo
    from train.rllib_policy import load_rllib_policy

    base = [*TINY, "--run-dir", str(tmp_path), "--seed", "3", "--keep-checkpoints", "0"]
    assert rllib_ppo.main([*base, "--iterations", "2"]) == 0
    run = tmp_path / "rllib_ppo_trigger_per-kind_uav_ugv_s3"  # the seed is in the run name
    out = capsys.readouterr().out
    assert "iter    1" in out and "iter    2" in out and "|y(T)|^2" in out
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["iter_000001", "iter_000002"]
    recs = [json.loads(line) for line in (run / "progress.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in recs] == [1, 2]
    for m in ("final_sq", "sq_integral", "updates", "messages", "energy", "return"):
        assert m in recs[-1], m
    assert {"return_uav", "return_ugv"} <= set(recs[-1])  # one module per agent kind

    # resume trains on from the latest checkpoint
    assert rllib_ppo.main([*base, "--iterations", "3", "--resume"]) == 0
    out = capsys.readouterr().out
    assert "resuming from" in out and "iteration 2 done" in out and "iter    3" in out and "iter    1 " not in out
    recs = [json.loads(line) for line in (run / "progress.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in recs] == [1, 2, 3]
    # resuming with other arguments is refused
    assert rllib_ppo.main([*base, "--iterations", "4", "--resume", "--learning-rate", "0.1"]) == 2  # usage error
    err = capsys.readouterr().err
    assert "learning_rate: differs from the run being resumed" in err and "Traceback" not in err

    # the trained policies in train.evaluation, next to an analytic one
    policy = load_rllib_policy(run)
    assert policy.view == "agent_trigger" and sorted(policy.modules) == ["uav", "ugv"]
    assert policy.spec["iteration"] == 3
    env_kwargs = {"horizon": 0.1}
    core_state = PeticGymEnv("agent_trigger", **env_kwargs)
    state, _ = core_state.reset(seed=0)
    act = policy.compute_action(np.stack([state, state]))
    assert act.shape == (2, 4) and act.dtype == np.int8 and np.array_equal(act[0], act[1])
    res = evaluate_policy(policy, policy.view, env_kwargs, seeds=[0, 1, 2])
    assert set(METRICS) <= set(res) and all(res[m].shape == (3,) for m in METRICS)
    again = evaluate_policy(load_rllib_policy(run / "checkpoints" / "iter_000003"), "agent_trigger", env_kwargs,
                            seeds=[0, 1, 2])
    for m in METRICS:  # deterministic actions: same numbers
        np.testing.assert_array_equal(res[m], again[m])
    # dict observations of the ParallelEnv
    env = PeticMetricsParallelEnv(horizon=0.1)
    obs, _ = env.reset(seed=0)
    acts = policy.compute_action(obs)
    assert set(acts) == set(env.agents) and all(a in (0, 1) for a in acts.values())

    # petic evaluate and petic compare take the RLlib run next to SB3 and analytic policies
    from petic_env.cli import main as petic
    from train import compare

    assert petic(["evaluate", "--policy", str(run), "--episodes", "3", "--horizon", "0.1"]) == 0
    cmp_out = tmp_path / "cmp"
    assert compare.main(["--learn-views", "none", "--no-shared", "--extra-runs", str(run), "--eval-episodes", "3",
                         "--psi2-sweep", "1.0", "--period-sweep", "1", "--horizon", "0.1", "--no-progress",
                         "--out", str(cmp_out)]) == 0
    table = (cmp_out / "summary.md").read_text()
    # an RLlib policy acts deterministically: one row, its mode
    assert "| rllib_ppo_trigger_per-kind_uav_ugv_s3 (mode) | RLlib PPO |" in table and "| no control |" in table
    assert "rllib_ppo_trigger_per-kind_uav_ugv_s3 (sampled)" not in table


@pytest.mark.ray
def test_shared_threshold_policy_on_an_env_runner(ray_local, tmp_path):
    from train import rllib_ppo
    from train.rllib_policy import load_rllib_policy

    args = [*TINY, "--run-dir", str(tmp_path), "--action-mode", "threshold", "--policies", "shared",
            "--num-env-runners", "1", "--iterations", "1", "--eval-episodes", "2"]
    assert rllib_ppo.main(args) == 0
    policy = load_rllib_policy(tmp_path / "rllib_ppo_threshold_shared_uav_ugv_s1")
    assert policy.view == "threshold" and list(policy.modules) == ["shared"]
    res = evaluate_policy(policy, "threshold", {"horizon": 0.1}, seeds=[5, 6])
    assert res["final_sq"].shape == (2,)
    env = PeticGymEnv("threshold", horizon=0.1)
    state, _ = env.reset(seed=0)
    act = policy.compute_action(state[None])
    assert act.shape == (1, 4) and act.dtype == np.float32
    lo, hi = env.config.psi_bounds
    assert np.all((act >= lo) & (act <= hi))


@pytest.mark.ray
def test_load_rejects_other_folders(ray_local, tmp_path):
    from train.rllib_policy import load_rllib_policy

    with pytest.raises(ConfigError, match="checkpoint"):
        load_rllib_policy(tmp_path)
