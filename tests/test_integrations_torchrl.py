"""TorchRL (the ``[torchrl]`` extra): PettingZooWrapper with uav/ugv groups, GymEnv on an id, GymWrapper over
the vector env; TorchRL's own ``check_env_specs`` and rollouts of a few hundred steps."""

from __future__ import annotations

import numpy as np
import pytest

torchrl = pytest.importorskip("torchrl")

from torchrl.envs.utils import check_env_specs  # noqa: E402

import petic_env as pe  # noqa: E402
from petic_env.integrations.torchrl import make_gym_env, make_parallel_env, make_vector_env  # noqa: E402

DELAY = "petic-delay"  # 55-step episodes


@pytest.mark.parametrize("infos", ["full", "lean", "none"])
def test_pettingzoo_wrapper_groups_state_and_rollout(infos):
    env = make_parallel_env(controller=DELAY, infos=infos, seed=0)
    assert env.group_map == {"uav": ["uav_0", "uav_1"], "ugv": ["ugv_0", "ugv_1"]}
    td = env.reset()  # what the wrapper gives is the wrapped env's observation and state
    inner = env._env
    assert isinstance(inner, pe.envs.PeticParallelEnv)
    np.testing.assert_array_equal(td["ugv", "observation"].numpy(), inner.core.observations()[0, 2:])
    np.testing.assert_array_equal(td["state"].numpy(), inner.state())
    check_env_specs(env)
    keys = set(env.observation_spec["uav", "info"].keys()) if ("uav", "info") in env.observation_spec.keys(True) \
        else set()
    assert keys == ({"diverged"} if infos == "lean" else set() if infos == "none" else
                    {"updates", "messages", "step_messages", "fired", "W", "energy", "weight", "t", "diverged"})
    roll = env.rollout(300, break_when_any_done=False)
    assert roll.batch_size == (300,) and roll["uav", "observation"].shape == (300, 2, 16)
    assert int(roll["next", "done"].sum()) == 300 // 55  # truncated at each episode's last step
    assert bool(roll["next", "truncated"].any()) and not bool(roll["next", "terminated"].any())
    assert np.isfinite(roll["next", "uav", "reward"].numpy()).all()


def test_gym_env_on_a_registered_id():
    env = make_gym_env("petic_env/PETIC-Delay-Trigger-v0")  # GymEnv tries frameskip= first (TypeError fallback)
    check_env_specs(env)
    roll = env.rollout(300, break_when_any_done=False)
    assert int(roll["next", "done"].sum()) == 300 // 55
    cont = make_gym_env("petic_env/PETIC-Delay-Threshold-v0", infos="lean")
    check_env_specs(cont)
    assert cont.rollout(120, break_when_any_done=False)["next", "observation"].shape == (120, 65)


def test_gym_wrapper_over_the_vector_env():
    env = make_vector_env(4, "threshold", controller=DELAY)
    check_env_specs(env)
    roll = env.rollout(200, break_when_any_done=False)
    assert roll.batch_size == (4, 200)
    assert int(roll["next", "done"].sum()) == 4 * (200 // 55)


def test_gym_wrapper_over_gymnasium_make_vec():
    """Gymnasium's own same-step SyncVectorEnv of the id (the None info made TorchRL fail on it)."""
    import gymnasium as gym
    from torchrl.envs import GymWrapper

    venv = gym.make_vec("petic_env/PETIC-Delay-Trigger-v0", num_envs=2, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}, team_reward=False)
    env = GymWrapper(venv)
    check_env_specs(env)
    roll = env.rollout(120, break_when_any_done=False)
    assert int(roll["next", "done"].sum()) == 2 * (120 // 55)
