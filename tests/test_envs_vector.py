"""Batched vector env and its SB3 adapter: equal to B single envs on the same seeds."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest

import petic_env  # noqa: F401
from petic_env.envs import PeticVectorEnv, make_sb3_vec_env
from petic_env.errors import ConfigError


def _actions(view, rng, B):
    if view == "trigger":
        return rng.integers(0, 2, B)
    if view == "agent_trigger":
        return rng.integers(0, 2, (B, 4)).astype(np.int8)
    if view == "threshold":
        return rng.uniform(1.0, 2.0, (B, 4)).astype(np.float32)
    return rng.uniform(-1.0, 1.0, (B, 4)).astype(np.float32)


@pytest.mark.parametrize("view", ["trigger", "agent_trigger", "threshold", "gain"])
def test_vector_equals_single_envs_across_autoreset(view):
    B, horizon = 3, 0.5  # 0.5 s at Delta = 0.09: 5 steps per episode, so autoreset happens
    venv = PeticVectorEnv(B, view, controller="petic-delay", horizon=horizon)
    singles = [petic_env.envs.PeticGymEnv(view, controller="petic-delay", horizon=horizon) for _ in range(B)]
    obs, _ = venv.reset(seed=10)
    ref = np.stack([e.reset(seed=10 + b)[0] for b, e in enumerate(singles)])
    np.testing.assert_array_equal(obs, ref)
    rng = np.random.default_rng(0)
    resets = 0
    for _ in range(13):
        act = _actions(view, rng, B)
        obs, rew, term, trunc, info = venv.step(act)
        for b, e in enumerate(singles):
            o, r, te, tr, _ = e.step(act[b])
            assert r == pytest.approx(rew[b], rel=1e-12, abs=1e-12)
            assert (te, tr) == (term[b], trunc[b])
            if tr:
                np.testing.assert_array_equal(info["final_obs"][b], o)
                o, _ = e.reset()
                resets += 1
            np.testing.assert_array_equal(obs[b], o)
    assert resets >= B * 2


def test_vector_spaces_and_gym_make_vec():
    venv = gym.make_vec("petic_env/PETIC-Delay-Trigger-v0", num_envs=4, vectorization_mode="vector_entry_point")
    assert isinstance(venv.unwrapped, PeticVectorEnv)
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (4, 65) and venv.observation_space.contains(obs)
    obs, *_ = venv.step(venv.action_space.sample())
    assert venv.observation_space.contains(obs)


def test_vector_bad_input():
    with pytest.raises(ConfigError, match="num_envs"):
        PeticVectorEnv(0)
    venv = PeticVectorEnv(2, "threshold", controller="petic-delay")
    venv.reset(seed=0)
    with pytest.raises(ConfigError, match="shape"):
        venv.step(np.ones((3, 4)))
    with pytest.raises(ConfigError, match="NaN"):
        venv.step(np.full((2, 4), np.nan))
    with pytest.raises(ConfigError, match="seed"):
        venv.reset(seed=[1, 2, 3])


@pytest.mark.parametrize("backend", ["numba", "numpy"])  # the compiled step's arrays, or the numpy path's dict
def test_sb3_vec_env_adapter(backend):
    from stable_baselines3.common.vec_env.util import obs_space_info  # noqa: F401 (SB3 importable)

    venv = make_sb3_vec_env(3, "trigger", controller="petic-delay", horizon=0.3, backend=backend)
    assert (venv.venv.core.kernel is None) == (backend == "numpy")
    venv.seed(4)
    obs = venv.reset()
    ref = petic_env.envs.PeticGymEnv("trigger", controller="petic-delay", horizon=0.3, backend=backend)
    np.testing.assert_array_equal(obs[1], ref.reset(seed=5)[0])
    dones_seen = 0
    held, copies = [], []  # what a step returned, and a copy of it then: later steps must not change it
    for k in range(7):
        fire = int(k % 3 != 1)  # env 1 skips some instants: its update count differs from its messages
        obs, rew, dones, infos = venv.step(np.array([1, fire, 1], dtype=np.int64))
        held.append((obs, rew, dones, infos))
        copies.append(copy.deepcopy((obs, rew, dones, infos)))
        assert rew.shape == (3,) and rew.dtype == np.float32 and dones.shape == (3,) and len(infos) == 3
        r_obs, r_rew, _, r_trunc, r_info = ref.step(fire)  # env 1 against a single env of the same seed
        assert rew[1] == np.float32(r_rew) and dones[1] == r_trunc
        if r_trunc:
            np.testing.assert_array_equal(infos[1]["terminal_observation"], r_obs)
            assert infos[1]["updates"] == int(r_info["updates"].sum())
            r_obs, _ = ref.reset()  # unseeded: the stream goes on, as in the vector env's autoreset
        np.testing.assert_array_equal(obs[1], r_obs)
        for b in np.flatnonzero(dones):
            assert "terminal_observation" in infos[b] and infos[b]["TimeLimit.truncated"]
            dones_seen += 1
    assert dones_seen == 6  # 3 steps per episode (0.3 s at 0.09 s), 7 steps, 3 envs
    for (obs, rew, dones, infos), (c_obs, c_rew, c_dones, c_infos) in zip(held, copies, strict=True):
        np.testing.assert_array_equal(obs, c_obs)
        np.testing.assert_array_equal(rew, c_rew)
        np.testing.assert_array_equal(dones, c_dones)
        for info, c_info in zip(infos, c_infos, strict=True):
            assert info.keys() == c_info.keys()
            for key in info:
                np.testing.assert_array_equal(info[key], c_info[key])
    for bad in (np.array([0, 2, 1]), np.array([0.0, np.nan, 1.0]), np.ones(4, dtype=np.int64)):
        with pytest.raises(ConfigError, match="action"):
            venv.step(bad)


def test_sb3_ppo_learns_on_vec_env_smoke():
    from stable_baselines3 import PPO

    venv = make_sb3_vec_env(4, "trigger", controller="petic-delay", horizon=0.9)
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=64)
    action, _ = model.predict(venv.reset(), deterministic=True)
    assert action.shape == (4,)
