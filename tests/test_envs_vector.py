"""Batched vector env and its SB3 adapter: equal to B single envs on the same seeds."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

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
    venv = PeticVectorEnv(B, view, controller="petic-delay", horizon=horizon, autoreset_mode="SameStep")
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


# ---------------------------------------------------------------------- Gymnasium's vector conventions
def _same_infos(got, ref, path="infos"):
    """Key by key, with Gymnasium's masks: the same keys, masks, dtypes kinds and (masked) values."""
    assert set(got) == set(ref), (path, sorted(set(got) ^ set(ref)))
    for key, r in ref.items():
        g = got[key]
        if isinstance(r, dict):
            _same_infos(g, r, f"{path}[{key}]")
            continue
        mask = ref.get("_" + key) if not key.startswith("_") else None
        if key == "final_obs":
            for b in np.flatnonzero(ref["_final_obs"]):
                np.testing.assert_array_equal(g[b], r[b], err_msg=f"{path}[{key}][{b}]")
            continue
        g, r = np.asarray(g), np.asarray(r)
        assert g.shape == r.shape and g.dtype.kind == r.dtype.kind, (path, key, g.shape, r.shape, g.dtype, r.dtype)
        if mask is None:
            np.testing.assert_array_equal(g, r, err_msg=f"{path}[{key}]")
        else:
            np.testing.assert_allclose(g[mask], r[mask], rtol=1e-12, atol=0, err_msg=f"{path}[{key}]")


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP, AutoresetMode.DISABLED])
@pytest.mark.parametrize("view,kw", [("agent_trigger", {"team_reward": False}), ("threshold", {}),
                                     ("trigger", {"infos": "lean"}), ("gain", {"infos": "none"})])
def test_vector_equals_sync_vector_env(view, kw, mode):
    """PeticVectorEnv gives what Gymnasium's own SyncVectorEnv over single views gives, in every autoreset
    mode: observations, rewards, flags and the whole info layout (masks, final_obs, final_info)."""
    B, kw = 3, {"controller": "petic-delay", "horizon": 0.5, **kw}  # 5 steps per episode
    venv = PeticVectorEnv(B, view, autoreset_mode=mode, **kw)
    ref = gym.vector.SyncVectorEnv([lambda: petic_env.envs.PeticGymEnv(view, **kw) for _ in range(B)],
                                   autoreset_mode=mode)
    assert venv.autoreset_mode == mode and venv.metadata["autoreset_mode"] == mode
    (o, i), (ro, ri) = venv.reset(seed=4), ref.reset(seed=4)
    np.testing.assert_array_equal(o, ro)
    _same_infos(i, ri)
    rng = np.random.default_rng(1)
    ends = 0
    for _ in range(13):
        act = _actions(view, rng, B)
        got, want = venv.step(act), ref.step(act)
        for g, w in zip(got[:4], want[:4], strict=True):
            np.testing.assert_allclose(g, w, rtol=1e-12)
        _same_infos(got[4], want[4])
        if mode == AutoresetMode.DISABLED and got[3].any():
            (o, i), (ro, ri) = venv.reset(options={"reset_mask": got[3].copy()}), \
                ref.reset(options={"reset_mask": want[3].copy()})
            np.testing.assert_array_equal(o[got[3]], ro[got[3]])
        ends += int(got[3].sum())
    assert ends >= B * 2


def test_vector_disabled_autoreset_refuses_stepping_ended_envs():
    venv = PeticVectorEnv(2, "trigger", controller="petic-delay", horizon=0.2, autoreset_mode="Disabled")
    venv.reset(seed=0)
    while not venv.step(np.ones(2, dtype=np.int64))[3].any():
        pass
    with pytest.raises(RuntimeError, match="reset_mask"):
        venv.step(np.ones(2, dtype=np.int64))
    with pytest.raises(ConfigError, match="reset_mask"):
        venv.reset(options={"reset_mask": np.zeros(2, dtype=bool)})
    with pytest.raises(ConfigError, match="autoreset_mode"):
        PeticVectorEnv(2, autoreset_mode="sometimes")


@pytest.mark.parametrize("wrapper", ["NormalizeObservation", "FlattenObservation", "DtypeObservation",
                                     "TransformObservation", "NormalizeReward", "RecordEpisodeStatistics"])
def test_gymnasium_vector_wrappers_accept_it(wrapper):
    """Gymnasium's vector wrappers (NormalizeObservation needs NEXT_STEP, the observation wrappers refuse
    SAME_STEP) run over PeticVectorEnv in NEXT_STEP mode, observations staying finite."""
    import gymnasium.wrappers.vector as vw

    venv = PeticVectorEnv(3, "threshold", controller="petic-delay", horizon=0.3, autoreset_mode="NextStep")
    args = {"DtypeObservation": (np.float16,), "TransformObservation": (lambda o: 2.0 * o,)}.get(wrapper, ())
    env = getattr(vw, wrapper)(venv, *args)
    obs, _ = env.reset(seed=0)
    for _ in range(8):
        obs, rew, term, trunc, info = env.step(np.full((3, 4), 1.5, np.float32))
        assert obs.shape == (3, 65) and np.all(np.isfinite(obs.astype(np.float64)))
    if wrapper == "DtypeObservation":
        assert obs.dtype == np.float16


def test_make_vec_passes_max_episode_steps():
    venv = gym.make_vec("petic_env/PETIC-Delay-Trigger-v0", num_envs=2, vectorization_mode="vector_entry_point")
    assert venv.unwrapped.core.n_instants == gym.spec("petic_env/PETIC-Delay-Trigger-v0").max_episode_steps
    short = gym.make_vec("petic_env/PETIC-Delay-Trigger-v0", num_envs=2, vectorization_mode="vector_entry_point",
                         max_episode_steps=7)
    # a time limit, as gymnasium.make's TimeLimit: the horizon (t/T) is the env's own
    assert short.unwrapped.core.n_instants == venv.unwrapped.core.n_instants
    single = gym.make("petic_env/PETIC-Delay-Trigger-v0", max_episode_steps=7)
    (o, _), (so, _) = short.reset(seed=5), single.reset(seed=5)
    for k in range(9):
        o, r, te, tr, _ = short.step(np.array([1, 0]))
        if k == 7:  # NEXT_STEP: the step after the end resets
            assert not tr.any() and r[0] == 0.0
            so, _ = single.reset()
        else:
            so, sr, ste, s_tr, _ = single.step(1)
            assert (r[0], tr[0]) == (sr, s_tr) and tr[0] == (k == 6)
        np.testing.assert_array_equal(o[0], so)
    with pytest.raises(ConfigError, match="max_episode_steps"):
        PeticVectorEnv(2, max_episode_steps=0)


def test_vector_observations_are_the_callers():
    """Writing into a returned observation or info changes nothing the env computes next."""
    kw = {"controller": "petic-delay", "horizon": 0.5}
    a, b = PeticVectorEnv(2, "trigger", **kw), PeticVectorEnv(2, "trigger", **kw)
    oa, ia = a.reset(seed=3)
    b.reset(seed=3)
    oa[:] = 1e6
    for _ in range(7):
        sa, sb = a.step(np.array([1, 0])), b.step(np.array([1, 0]))
        sa[0][:] = -1.0
        sa[4]["W"][:] = 0.0
        np.testing.assert_array_equal(sa[1], sb[1])
        np.testing.assert_array_equal(sb[4]["t"], sa[4]["t"])
    np.testing.assert_array_equal(a.step(np.array([1, 1]))[0], b.step(np.array([1, 1]))[0])


def test_vector_action_errors_name_the_env_and_values():
    venv = PeticVectorEnv(3, "agent_trigger", controller="petic-delay")
    venv.reset(seed=0)
    act = np.zeros((3, 4), dtype=np.int64)
    act[1, 2] = 2
    with pytest.raises(ConfigError, match=r"action\[1\]: out of range: .*got \[0, 0, 2, 0\]"):
        venv.step(act)
    with pytest.raises(ConfigError, match="expected numbers for 3 envs"):
        venv.step(np.array([[None] * 4] * 3))
    clip = PeticVectorEnv(2, "threshold", controller="petic-delay")  # clipping: the default
    plain = PeticVectorEnv(2, "threshold", controller="petic-delay", action_clipping=False)
    clip.reset(seed=1)
    plain.reset(seed=1)
    with pytest.raises(ConfigError, match=r"action\[0\]: out of range"):
        plain.step(np.array([[0.0, 3.0, 1.5, 1.5]] * 2))
    np.testing.assert_array_equal(clip.step(np.array([[0.0, 3.0, 1.5, 1.5]] * 2))[0],
                                  plain.step(np.array([[1.0, 2.0, 1.5, 1.5]] * 2))[0])
    with pytest.raises(ConfigError, match="NaN"):
        clip.step(np.full((2, 4), np.nan))
    with pytest.raises(ConfigError, match=r"action\[1\]: NaN or inf"):  # inf is not clipped into range
        clip.step(np.array([[1.5] * 4, [1.5, np.inf, 1.5, 1.5]]))


@pytest.mark.parametrize("env_id", sorted(petic_env.envs.GYM_IDS))
def test_make_vec_entry_point_equals_gym_make(env_id):
    """``gym.make_vec(id, vectorization_mode="vector_entry_point")`` is ``gym.make(id)``'s env: same horizon (t/T),
    same observations, rewards and flags for env 0 on the same seed, Gymnasium's default NEXT_STEP autoreset."""
    venv = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point")
    env = gym.make(env_id)
    assert venv.unwrapped.config.T == env.unwrapped.config.T
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP == venv.unwrapped.autoreset_mode
    (vo, _), (o, _) = venv.reset(seed=11), env.reset(seed=11)
    np.testing.assert_array_equal(vo[0], o)
    rng = np.random.default_rng(0)
    for _ in range(4):
        a = env.action_space.sample() if env_id.endswith(("Trigger-v0",)) else \
            rng.uniform(-8.0, 8.0, env.action_space.shape).astype(np.float32)  # out of range too: clipped
        batch = np.stack([np.asarray(a)] * 3)
        vo, vr, vte, vtr, _ = venv.step(batch)
        o, r, te, tr, _ = env.step(a)
        np.testing.assert_array_equal(vo[0], o)
        assert (vr[0], bool(vte[0]), bool(vtr[0])) == (r, te, tr)


@pytest.mark.parametrize("wrapper", ["NormalizeObservation", "RecordEpisodeStatistics", "NormalizeReward"])
def test_gymnasium_vector_wrappers_accept_the_default(wrapper):
    import gymnasium.wrappers.vector as vw

    venv = PeticVectorEnv(3, "threshold", controller="petic-delay", horizon=0.3)  # default autoreset: NEXT_STEP
    env = getattr(vw, wrapper)(venv)
    env.reset(seed=0)
    ends = 0
    for _ in range(8):
        obs, rew, term, trunc, info = env.step(np.full((3, 4), 1.5, np.float32))
        assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rew))
        ends += int(trunc.sum())
    assert ends >= 3
    if wrapper == "RecordEpisodeStatistics":
        assert len(env.return_queue) >= 3


def test_sb3_vec_env_keeps_same_step_autoreset():
    venv = make_sb3_vec_env(2, "trigger", controller="petic-delay", horizon=0.3)
    assert venv.venv.autoreset_mode == AutoresetMode.SAME_STEP
    venv.reset()
    for _ in range(3):
        venv.step_async(np.ones(2, dtype=np.int64))
        obs, rew, done, infos = venv.step_wait()
    assert done.all() and all("terminal_observation" in i for i in infos)
    with pytest.raises(ConfigError, match="autoreset_mode"):
        make_sb3_vec_env(2, "trigger", autoreset_mode="NextStep")


def test_vector_reset_options_and_seeds_are_checked():
    venv = PeticVectorEnv(2, "trigger", controller="petic-delay")
    venv.reset(seed=0, options={})
    venv.reset(options={"reset_mask": np.array([True, False])})
    for bad, field in (("garbage", "options"), ({"mask": 1}, "options.mask"),
                       ({"reset_mask": [True, True]}, "options.reset_mask"), (None, None)):
        if field is None:
            continue
        with pytest.raises(ConfigError) as info:
            venv.reset(options=bad)
        assert info.value.field == field and ("reset_mask" in str(info.value) or field == "options")
    for seed in ("1", 1.5, True):
        with pytest.raises(ConfigError, match="seed"):
            venv.reset(seed=seed)


def test_memory_refusal_names_num_envs_and_remedies_that_exist():
    with pytest.raises(ConfigError) as info:
        PeticVectorEnv(num_envs=10 ** 7)
    msg = str(info.value)
    assert info.value.field == "num_envs" and "num_envs" in msg and "noise_block" in msg
    assert "record-every" not in msg and "paths" not in msg
    with pytest.raises(ConfigError) as info:
        PeticVectorEnv(num_envs=4, noise_block=10 ** 10)  # the noise blocks dominate the estimate
    assert info.value.field == "noise_block"


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_vector_diverging_envs_get_the_penalty(backend):
    from petic_env.laws.reward import DIVERGENCE_PENALTY, REWARD_BOUND

    venv = PeticVectorEnv(2, "trigger", controller="petic", backend=backend, team_reward=False,
                          autoreset_mode="SameStep")
    venv.reset(seed=0)
    for _ in range(60):
        obs, rew, term, trunc, info = venv.step(np.ones(2, dtype=np.int64))
        assert np.all(np.isfinite(rew)) and np.all(np.abs(rew) <= 4 * REWARD_BOUND) and np.all(np.isfinite(obs))
        assert np.all(np.abs(info["agent_rewards"]) <= REWARD_BOUND)
        if trunc.any() and (info["final_info"]["diverged"] & info["_final_info"]).any():
            d = info["final_info"]["diverged"] & info["_final_info"]
            np.testing.assert_array_equal(rew[d], 4 * DIVERGENCE_PENALTY)
            np.testing.assert_array_equal(info["final_info"]["agent_rewards"][d], DIVERGENCE_PENALTY)
            return
    raise AssertionError("the printed gains did not diverge")  # pragma: no cover


def test_sb3_agent_slots_clip_but_refuse_inf():
    from petic_env.envs.agent_vector import make_sb3_agent_vec_env

    venv = make_sb3_agent_vec_env(2, action_mode="threshold", controller="petic-delay", horizon=0.3)
    venv.reset()
    venv.step_async(np.full((8, 1), 9.0, np.float32))  # out of range: clipped (SB3 clips too)
    obs, rew, done, infos = venv.step_wait()
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rew))
    a = np.full((8, 1), 1.5, np.float32)
    a[5] = np.inf
    venv.step_async(a)
    with pytest.raises(ConfigError, match="NaN or inf"):
        venv.step_wait()


class _RecomputedWeights(PeticVectorEnv):
    """The infos as they were before issue 23: the weights recomputed by the loop on every step."""

    def _advance(self, actions, hold=None):
        out, *rest = super()._advance(actions, hold)
        out.pop("weight", None)
        return (out, *rest)


def _per_update():
    import dataclasses

    from petic_env.scenarios import load_scenario

    return {"scenario": dataclasses.replace(load_scenario("uav_ugv"), energy_model="per_update", update_cost=0.05)}


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP])
@pytest.mark.parametrize("kw", [{"task": "paper", "horizon": 0.05}, {"task": "fleet-8", "horizon": 0.05},
                                "per_update"], ids=["paper", "fleet-8", "per_update"])
def test_vector_compiled_infos_equal_the_recomputed_ones(kw, mode):
    """Issue 23: the compiled path's info ``weight`` is the compiled step's own, bit for bit the loop's
    recomputed :math:`e^{-\\alpha\\tau_i(t)}` (and every other key, the reset infos and ``final_info``
    included), over episodes with autoresets of staggered envs; the loop recomputes it only for resets."""
    if kw == "per_update":
        kw = {**_per_update(), "controller": "petic-delay", "horizon": 0.5}
    kw = {**kw, "team_reward": False}  # 5 steps an episode
    B = 4
    venv = PeticVectorEnv(B, "agent_trigger", autoreset_mode=mode, **kw)
    ref = _RecomputedWeights(B, "agent_trigger", autoreset_mode=mode, **kw)
    assert venv.core.kernel is not None
    loop = venv.core.loop
    calls = []
    recompute = loop.energy_weights
    loop.energy_weights = lambda *a, **k: calls.append(1) or recompute(*a, **k)

    def same(got, want, path="infos"):
        assert set(got) == set(want), (path, sorted(set(got) ^ set(want)))
        for key, w in want.items():
            if isinstance(w, dict):
                same(got[key], w, f"{path}[{key}]")
            elif key == "final_obs":
                for b in np.flatnonzero(want["_final_obs"]):
                    assert np.array_equal(got[key][b], w[b]), (path, key, b)
            else:
                g, w = np.asarray(got[key]), np.asarray(w)
                assert g.dtype == w.dtype and np.array_equal(g, w), (path, key)

    (o, i), (ro, ri) = venv.reset(seed=7), ref.reset(seed=7)
    same(i, ri)
    rng = np.random.default_rng(3)
    N, ends, ended = venv.core.N, 0, False
    for k in range(14):
        if k == 2:  # stagger the episodes: the first half restarts
            mask = np.arange(B) < B // 2
            (o, i), (ro, ri) = venv.reset(options={"reset_mask": mask}), ref.reset(options={"reset_mask": mask})
            np.testing.assert_array_equal(o, ro)
            same(i, ri)
        act = rng.integers(0, 2, (B, N), dtype=np.int8)
        calls.clear()
        got, want = venv.step(act), ref.step(act)
        for g, w in zip(got[:4], want[:4], strict=True):
            np.testing.assert_array_equal(g, w)
        same(got[4], want[4])
        assert "weight" in got[4] and ("final_info" in got[4]) == (mode == AutoresetMode.SAME_STEP and got[3].any())
        reset_now = got[3].any() if mode == AutoresetMode.SAME_STEP else ended  # NEXT_STEP: those of last step
        assert len(calls) == int(reset_now), (k, calls)  # the reset infos only
        ended = got[3].any()
        ends += int(got[3].sum())
    assert ends >= B
