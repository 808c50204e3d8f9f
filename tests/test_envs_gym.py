"""Registered Gymnasium views: checkers, fresh-interpreter make, spaces, semantics."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import petic_env  # noqa: F401  (registers the ids)
from petic_env.envs import GYM_IDS
from petic_env.errors import ConfigError


@pytest.mark.parametrize("env_id", sorted(GYM_IDS))
def test_checkers(env_id):
    env = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # advisory: unbounded obs / non-normalised Box
        check_env(env.unwrapped, skip_render_check=True)
        sb3_check_env(env.unwrapped, warn=False)


def test_make_from_fresh_interpreter():
    code = ("import gymnasium as gym; e = gym.make('petic_env:petic_env/PETIC-Trigger-v0'); "
            "o, _ = e.reset(seed=0); print(o.shape[0])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == str(4 * 16 + 1)


def test_readme_lists_every_id():
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    for env_id in GYM_IDS:
        assert env_id in readme


def test_trigger_view_fires_everyone_and_reward_is_team_sum():
    env = gym.make("petic_env/PETIC-Delay-Trigger-v0", communication_weight=1.0, tracking_weight=0.0)
    env.reset(seed=0)
    _, reward, term, trunc, info = env.step(1)
    assert info["fired"].all()
    assert reward == pytest.approx(-info["step_messages"].sum())
    assert not term and not trunc


def test_agent_trigger_view():
    env = gym.make("petic_env/PETIC-AgentTrigger-v0", controller="petic-delay")
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([1, 0, 0, 1], dtype=np.int8))
    np.testing.assert_array_equal(info["fired"], [True, False, False, True])


def test_gain_view_uses_action_gains():
    """Gain 0 for everyone: the PETM still fires, but the impulse is zero."""
    env = gym.make("petic_env/PETIC-Gain-v0", controller="petic-delay")
    env.reset(seed=0)
    core = env.unwrapped.core
    jumps = []
    for _ in range(30):
        _, _, _, _, info = env.step(np.zeros(4, np.float32))
        if info["fired"].any():
            jumps.append(core.loop.S.copy())
    assert jumps, "the PETM never fired"
    # with the reset form (15) and k = 0 the followers' errors are set to exactly 0
    env2 = gym.make("petic_env/PETIC-Gain-v0", controller="petic-delay")
    env2.reset(seed=0)
    for _ in range(30):
        _, _, _, _, info = env2.step(np.zeros(4, np.float32))
        if info["fired"].any():
            z_after = env2.unwrapped.core.loop.z[0]
            break
    # the state integrated one period after the zero reset stays exactly zero (multiplicative noise)
    np.testing.assert_array_equal(z_after, 0.0)


def test_view_rejects_mode_override_and_typos():
    with pytest.raises(ConfigError, match="action_mode"):
        gym.make("petic_env/PETIC-Trigger-v0", action_mode="gain")
    with pytest.raises(ConfigError, match="horizn: unexpected keyword argument 'horizn' .did you mean 'horizon'"):
        gym.make("petic_env/PETIC-Trigger-v0", horizn=3.0)


def test_same_seed_same_episode():
    def run(seed):
        env = gym.make("petic_env/PETIC-Delay-Threshold-v0")
        obs, _ = env.reset(seed=seed)
        traj = [obs]
        rng = np.random.default_rng(5)
        for _ in range(20):
            obs, *_ = env.step(rng.uniform(1.0, 2.0, 4).astype(np.float32))
            traj.append(obs)
        return np.stack(traj)

    np.testing.assert_array_equal(run(11), run(11))
    assert not np.array_equal(run(11), run(12))


def test_render_rgb_array():
    env = gym.make("petic_env/PETIC-Delay-Trigger-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape[2] == 3 and frame.dtype == np.uint8
