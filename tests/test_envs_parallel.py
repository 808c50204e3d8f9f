"""PettingZoo parallel/AEC env: API suites, accounting, bad actions, equality with the simulator."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test

import petic_env as pe
from agents import make_reference_policy
from petic_env.errors import ConfigError

DELAY = "petic-delay"  # the printed preset that stays bounded


@pytest.mark.parametrize("mode", ["trigger", "threshold", "gain"])
def test_parallel_api(mode):
    parallel_api_test(pe.parallel_env(controller=DELAY, action_mode=mode), num_cycles=80)


@pytest.mark.parametrize("mode", ["trigger", "threshold"])
def test_parallel_seed(mode):
    parallel_seed_test(lambda: pe.parallel_env(controller=DELAY, action_mode=mode))


def test_aec_api():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        api_test(pe.env(controller=DELAY), num_cycles=40)


def test_agents_named_by_kind_and_spaces_shared():
    env = pe.parallel_env(controller=DELAY)
    assert env.possible_agents == ["uav_0", "uav_1", "ugv_0", "ugv_1"]
    spaces_ = {id(env.observation_space(a)) for a in env.possible_agents}
    assert len(spaces_) == 1  # one space object: parameter sharing across UAVs and UGVs
    assert env.observation_space("uav_0").shape == (2 * 6 + 4,)
    assert env.state_space.shape == (4 * 16 + 1,)
    obs, _ = env.reset(seed=0)
    assert env.state().shape == env.state_space.shape
    np.testing.assert_allclose(env.state()[:-1].reshape(4, 16), np.stack([obs[a] for a in env.agents]))


def _hand_counts(scenario, fire):
    """Messages by hand: a firing agent receives from each neighbour (and the leader if pinned)."""
    A, b = scenario.adjacency, scenario.pinning
    N = len(fire)
    recv = [int(fire[i]) * (int(sum(A[i, j] > 0 for j in range(N))) + int(b[i] > 0)) for i in range(N)]
    sent = [sum(int(fire[i]) for i in range(N) if A[i, j] > 0) for j in range(N)]
    return sent, recv


@pytest.mark.parametrize("fire", [(1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 1), (1, 1, 1, 1), (0, 0, 0, 0)])
def test_message_and_reward_accounting(fire):
    env = pe.parallel_env(controller=DELAY, communication_weight=0.5, tracking_weight=0.0)
    env.reset(seed=1)
    _, rew, _, _, info = env.step(dict(zip(env.agents, fire, strict=True)))
    sent, recv = _hand_counts(env.config.scenario, fire)
    for i, a in enumerate(env.possible_agents):
        assert info[a]["step_messages"] == sent[i] + recv[i]
        assert info[a]["fired"] == bool(fire[i])
        assert info[a]["updates"] == fire[i]
        assert rew[a] == pytest.approx(-0.5 * (sent[i] + recv[i]))


def test_tracking_reward_is_integral_of_yPy():
    env = pe.parallel_env(controller=DELAY, communication_weight=0.0, tracking_weight=1.0)
    env.reset(seed=2)
    core = env.core
    P_ii = core.P_ii
    # replay the period by hand on a copy of the loop
    import copy

    loop = copy.deepcopy(core.loop)
    noise = copy.deepcopy(core.noise)
    _, rew, _, _, _ = env.step({a: 0 for a in env.agents})
    expected = np.zeros(core.N)
    for _ in range(core.q):
        loop.step(noise.draw(np.ones(1, bool)))
        y = loop.y[0]
        expected += np.array([y[i] @ P_ii[i] @ y[i] for i in range(core.N)]) * core.scenario.dt
    np.testing.assert_allclose([rew[a] for a in env.possible_agents], -expected, rtol=1e-12)


def test_team_reward_is_sum():
    kw = dict(controller=DELAY, communication_weight=0.1)
    e1, e2 = pe.parallel_env(**kw), pe.parallel_env(team_reward=True, **kw)
    e1.reset(seed=3)
    e2.reset(seed=3)
    act = {"uav_0": 1, "uav_1": 0, "ugv_0": 1, "ugv_1": 0}
    r1 = e1.step(act)[1]
    r2 = e2.step(act)[1]
    total = sum(r1.values())
    assert all(v == pytest.approx(total) for v in r2.values())


def test_synchronous_fires_everyone():
    env = pe.parallel_env(controller=DELAY, coordination="synchronous")
    env.reset(seed=0)
    _, _, _, _, info = env.step({"uav_0": 0, "uav_1": 0, "ugv_0": 1, "ugv_1": 0})
    assert all(info[a]["fired"] for a in env.possible_agents)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize("preset", [DELAY, "petic"])
@pytest.mark.parametrize("seed", [0, 7])
def test_petm_policy_equals_core_simulator(preset, seed, backend):
    """The PETM reference policy through the env gives the simulator's events and trajectory
    (exactly on the numpy path, which repeats the simulator's operations; to rounding compiled)."""
    env = pe.parallel_env(controller=preset, backend=backend)
    policy = make_reference_policy("petm", env)
    obs, _ = env.reset(seed=seed)
    env_events, env_y = [], {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", pe.SimulationDiverged)
        while env.agents:
            k = int(env.core.loop.k[0])
            env_y[k] = env.core.loop.y[0].copy()          # at the instant, before any impulse
            obs, _, _, _, info = env.step(policy.compute_action(obs))
            if info["uav_0"]["fired"]:
                env_events.append(k)
        result = pe.simulate(env.config.scenario, preset, paths=1, seed=seed, keep_paths=1,
                             engine="reference" if backend == "numpy" else "fast")
    assert info["uav_0"]["updates"] == result.updates[0]
    assert info["uav_0"]["diverged"] == bool(result.diverged[0])
    dt = env.config.scenario.dt
    np.testing.assert_array_equal(np.array(env_events) * dt, result.event_times(0))
    if not result.diverged[0]:
        same = np.testing.assert_array_equal if backend == "numpy" else \
            lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max())
        same(env.core.loop.y[0], result.y[0, -1])
        quiet = [k for k in env_y if k not in env_events]   # no jump: pre = post
        assert quiet
        for k in quiet:
            same(env_y[k], result.y[0, k])


@pytest.mark.parametrize("bad,match", [
    ({"uav_0": 1, "uav_1": 0, "ugv_0": 1}, "missing"),
    ({"uav_0": 1, "uav_1": 0, "ugv_0": 1, "ugv_1": 0, "ghost": 1}, "unknown agent"),
    ({"uav_0": 2, "uav_1": 0, "ugv_0": 1, "ugv_1": 0}, "0 or 1"),
    ({"uav_0": float("nan"), "uav_1": 0, "ugv_0": 1, "ugv_1": 0}, "NaN"),
])
def test_bad_trigger_actions(bad, match):
    env = pe.parallel_env(controller=DELAY)
    env.reset(seed=0)
    with pytest.raises(ConfigError, match=match):
        env.step(bad)


@pytest.mark.parametrize("value,match", [(np.array([np.nan], np.float32), "NaN"),
                                         (np.array([0.5], np.float32), r"\[1.0, 2.0\]"),
                                         (np.array([1.2, 1.3], np.float32), "shape")])
def test_bad_threshold_actions(value, match):
    env = pe.parallel_env(controller=DELAY, action_mode="threshold", action_clipping=False)  # 0.5: refused
    env.reset(seed=0)
    act = {a: np.array([1.1], np.float32) for a in env.agents}
    act["ugv_0"] = value
    with pytest.raises(ConfigError, match=match):
        env.step(act)


def test_bad_config():
    with pytest.raises(ConfigError, match="action_mode"):
        pe.parallel_env(action_mode="teleport")
    with pytest.raises(TypeError, match="trigger_treshold: unexpected keyword argument"):
        pe.parallel_env(trigger_treshold=1.2)  # typo is an error, not swallowed
    with pytest.raises(ConfigError, match="psi_bounds"):
        pe.parallel_env(action_mode="threshold", psi_bounds=(0.5, 2.0))
    with pytest.raises(ConfigError, match="render_mode"):
        pe.parallel_env(render_mode="ascii")
    with pytest.raises(ConfigError, match=r"horizon: expected at most 2\*\*53 steps"):
        pe.parallel_env(horizon=1e300)  # more steps than an int64 counter holds exactly


def test_divergence_truncates_with_flag():
    env = pe.parallel_env(controller="petic")  # printed gains: an expanding jump
    obs, _ = env.reset(seed=0)
    n = 0
    while env.agents:
        obs, _, _, trunc, info = env.step({a: 1 for a in env.agents})
        n += 1
    assert info["uav_0"]["diverged"] and n < env.core.n_instants
    assert all(np.all(np.isfinite(o)) for o in obs.values())


def test_episode_length_and_time():
    env = pe.parallel_env(controller=DELAY, horizon=1.0)
    env.reset(seed=0)
    n = 0
    while env.agents:
        _, _, _, _, info = env.step({a: 0 for a in env.agents})
        n += 1
    assert n == int(np.ceil(1.0 / 0.003 - 1e-9)) // 30
    assert info["uav_0"]["t"] == pytest.approx(np.ceil(1.0 / 0.003 - 1e-9) * 0.003)


def test_render_rgb_array():
    env = pe.parallel_env(controller=DELAY, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert frame.std() > 0


def test_effort_reward_is_squared_jump():
    import copy

    env = pe.parallel_env(controller=DELAY, communication_weight=0.0, tracking_weight=0.0, effort_weight=1.0)
    env.reset(seed=5)
    fire = {"uav_0": 1, "uav_1": 0, "ugv_0": 1, "ugv_1": 1}
    loop = copy.deepcopy(env.core.loop)
    jump = loop.apply_impulse(np.array([[1, 0, 1, 1]], dtype=bool))[0]
    expected = [float(np.sum(z ** 2)) for z in loop.space.split(jump)]
    _, rew, _, _, _ = env.step(fire)
    np.testing.assert_allclose([rew[a] for a in env.possible_agents], -np.array(expected), rtol=1e-12)
    assert rew["uav_1"] == 0.0 and rew["uav_0"] < 0.0


# ---------------------------------------------------------------------- client conventions (issue #18)
def test_pettingzoo_max_cycles_test():
    from pettingzoo.test import max_cycles_test

    max_cycles_test(pe)  # the module's parallel_env(max_cycles=...) and env(max_cycles=...)


@pytest.mark.parametrize("kw", [{}, {"controller": DELAY}, {"controller": DELAY, "horizon": 1.0},
                                {"max_cycles": 4}, {"controller": DELAY, "max_cycles": 500}])
def test_episode_steps_is_the_envs_episode_length(kw):
    env = pe.parallel_env(**kw)
    assert env.config.episode_steps == env.core.n_instants
    if "max_cycles" in kw:
        assert env.core.n_instants == min(kw["max_cycles"], pe.parallel_env(**{**kw, "max_cycles": None}).core.n_instants)
        env.reset(seed=0)
        n = 0
        while env.agents:
            n += 1
            env.step({a: 0 for a in env.agents})
        assert n == env.core.n_instants
        if n == kw["max_cycles"]:  # binding: the episode ends exactly at max_cycles periods, t/T = 1
            assert env.state()[-1] == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(ConfigError, match="max_cycles"):
        pe.parallel_env(max_cycles=0)


def test_spaces_dicts_unbounded():
    env = pe.parallel_env(controller=DELAY)
    assert set(env.observation_spaces) == set(env.action_spaces) == set(env.possible_agents)
    for a in env.possible_agents:
        assert env.observation_spaces[a] is env.observation_space(a) and env.action_spaces[a] is env.action_space(a)
    for space in (env.observation_space("uav_0"), env.state_space):
        assert np.all(space.low == -np.inf) and np.all(space.high == np.inf) and not space.is_bounded("both")


def test_observations_do_not_alias_the_state():
    env = pe.parallel_env(controller=DELAY)
    obs, _ = env.reset(seed=0)
    state = env.state()
    obs["uav_0"][0] = 123.0
    np.testing.assert_array_equal(env.state(), state)
    env.state()[0] = -5.0  # a copy as well
    np.testing.assert_array_equal(env.state(), state)
    obs, *_ = env.step({a: 1 for a in env.agents})
    state = env.state()
    obs["ugv_1"][:] = 0.0
    np.testing.assert_array_equal(env.state(), state)
    assert not np.shares_memory(obs["uav_0"], env.core.global_state())


@pytest.mark.parametrize("infos", ["full", "lean", "none"])
@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_infos_same_keys_at_reset_and_step_plain_numbers(infos, backend):
    env = pe.parallel_env(controller=DELAY, infos=infos, backend=backend)
    _, reset_infos = env.reset(seed=0)
    keys = {a: set(v) for a, v in reset_infos.items()}
    assert set(next(iter(keys.values()))) == ({"diverged"} if infos == "lean" else set() if infos == "none" else
                                              {"updates", "messages", "step_messages", "fired", "W", "energy",
                                               "weight", "t", "diverged"})
    while env.agents:
        _, _, _, _, step_infos = env.step({a: 1 for a in env.agents})
        assert {a: set(v) for a, v in step_infos.items()} == keys
        for info in step_infos.values():
            assert all(type(v) in (int, float, bool) for v in info.values()), info


def test_lean_infos_same_episode():
    full, lean = pe.parallel_env(controller=DELAY), pe.parallel_env(controller=DELAY, infos="lean")
    (of, _), (ol, _) = full.reset(seed=2), lean.reset(seed=2)
    while full.agents:
        act = {a: int(i % 2) for i, a in enumerate(full.agents)}
        of, rf, _, tf, inf = full.step(act)
        ol, rl, _, tl, inl = lean.step(act)
        assert rf == rl and tf == tl and all(inf[a]["diverged"] == inl[a]["diverged"] for a in inf)
        for a in of:
            np.testing.assert_array_equal(of[a], ol[a])
    with pytest.raises(ConfigError, match="infos"):
        pe.parallel_env(infos="some")


@pytest.mark.parametrize("backend", ["numba", "numpy"])
@pytest.mark.parametrize("value,match", [(None, r"actions\[ugv_0\]: expected 0 or 1 .*got None"),
                                         ("1", r"actions\[ugv_0\]: expected 0 or 1 .*got '1'"),
                                         ([1, [2]], r"actions\[ugv_0\]: expected 0 or 1"),
                                         (object(), r"actions\[ugv_0\]: expected 0 or 1"),
                                         (2, r"actions\[ugv_0\]: out of range: expected 0 or 1 .*got 2$"),
                                         (np.int64(-1), r"actions\[ugv_0\]: out of range.*got -1$"),
                                         (float("inf"), r"actions\[ugv_0\]: NaN or inf")])
def test_garbage_actions_name_the_agent(value, match, backend):
    env = pe.parallel_env(controller=DELAY, backend=backend)
    env.reset(seed=0)
    state = env.state()
    act = {"uav_0": 1, "uav_1": 0, "ugv_0": value, "ugv_1": 0}
    with pytest.raises(ConfigError, match=match):
        env.step(act)
    np.testing.assert_array_equal(env.state(), state)  # nothing changed


def test_aec_none_action_for_a_live_agent():
    aec = pe.env(controller=DELAY)
    aec.reset(seed=0)
    for _ in aec.possible_agents[:-1]:
        aec.step(1)
    with pytest.raises(ConfigError, match=r"actions\[ugv_1\]: expected 0 or 1 .*got None"):
        aec.step(None)


def test_action_clipping_clips_box_actions_rejects_nan():
    kw = dict(controller=DELAY, action_mode="gain")
    clip, plain = pe.parallel_env(**kw), pe.parallel_env(action_clipping=False, **kw)  # clipping: the default
    assert clip.config.action_clipping and not plain.config.action_clipping
    clip.reset(seed=4)
    plain.reset(seed=4)
    for _ in range(5):
        oc, rc, *_ = clip.step({"uav_0": np.array([-9.0]), "uav_1": 7.5, "ugv_0": np.array([0.3]), "ugv_1": -5.0})
        op, rp, *_ = plain.step({"uav_0": -5.0, "uav_1": 5.0, "ugv_0": 0.3, "ugv_1": -5.0})
        assert rc == rp
    with pytest.raises(ConfigError, match=r"actions\[uav_1\]: NaN"):
        clip.step({"uav_0": 0.0, "uav_1": float("nan"), "ugv_0": 0.0, "ugv_1": 0.0})
    with pytest.raises(ConfigError, match=r"actions\[ugv_0\]: NaN or inf.*got -inf"):  # not clipped to -5
        clip.step({"uav_0": 9.0, "uav_1": 0.0, "ugv_0": -np.inf, "ugv_1": 0.0})
    with pytest.raises(ConfigError, match=r"actions\[uav_1\]: out of range.*got 7.5"):
        plain.step({"uav_0": 0.0, "uav_1": 7.5, "ugv_0": 0.0, "ugv_1": 0.0})


def test_unknown_argument_is_a_type_error_naming_the_valid_ones():
    from petic_env.errors import UnknownArgumentError

    with pytest.raises(UnknownArgumentError) as info:
        pe.parallel_env(max_cylces=4)
    err = info.value
    assert isinstance(err, TypeError) and isinstance(err, ConfigError) and err.field == "max_cylces"
    assert "unexpected keyword argument 'max_cylces'" in str(err) and "did you mean 'max_cycles'" in str(err)
    assert "render_mode" in str(err) and "horizon" in str(err)
    again = type(err)(str(err) + " (re-raised)")  # gymnasium.make re-raises type(e)(message)
    assert again.field == "max_cylces" and str(again).endswith("(re-raised)")


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"team_reward": "no"}, "team_reward"), ({"team_reward": 1}, "team_reward"),
    ({"action_clipping": "False"}, "action_clipping"), ({"action_clipping": 0}, "action_clipping"),
    ({"communication_weight": "0.1"}, "communication_weight"), ({"tracking_weight": np.nan}, "tracking_weight"),
    ({"effort_weight": np.inf}, "effort_weight"), ({"communication_weight": 1e308}, "communication_weight"),
    ({"terminal_weight": 1e6 * (1 + 1e-15)}, "terminal_weight"), ({"tracking_weight": True}, "tracking_weight"),
    ({"horizon": "5"}, "horizon"), ({"divergence_bound": "1e12"}, "divergence_bound"),
    ({"noise_block": True}, "noise_block"), ({"noise_block": 8.0}, "noise_block"),
    ({"psi_bounds": ("1", "2"), "action_mode": "threshold"}, "psi_bounds"),
    ({"psi_bounds": np.array([1.0, 2.0]), "action_mode": "threshold"}, "psi_bounds"),
    ({"gain_bounds": 5.0}, "gain_bounds"), ({"gain_bounds": (-1e39, 1.0)}, "gain_bounds"),
    ({"coordination": np.array(["synchronous"])}, "coordination"), ({"backend": ["numba"]}, "backend"),
    ({"infos": 1}, "infos"), ({"model": None}, "model"), ({"scheme": b"euler"}, "scheme"),
    ({"shield": 0}, "shield"), ({"shield": "petm", "shield_threshold": "1.1"}, "shield_threshold"),
    ({"scenario": 3}, "scenario"),
])
def test_argument_types_are_strict(kwargs, field):
    """Booleans only True/False, numbers never strings, weights finite and at most WEIGHT_MAX (1e6)."""
    with pytest.raises(ConfigError) as info:
        pe.parallel_env(controller=DELAY, **kwargs)
    assert info.value.field == field


def test_numpy_scalars_and_the_largest_weight_are_accepted():
    env = pe.parallel_env(controller=DELAY, team_reward=np.True_, communication_weight=np.float32(1e6),
                          horizon=np.int64(1), noise_block=np.int32(64), action_clipping=np.False_)
    c = env.config
    assert c.team_reward is True and c.action_clipping is False and c.communication_weight == 1e6
    assert type(c.horizon) is float and type(c.noise_block) is int
    env.reset(seed=0)
    _, rewards, *_ = env.step({a: 1 for a in env.agents})  # 1e6 per message: clipped at the bound
    assert all(-1e6 * 4 <= r <= 0 for r in rewards.values())


def test_reset_options_are_checked():
    env = pe.parallel_env(controller=DELAY)
    env.reset(seed=0, options=None)
    env.reset(seed=0, options={})
    for bad in ("garbage", 3, ["reset_mask"], np.ones(2, bool)):
        with pytest.raises(ConfigError) as info:
            env.reset(options=bad)
        assert info.value.field == "options"
    with pytest.warns(UserWarning, match=r"options\.horizon: .*takes no reset options"):
        env.reset(seed=0, options={"horizon": 1.0})  # not silently ignored: PettingZoo's API test passes a key


def test_safe_modes_pick_synchronous_coordination():
    env = pe.parallel_env(shield="petm")
    assert env.config.coordination == "synchronous"
    assert pe.parallel_env(action_mode="threshold", psi_bounds="certified").config.coordination == "synchronous"
    assert pe.parallel_env().config.coordination == "independent"
    with pytest.raises(ConfigError) as info:
        pe.parallel_env(shield="petm", coordination="independent")
    assert info.value.field == "coordination" and "synchronous" in str(info.value)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
@pytest.mark.parametrize("team", [False, True])
def test_a_diverging_path_ends_with_the_penalty(backend, team):
    """The printed gains fired every period run away (test_divergence_truncates_with_flag): every reward is within
    REWARD_BOUND per agent, and on the diverging step every agent's is DIVERGENCE_PENALTY (not the raw ~1e23)."""
    from petic_env.laws.reward import DIVERGENCE_PENALTY, REWARD_BOUND

    env = pe.parallel_env(controller="petic", backend=backend, team_reward=team)
    env.reset(seed=0)
    N, steps = len(env.possible_agents), []
    while env.agents:
        _, rewards, _, trunc, info = env.step({a: 1 for a in env.agents})
        steps.append(np.array(list(rewards.values())))
    r = np.array(steps)
    assert info["uav_0"]["diverged"] and np.isfinite(r).all()
    assert np.all(np.abs(r) <= (N if team else 1) * REWARD_BOUND)
    np.testing.assert_array_equal(r[-1], np.full(N, N * DIVERGENCE_PENALTY if team else DIVERGENCE_PENALTY))
