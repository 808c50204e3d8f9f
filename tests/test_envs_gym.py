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


# ---------------------------------------------------------------------- client conventions (issue #18)
@pytest.mark.parametrize("env_id", sorted(GYM_IDS))
def test_max_episode_steps_is_the_envs_own_length(env_id):
    """spec.max_episode_steps is set and the TimeLimit that gym.make adds truncates at the env's own last step."""
    steps = gym.spec(env_id).max_episode_steps
    env = gym.make(env_id)
    assert steps == env.unwrapped.core.n_instants == env.spec.max_episode_steps
    if steps > 100:
        return  # the 555-step ids: the length check above; a full episode runs for the 55-step ones
    env.reset(seed=0)
    n, trunc = 0, False
    act = env.action_space.sample()
    while not trunc:
        _, _, _, trunc, _ = env.step(act)
        n += 1
        assert trunc == (n == steps) == env.unwrapped._done  # the env itself ends there too


def test_gymnasium_bound_based_wrappers_see_an_unbounded_space():
    from gymnasium.wrappers import DtypeObservation, NormalizeObservation, RescaleObservation

    env = gym.make("petic_env/PETIC-Delay-Trigger-v0")
    space = env.observation_space
    assert np.all(space.low == -np.inf) and np.all(space.high == np.inf) and not space.is_bounded("both")
    with pytest.raises((ValueError, AssertionError)):  # ValueError "unbounded" from gymnasium 1.3, an assert in 1.2
        RescaleObservation(env, -1.0, 1.0)  # refused, instead of squashing observations to ~1e-29
    space.seed(0)
    draws = np.stack([space.sample() for _ in range(200)])
    assert np.abs(draws).max() < 10  # standard normals, not values near 4e29
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # float16 precision notice
        half = DtypeObservation(gym.make("petic_env/PETIC-Delay-Trigger-v0"), np.float16)
    obs, _ = half.reset(seed=0)
    assert obs.dtype == np.float16 and half.observation_space.contains(obs)
    norm = NormalizeObservation(gym.make("petic_env/PETIC-Delay-Trigger-v0"))
    norm.reset(seed=0)
    for _ in range(20):
        obs, *_ = norm.step(1)
    assert np.all(np.isfinite(obs))


@pytest.mark.parametrize("team_reward", [True, False])
@pytest.mark.parametrize("infos", ["full", "lean", "none"])
def test_info_keys_same_at_reset_and_step_no_none(team_reward, infos):
    env = gym.make("petic_env/PETIC-Delay-Threshold-v0", team_reward=team_reward, infos=infos)
    _, info0 = env.reset(seed=0)
    if infos != "full":
        assert set(info0) == ({"diverged"} if infos == "lean" else set())
    else:
        assert ("agent_rewards" in info0) == (not team_reward)
    for _ in range(3):
        _, reward, _, _, info = env.step(np.full(4, 1.5, np.float32))
        assert set(info) == set(info0)
        for key, value in info.items():
            assert value is not None and np.asarray(value).dtype.kind in "biuf", key
            assert np.asarray(value).shape == np.asarray(info0[key]).shape, key
        if not team_reward and infos == "full":
            assert reward == pytest.approx(info["agent_rewards"].sum())


def test_observations_are_fresh_arrays():
    a, b = gym.make("petic_env/PETIC-Delay-Trigger-v0"), gym.make("petic_env/PETIC-Delay-Trigger-v0")
    oa, _ = a.reset(seed=1)
    b.reset(seed=1)
    oa[:] = 7.0
    for _ in range(5):
        sa, sb = a.step(1), b.step(1)
        assert not np.shares_memory(sa[0], a.unwrapped.core.global_state())
        sa[0][:] = 0.0
        assert sa[1] == sb[1]
    np.testing.assert_array_equal(a.step(0)[0], b.step(0)[0])


@pytest.mark.parametrize("env_id,action,match", [
    ("petic_env/PETIC-Threshold-v0", np.full(3, 1.5), r"^action: expected numbers in \[1.0, 2.0\] of shape \(4,\), "
                                                      r"got shape \(3,\)$"),
    ("petic_env/PETIC-AgentTrigger-v0", [2, 0, 0, 0], r"^action: out of range: expected 0 or 1 per follower, "
                                                      r"shape \(4,\) \(MultiBinary\(4\)\), got \[2, 0, 0, 0\]$"),
    ("petic_env/PETIC-Trigger-v0", None, r"^action: expected a scalar 0 or 1 \(Discrete\(2\)\), got None$"),
    ("petic_env/PETIC-Trigger-v0", "fire", r"got 'fire'$"),
    ("petic_env/PETIC-Trigger-v0", [1, 1], r"got shape \(2,\)$"),
    ("petic_env/PETIC-Gain-v0", [0.0, [1.0]], r"^action: expected numbers in \[-5.0, 5.0\]"),
    ("petic_env/PETIC-Gain-v0", [0.0, 9.0, 0.0, np.nan], r"^action: NaN or inf: .*got \[0.0, 9.0, 0.0, nan\]$"),
])
def test_action_errors_name_what_was_passed(env_id, action, match):
    env = gym.make(env_id, controller="petic-delay")
    env.reset(seed=0)
    state = env.unwrapped.core.global_state().copy()
    with pytest.raises(ConfigError, match=match):
        env.unwrapped.step(action)
    np.testing.assert_array_equal(env.unwrapped.core.global_state(), state)


def test_action_clipping_on_the_box_views():
    clip = gym.make("petic_env/PETIC-Delay-Threshold-v0")  # clipping is the default of the Box views
    plain = gym.make("petic_env/PETIC-Delay-Threshold-v0", action_clipping=False)
    clip.reset(seed=3)
    plain.reset(seed=3)
    with pytest.raises(ConfigError, match="out of range"):
        plain.unwrapped.step(np.array([0.2, 2.7, 1.5, 1.5], np.float32))
    for _ in range(10):
        oc, rc, *_ = clip.step(np.array([0.2, 2.7, 1.5, -7.0], np.float32))
        op, rp, *_ = plain.step(np.array([1.0, 2.0, 1.5, 1.0], np.float32))
        assert rc == rp
        np.testing.assert_array_equal(oc, op)
    with pytest.raises(ConfigError, match="NaN"):
        clip.step(np.array([1.5, np.nan, 1.5, 1.5], np.float32))
    with pytest.raises(ConfigError, match=r"NaN or inf.*got \[1.5, 1.5, 1.5, -inf\]"):  # inf is not clipped
        clip.step(np.array([1.5, 1.5, 1.5, -np.inf], np.float32))


def test_unknown_argument_through_gym_make_is_a_type_error():
    """TorchRL's GymEnv passes frameskip= and drops it only on such a TypeError."""
    with pytest.raises(TypeError, match="unexpected keyword argument 'frameskip'") as info:
        gym.make("petic_env/PETIC-Trigger-v0", frameskip=4)
    assert isinstance(info.value, ConfigError) and "valid arguments" in str(info.value)


@pytest.mark.parametrize("env_id", ["petic_env/PETIC-Threshold-v0", "petic_env/PETIC-Gain-v0",
                                    "petic_env/PETIC-Impulse-v0", "petic_env/PETIC-Delay-Threshold-v0"])
def test_box_ids_clip_out_of_range_actions_by_default(env_id):
    """Clients that do not clip (skrl's Gaussian policies) step the registered Box ids without an error."""
    env = gym.make(env_id)
    env.reset(seed=0)
    low, high = env.action_space.low, env.action_space.high
    a = np.where(np.arange(low.size) % 2 == 0, low - 3.0, high + 3.0).astype(np.float32)
    ref = gym.make(env_id)
    ref.reset(seed=0)
    o, r, *_ = env.step(a)
    ro, rr, *_ = ref.step(np.clip(a, low, high))
    np.testing.assert_array_equal(o, ro)
    assert r == rr
    with pytest.raises(ConfigError, match=r"action: NaN or inf"):
        env.unwrapped.step(np.full(low.shape, np.nan, np.float32))


def test_gym_reset_options_are_checked():
    env = gym.make("petic_env/PETIC-Delay-Trigger-v0")
    env.reset(seed=0, options={})
    env.reset(seed=0, options={"reset_mask": np.ones(2, bool)})  # what SyncVectorEnv passes on: accepted
    with pytest.raises(ConfigError) as info:
        env.reset(options="garbage")
    assert info.value.field == "options"
    with pytest.raises(ConfigError) as info:
        env.reset(options={"horizon": 1.0})
    assert info.value.field == "options.horizon" and "reset_mask" in str(info.value)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_gym_view_diverging_step_gets_the_penalty(backend):
    from petic_env.laws.reward import DIVERGENCE_PENALTY, REWARD_BOUND

    env = gym.make("petic_env/PETIC-Trigger-v0", controller="petic", backend=backend)
    env.reset(seed=0)
    N, rewards, done = 4, [], False
    while not done:
        obs, r, term, trunc, info = env.step(1)
        rewards.append(r)
        assert np.isfinite(r) and abs(r) <= N * REWARD_BOUND and np.all(np.isfinite(obs))
        done = term or trunc
    assert info["diverged"] and rewards[-1] == N * DIVERGENCE_PENALTY


def test_gym_views_pick_synchronous_coordination_with_a_safe_mode():
    env = gym.make("petic_env/PETIC-AgentTrigger-v0", shield="petm")
    assert env.unwrapped.config.coordination == "synchronous"
    assert gym.make("petic_env/PETIC-AgentTrigger-v0").unwrapped.config.coordination == "independent"
