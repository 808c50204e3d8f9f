"""Issue 23 (task suite): the mixed threshold of the PETM and the maneuvering leader.

* mixed threshold ``ControllerConfig.trigger_offset`` :math:`\\varepsilon`: validation and files; the env engines
  (numba kernel, numpy core) agree and fire less with :math:`\\varepsilon > 0`; no certificate for it (the
  simulation engines' oracle is ``tests/test_oracles.py::test_mixed_threshold_...``);
* maneuvering leader ``Scenario.leader_input`` :math:`u_0(t) = \\sum_k a_k \\sin(\\omega_k t + \\phi_k) e_{r_k}`:
  amplitude 0 changes nothing (bit for bit); a closed form (no noise, :math:`C_0 = 0`, :math:`C_i = 0`):

  .. math::

      x_0(t) = x_0(0) + \\sum_k \\frac{a_k}{\\omega_k}\\big(\\cos\\phi_k - \\cos(\\omega_k t + \\phi_k)\\big) e_{r_k},
      \\qquad z_i(t) = z_i(0) - \\Xi_i (x_0(t) - x_0(0)),

  which Euler's left Riemann sum meets within :math:`\\sum_k |a_k|\\omega_k t\\,dt / 2` (the sum's error bound for a
  function of derivative at most :math:`|a_k|\\omega_k`); same seed same phases, other seeds other phases; the
  env engines agree.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

import petic_env as pe
from petic_env.engines.rows import HAVE_NUMBA
from petic_env.errors import ConfigError, SimulationDiverged
from petic_env.scenario import ControllerConfig, Follower, Leader, LeaderInput, Scenario
from petic_env.simulate import block_generators

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")

try:
    import torch  # noqa: F401

    ENGINES = ["reference", "fast", "torch"]
except ImportError:  # pragma: no cover
    ENGINES = ["reference", "fast"]

UAV = pe.load_scenario("uav_ugv")
BENCH = UAV.controller("certified")
NF = UAV.num_followers
INPUT = LeaderInput(amplitude=[0.8, 0.3, 0.5], frequency=[2.0, 5.0, 1.0], rows=[0, 1, 0])


def _env(sc, backend, B=3, seeds=None, **kw):
    from petic_env.envs.core import EnvConfig, PeticCore

    core = PeticCore(EnvConfig(scenario=sc, backend=backend, horizon=kw.pop("horizon", 0.6), **kw), num_envs=B)
    core.reset(np.ones(B, bool), [np.random.default_rng(s) for s in (seeds or range(B))])
    return core


def _run_env(core, action, steps=8):
    out = []
    for _ in range(steps):
        r = core.step(action)
        out.append((r["reward"].copy(), r["fired"].copy()))
    return np.array([o[0] for o in out]), np.array([o[1] for o in out]), core.loop.S.copy()


# ---------------------------------------------------------------------- mixed threshold
@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf")])
def test_trigger_offset_is_validated_by_name(bad):
    with pytest.raises(ConfigError, match=r"controller\.trigger_offset"):
        BENCH.replace(trigger_offset=bad)
    d = BENCH.to_dict() | {"trigger_offset": bad}
    with pytest.raises(ConfigError, match=r"controllers\.mine\.trigger_offset"):
        ControllerConfig.from_dict(d, "mine")
    with pytest.raises(ConfigError, match=r"controller\.trigger_offset"):
        BENCH.replace(trigger_offset="0.1")


def test_trigger_offset_files_round_trip_and_default_zero():
    assert BENCH.trigger_offset == 0.0 and "trigger_offset" not in BENCH.to_dict()
    c = BENCH.replace(trigger_offset=0.25)
    assert ControllerConfig.from_dict(c.to_dict(), c.name).trigger_offset == 0.25
    sc = UAV.replace(controllers={**UAV.controllers, "mixed": c.replace(name="mixed")})
    assert Scenario.from_dict(sc.to_dict()).controller("mixed").trigger_offset == 0.25


def test_env_engines_agree_on_the_mixed_threshold_and_it_fires_less():
    c = BENCH.replace(trigger_offset=2.0)
    sc = UAV.replace(controllers={**UAV.controllers, "certified": c})
    got = {}
    for backend in ("numba", "numpy"):
        core = _env(sc, backend, B=4, action_mode="threshold", horizon=1.2)
        got[backend] = _run_env(core, np.full((4, core.N), 1.01), steps=20)
    for a, b in zip(got["numba"], got["numpy"], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    base = _run_env(_env(UAV, "numba", B=4, action_mode="threshold", horizon=1.2), np.full((4, NF), 1.01), steps=20)
    assert got["numba"][1].sum() < base[1].sum()


def test_no_certificate_and_no_safe_mode_with_a_mixed_threshold():
    from petic_env import shield, theory
    from petic_env.envs.core import EnvConfig

    c = BENCH.replace(trigger_offset=0.1)
    with pytest.raises(ConfigError, match=r"controller\.trigger_offset"):
        shield.certify(UAV, c)
    with pytest.raises(ConfigError, match=r"controller\.trigger_offset"):
        EnvConfig(scenario=UAV.replace(controllers={**UAV.controllers, "certified": c}), shield="petm")
    assert not theory.analyse(UAV, c).certified and theory.analyse(UAV, BENCH).certified
    assert any("trigger_offset" in w for w in theory.applicability_warnings(UAV, c))
    assert not any("trigger_offset" in w for w in theory.applicability_warnings(UAV, c, trigger="periodic"))


# ---------------------------------------------------------------------- maneuvering leader
def _still(horizon=0.5, dt=0.005, Xi=((1.0, 0.0), (0.5, 2.0))) -> Scenario:
    """No noise, C = 0 everywhere: the closed form of the module docstring."""
    z2 = np.zeros((2, 2))
    fs = tuple(Follower(name=f"f{i}", kind="f", C=z2, D=z2, Xi=np.array(Xi) if i == 0 else np.eye(2),
                        Phi=np.eye(2), Theta=np.eye(2), offset=[0.1, 0.0], initial_state=[1.0 + i, -0.5])
               for i in range(2))
    c = ControllerConfig(gains=[-0.5, -0.5], alpha=0.0, energy_offset=0.0, trigger_weight=1.0, sampling_period=0.05,
                         initial_threshold=1.0, trigger_threshold=1.0, decay_rate=0.1, name="fixed")
    return Scenario(leader=Leader(C=z2, D=z2, initial_state=[0.3, -0.2]), followers=fs,
                    adjacency=[[0.0, 0.0], [1.0, 0.0]], pinning=[1.0, 0.0], dt=dt, horizon=horizon,
                    controllers={"fixed": c}, leader_input=INPUT, name="still")


def _sim(sc, engine, seed=4, paths=3, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SimulationDiverged)
        return pe.simulate(sc, "fixed" if "fixed" in sc.controllers else None, paths=paths, seed=seed,
                           keep_paths=paths, engine=engine, **{"trigger": "none", **kw})


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("model", ["analysis", "physical"])
def test_leader_input_closed_form(engine, model):
    sc = _still()
    r = _sim(sc, engine, model=model)
    phase = block_generators(1, 4, None)[0].uniform(0.0, 2 * np.pi, size=(3, INPUT.size))   # drawn first, (B, K)
    t = r.times                                                                                # (T,)
    shift = np.zeros((3, len(t), 2))
    for k in range(INPUT.size):
        a, w, row = INPUT.amplitude[k], INPUT.frequency[k], INPUT.rows[k]
        shift[:, :, row] += a / w * (np.cos(phase[:, k, None]) - np.cos(w * t[None] + phase[:, k, None]))
    tol = np.sum(np.abs(INPUT.amplitude) * INPUT.frequency) * t[-1] * sc.dt / 2 + 1e-12
    x0 = sc.leader.initial_state + shift                                                       # (B, T, n0)
    err = np.abs(r.leader - x0).max()
    assert err <= tol, (err, tol)
    assert np.abs(shift).max() > 20 * tol  # the input moves the leader far beyond the discretisation error
    # the followers do not know u_0: z_i(t) = z_i(0) - Xi_i (x_0(t) - x_0(0)), x_i(t) = x_i(0)
    for i, f in enumerate(sc.followers):
        z0 = f.initial_state - f.Xi @ sc.leader.initial_state - f.offset
        np.testing.assert_allclose(r.z_of(i), z0 - (r.leader - sc.leader.initial_state) @ f.Xi.T, rtol=0, atol=1e-12)
        np.testing.assert_allclose(r.x_of(i), np.broadcast_to(f.initial_state, r.x_of(i).shape), rtol=0, atol=1e-12)


def test_zero_amplitude_changes_nothing_bit_for_bit():
    off = UAV.replace(leader_input=LeaderInput(amplitude=[0.0, 0.0], frequency=[1.0, 2.0], rows=[0, 1]))
    for engine in ENGINES:
        a = pe.simulate(UAV, paths=8, seed=2, horizon=0.3, engine=engine)
        b = pe.simulate(off, paths=8, seed=2, horizon=0.3, engine=engine)
        for name in ("mean_square", "x", "z", "fired"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"{engine} {name}")
    for backend in ("numba", "numpy"):
        ra = _run_env(_env(UAV, backend), np.ones((3, NF)), steps=4)
        rb = _run_env(_env(off, backend), np.ones((3, NF)), steps=4)
        for u, v in zip(ra, rb, strict=True):
            np.testing.assert_array_equal(u, v)


@pytest.mark.parametrize("engine", ENGINES)
def test_same_seed_same_maneuver_other_seed_other(engine):
    sc = _still()
    a, b, c = (_sim(sc, engine, seed=s).leader for s in (7, 7, 8))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3
    assert np.abs(a[0] - a[1]).max() > 1e-3  # paths have their own phases


def test_engines_agree_with_a_maneuvering_leader_and_noise():
    sc = UAV.replace(leader_input=INPUT)
    ref = pe.simulate(sc, paths=16, seed=3, horizon=0.4, engine="reference")
    for engine in ENGINES[1:]:
        r = pe.simulate(sc, paths=16, seed=3, horizon=0.4, engine=engine)
        np.testing.assert_allclose(r.x, ref.x, rtol=1e-11, atol=1e-11)
        np.testing.assert_array_equal(r.fired, ref.fired)


def test_env_engines_agree_and_reset_draws_the_episode_phases():
    sc = UAV.replace(leader_input=INPUT)
    got = {}
    for backend in ("numba", "numpy"):
        core = _env(sc, backend, seeds=[5, 5, 6])
        ph = core.loop.phase.copy()
        assert ph.shape == (3, INPUT.size)
        np.testing.assert_array_equal(ph[0], ph[1])            # same seed, same maneuver
        assert np.abs(ph[0] - ph[2]).max() > 0                 # another seed, another
        got[backend] = (*_run_env(core, np.ones((3, NF)), steps=6), ph)
        core.reset(np.array([True, False, False]))             # a new episode (unseeded): new phases for env 0
        assert np.abs(core.loop.phase[0] - ph[0]).max() > 0 and np.array_equal(core.loop.phase[1:], ph[1:])
    for a, b in zip(got["numba"], got["numpy"], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    # the leader input moved the leader: the env without it ends elsewhere
    plain = _run_env(_env(UAV, "numba", seeds=[5, 5, 6]), np.ones((3, NF)), steps=6)
    assert np.abs(plain[2][:, :2] - got["numba"][2][:, :2]).max() > 1e-3


def test_leader_input_files_and_validation(tmp_path):
    sc = UAV.replace(leader_input=INPUT)
    back = Scenario.from_dict(sc.to_dict())
    for name in ("amplitude", "frequency", "rows"):
        np.testing.assert_array_equal(getattr(back.leader_input, name), getattr(INPUT, name))
    path = tmp_path / "m.yaml"
    sc.save(path)
    assert Scenario.load(path).leader_input.size == 3
    assert "leader_input" not in UAV.to_dict()
    d = sc.to_dict()
    for key, value, field in (("rows", [0, 1, 9], "leader_input.rows"), ("rows", [0, 1.5, 0], "leader_input.rows"),
                              ("frequency", [1.0, -1.0, 0.0], "leader_input.frequency"),
                              ("amplitude", [1.0, float("nan"), 0.0], "leader_input.amplitude"),
                              ("frequency", [1.0], "leader_input.frequency")):
        bad = {**d, "leader_input": {**d["leader_input"], key: value}}
        with pytest.raises(ConfigError, match=rf"{field.replace('.', r'[.]')}"):
            Scenario.from_dict(bad)
    with pytest.raises(ConfigError, match="leader_input"):
        Scenario.from_dict({**d, "leader_input": {"amplitude": [1.0], "frequency": [1.0], "rows": [0], "x": 1}})


def test_no_certificate_for_a_maneuvering_leader():
    from petic_env import shield, theory

    sc = UAV.replace(leader_input=INPUT)
    with pytest.raises(ConfigError, match="leader_input"):
        shield.certify(sc, BENCH)
    assert any("leader_input" in w for w in theory.applicability_warnings(sc, BENCH))


@pytest.mark.parametrize("scheme", ["euler", "milstein"])
def test_every_engine_agrees_with_all_three_features_together(scheme):
    """Additive noise (independent multiplicative noise too), a maneuvering leader and a mixed threshold at once:
    every simulation engine against the reference (same seed: events exactly, states to round-off), and the two
    env engines against each other."""
    fs = tuple(dataclasses.replace(f, additive_noise=0.2 * np.eye(f.dim) + 0.05) for f in UAV.followers)
    c = BENCH.replace(trigger_offset=0.05)
    sc = UAV.replace(followers=fs, leader_input=INPUT, noise="independent",
                     controllers={**UAV.controllers, "certified": c})
    ref = pe.simulate(sc, paths=16, seed=9, horizon=0.5, engine="reference", scheme=scheme)
    for engine in ENGINES[1:]:
        r = pe.simulate(sc, paths=16, seed=9, horizon=0.5, engine=engine, scheme=scheme)
        np.testing.assert_allclose(r.x, ref.x, rtol=1e-10, atol=1e-10, err_msg=engine)
        np.testing.assert_array_equal(r.fired, ref.fired)
    got = [_run_env(_env(sc, backend, action_mode="threshold", scheme=scheme), np.full((3, NF), 1.01))
           for backend in ("numba", "numpy")]
    for a, b in zip(*got, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
