"""Every engine against the reference, on every registered variant of the closed loop.

The cases are enumerated from the registries of :mod:`petic_env.laws` (``REGISTRIES``), so a new
nonlinearity kind, trigger rule, impulse form, scheme, action mode or reward term is tested on every
engine as soon as it is registered. Same seed, same Wiener increments: trigger events, update counts
and divergence must be equal exactly; moments and states to round-off (the engines sum in different
orders and the fast engine's sine is a polynomial, < 2 ulp).

Simulation engines (:func:`petic_env.simulate`): ``fast`` and ``torch`` against ``reference``.
Env engines (:class:`petic_env.envs.core.PeticCore`): the compiled step with its three drivers (one
env: scalar loops; a few: chunked row code; many: parallel chunks with the generated lane loops)
against the numpy path.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest

import petic_env as pe
from petic_env.engines.rows import HAVE_NUMBA
from petic_env.envs.core import EnvConfig, PeticCore
from petic_env.errors import ConfigError, SimulationDiverged
from petic_env.laws import REGISTRIES
from petic_env.laws import nonlinearity as nl_law
from petic_env.laws.trigger import ENV_RULES, SIMULATION_RULES
from petic_env.nonlinearity import Nonlinearity

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")

SC = pe.load_scenario("uav_ugv")
try:
    import torch  # noqa: F401

    SIM_ENGINES = ["fast", "torch"]
except ImportError:  # pragma: no cover
    SIM_ENGINES = ["fast"]


def with_kind(kind: str) -> pe.Scenario:
    """uav_ugv with every follower's nonlinearity of ``kind`` (positions -> velocities)."""
    followers = []
    for f in SC.followers:
        half = f.dim // 2
        if kind == "none":
            nl = Nonlinearity()
        elif kind == "linear":
            M = np.zeros((f.dim, f.dim))
            M[half:, :half] = 0.3 * np.eye(half)
            nl = Nonlinearity(kind="linear", matrix=M)
        elif kind in {k.name for k in nl_law.ELEMENTWISE}:
            nl = Nonlinearity(kind=kind, amplitude=tuple(0.5 + 0.1 * j for j in range(half)),
                              frequency=tuple(0.3 + 0.2 * j for j in range(half)), inputs=tuple(range(half)),
                              outputs=tuple(half + j for j in range(half)))
        else:  # a new matrix kind: give it a builder here
            raise AssertionError(f"no test scenario for nonlinearity kind {kind!r}")
        followers.append(dataclasses.replace(f, nonlinearity=nl))
    return SC.replace(followers=tuple(followers))


BENCH = SC.controller("certified")


def _compare_sim(ref, got, rtol=1e-10):
    """Events exactly; moments and states to ``rtol`` (round-off, grown by the dynamics over the horizon)."""
    np.testing.assert_array_equal(got.live_paths, ref.live_paths)
    np.testing.assert_array_equal(got.fired, ref.fired)               # trigger events exactly
    np.testing.assert_array_equal(got.updates, ref.updates)
    np.testing.assert_array_equal(got.agent_updates, ref.agent_updates)
    np.testing.assert_array_equal(got.diverged, ref.diverged)
    np.testing.assert_array_equal(got.diverged_time, ref.diverged_time)
    np.testing.assert_allclose(got.times, ref.times)
    np.testing.assert_allclose(got.mean_square, ref.mean_square, rtol=rtol, atol=0)
    # the reference's two-pass std of identical paths at t = 0 is round-off (~1e-14), the others' 0
    # (M2 subtracts squares of the mean: its relative error is up to ~100x that of the mean here)
    np.testing.assert_allclose(got.mean_square_se, ref.mean_square_se, rtol=max(1e-8, 100 * rtol),
                               atol=1e-12 * float(np.nanmax(ref.mean_square)))
    scale = np.abs(ref.x).max()
    np.testing.assert_allclose(got.x, ref.x, rtol=rtol, atol=rtol * scale)
    np.testing.assert_allclose(got.W, ref.W, rtol=rtol, atol=0)


def _sim(engine, sc=SC, controller=BENCH, **kw):
    base = dict(trigger="petm", paths=13, seed=5, horizon=0.4, keep_paths=5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SimulationDiverged)
        return pe.simulate(sc, controller, engine=engine, **{**base, **kw})


# ---------------------------------------------------------------------- simulation engines
@pytest.mark.parametrize("engine", SIM_ENGINES)
@pytest.mark.parametrize("kind", REGISTRIES["nonlinearity"])
def test_simulation_engines_on_every_nonlinearity(engine, kind):
    sc = with_kind(kind)
    _compare_sim(_sim("reference", sc), _sim(engine, sc))


@pytest.mark.parametrize("engine", SIM_ENGINES)
@pytest.mark.parametrize("rule", SIMULATION_RULES)  # the env's rules (action, shielded) are tested below
def test_simulation_engines_on_every_trigger_rule(engine, rule):
    _compare_sim(_sim("reference", trigger=rule), _sim(engine, trigger=rule))


@pytest.mark.parametrize("engine", SIM_ENGINES)
@pytest.mark.parametrize("form", REGISTRIES["impulse_form"])
@pytest.mark.parametrize("preset", ["certified", "certified-delay"])  # (00), and (000) with its delay history
def test_simulation_engines_on_every_impulse_form(engine, form, preset):
    c = SC.controller(preset).replace(impulse_form=form)
    _compare_sim(_sim("reference", controller=c, horizon=0.6), _sim(engine, controller=c, horizon=0.6))


@pytest.mark.parametrize("engine", SIM_ENGINES)
@pytest.mark.parametrize("scheme", REGISTRIES["scheme"])
@pytest.mark.parametrize("model", ["analysis", "physical"])
def test_simulation_engines_on_every_scheme_and_model(engine, scheme, model):
    sc = SC.replace(noise="independent")
    kw = dict(scheme=scheme, model=model, record_every=4)
    _compare_sim(_sim("reference", sc, **kw), _sim(engine, sc, **kw))


@pytest.mark.parametrize("engine", SIM_ENGINES)
def test_simulation_engines_on_divergence_and_per_update_energy(engine):
    """The printed gains diverge under fixed-period impulses (each impulse expands the state, so the
    engines' round-off differences grow with it, by up to ~1e8 at the divergence bound: rtol 1e-6);
    per-update energy makes e^{-alpha tau} path-dependent."""
    _compare_sim(_sim("reference", controller="petic", trigger="periodic", horizon=0.6),
                 _sim(engine, controller="petic", trigger="periodic", horizon=0.6), rtol=1e-6)
    sc = SC.replace(energy_model="per_update", update_cost=0.05)
    _compare_sim(_sim("reference", sc), _sim(engine, sc))


def test_fast_engine_chunking_and_threads_do_not_change_numbers():
    """Chunks of paths (parallel threads) are layout: every chunk size and thread count gives the same
    numbers (bitwise: each path is computed the same way; only the pooling of sums differs, by round-off)."""
    from petic_env.engines.fast import run_fast
    from petic_env.engines.plan import KernelPlan

    plan = KernelPlan.build(SC, BENCH)
    runs = [run_fast(plan, np.random.default_rng(2), 37, 120, rule="petm", milstein=False, rec_every=1,
                     bound=1e12, keep=37, chunk=c, threads=t) for c, t in ((256, None), (4, 1), (5, 2))]
    for r in runs[1:]:
        np.testing.assert_array_equal(r.traj, runs[0].traj)
        np.testing.assert_array_equal(r.fired_keep, runs[0].fired_keep)
        np.testing.assert_allclose(r.rsum, runs[0].rsum, rtol=1e-13)


def test_blocks_of_paths_equal_chunked_runs():
    """More paths than ``path_block``: the blocks are the chunks of ``simulate_distributed`` (same seeds),
    so both give the same numbers; memory stays that of one block."""
    from petic_env.distributed import simulate_distributed

    kw = dict(trigger="petm", paths=10, seed=3, horizon=0.2, keep_paths=3)
    blocks = pe.simulate(SC, BENCH, path_block=4, **kw)
    assert blocks.meta["blocks"] == 3
    chunked = simulate_distributed(SC, BENCH, chunks=3, backend="local", **kw)
    np.testing.assert_array_equal(blocks.updates, chunked.updates)
    np.testing.assert_allclose(blocks.mean_square, chunked.mean_square, rtol=1e-12)
    np.testing.assert_allclose(blocks.mean_square_se, chunked.mean_square_se, rtol=1e-9,
                               atol=1e-12 * blocks.mean_square.max())  # t = 0: both ~0 (identical paths)
    np.testing.assert_array_equal(blocks.fired, chunked.fired)
    ref = pe.simulate(SC, BENCH, path_block=4, engine="reference", **kw)
    _compare_sim(ref, blocks)


def test_an_engine_that_cannot_run_says_which():
    with pytest.raises(ConfigError, match="engine"):
        pe.simulate(SC, BENCH, engine="gpu")
    with pytest.raises(ConfigError, match="device"):
        pe.simulate(SC, BENCH, engine="fast", device="cuda")
    with pytest.raises(ConfigError, match="kind"):
        nl_law.kind_code("spline")


# ---------------------------------------------------------------------- env engines
ENV_SIZES = [1, 6, 259]  # scalar driver; serial row code; parallel chunks with the generated lane loops


def _env_actions(config: EnvConfig, rng: np.random.Generator, B: int, N: int) -> np.ndarray:
    mode = config.action_mode
    if mode == "trigger":
        return (rng.integers(0, 2, (B, N)) * (rng.random((B, 1)) < 0.6)).astype(float)
    if mode == "threshold":
        return rng.uniform(*config.psi_bounds, (B, N))
    gains = rng.uniform(-1.3, -0.2, (B, N))
    if mode == "gain":
        return gains
    return np.concatenate([rng.random((B, N)) * (rng.random((B, 1)) < 0.6), gains], axis=1)  # impulse


def _env_run(backend: str, B: int, config: dict, steps: int = 14) -> list:
    core = PeticCore(EnvConfig(backend=backend, **{"horizon": 0.15, **config}), num_envs=B)
    core.reset(np.ones(B, bool), [np.random.default_rng(50 + b) for b in range(B)])
    rng = np.random.default_rng(9)
    rec = []
    for _ in range(steps):
        out = core.step(core.check_action(_env_actions(core.config, rng, B, core.N)))
        rec.append(({k: np.copy(v) for k, v in out.items()}, core.global_state().copy(), core.loop.S.copy()))
        if out["truncated"].any():
            core.reset(out["truncated"])
    return rec


def _compare_env(config: dict, B: int) -> None:
    fast, ref = _env_run("numba", B, config), _env_run("numpy", B, config)
    for (o1, g1, s1), (o2, g2, s2) in zip(fast, ref, strict=True):
        assert o1.keys() == o2.keys()
        for key in o1:
            if o1[key].dtype.kind in "bi":
                np.testing.assert_array_equal(o1[key], o2[key], err_msg=key)   # events, counts exactly
            else:
                np.testing.assert_allclose(o1[key], o2[key], rtol=1e-8, atol=1e-20, err_msg=key)
        np.testing.assert_allclose(s1, s2, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(g1, g2, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("B", ENV_SIZES)
@pytest.mark.parametrize("kind", REGISTRIES["nonlinearity"])
def test_env_engines_on_every_nonlinearity(kind, B):
    _compare_env({"scenario": with_kind(kind)}, B)


@pytest.mark.parametrize("B", ENV_SIZES)
@pytest.mark.parametrize("mode", REGISTRIES["action_mode"])
def test_env_engines_on_every_action_mode(mode, B):
    _compare_env({"action_mode": mode}, B)


@pytest.mark.parametrize("B", ENV_SIZES)
@pytest.mark.parametrize("form", REGISTRIES["impulse_form"])
def test_env_engines_on_every_impulse_form(form, B):
    c = SC.controller("certified-delay").replace(impulse_form=form)
    _compare_env({"controller": c, "horizon": 0.45}, B)


@pytest.mark.parametrize("B", ENV_SIZES)
@pytest.mark.parametrize("term", REGISTRIES["reward_term"])
def test_env_engines_on_every_reward_term(term, B):
    from petic_env.laws.reward import REWARD_TERMS

    weights = {REWARD_TERMS[t]: (1.0 if t == term else 0.0) for t in REWARD_TERMS}
    _compare_env({**weights, "horizon": 0.12}, B)  # 13 steps: an episode ends (the terminal term) in the run


@pytest.mark.parametrize("B", ENV_SIZES)
@pytest.mark.parametrize("shield", REGISTRIES["shield"])
def test_env_engines_on_every_shield(shield, B):
    """The safe modes (rule ``shielded``, the certified gain box) and ``psi_bounds="certified"``."""
    mode = {"petm": "trigger", "certified-gains": "gain", "petm+certified-gains": "impulse"}[shield]
    _compare_env({"action_mode": mode, "shield": shield, "coordination": "synchronous"}, B)
    if shield == "petm":
        _compare_env({"action_mode": "threshold", "psi_bounds": "certified", "coordination": "synchronous"}, B)


@pytest.mark.parametrize("B", ENV_SIZES)
@pytest.mark.parametrize("reward", REGISTRIES["reward_mode"])
def test_env_engines_on_every_reward_mode(reward, B):
    _compare_env({"reward": reward, "terminal_weight": 0.3, "horizon": 0.12}, B)  # an episode ends in the run


@pytest.mark.parametrize("B", ENV_SIZES)
@pytest.mark.parametrize("scheme", REGISTRIES["scheme"])
def test_env_engines_on_every_scheme(scheme, B):
    _compare_env({"scheme": scheme, "model": "physical"}, B)


def test_registries_are_what_the_engines_know():
    """Every registered kind has a compiled code and a test scenario; every rule a compiled code."""
    from petic_env.laws import trigger

    for kind in REGISTRIES["nonlinearity"]:
        with_kind(kind)
        if kind not in nl_law.MATRIX_KINDS:
            assert nl_law.ELEMENTWISE[nl_law.kind_code(kind)].name == kind
    assert [trigger.rule_code(r) for r in REGISTRIES["trigger"]] == list(range(len(REGISTRIES["trigger"])))
    assert set(SIMULATION_RULES) | set(ENV_RULES) == set(REGISTRIES["trigger"])  # every rule is run somewhere


# ---------------------------------------------------------------------- the compiled cache follows the laws
def test_editing_a_law_recompiles_the_engines_that_use_it(tmp_path):
    """numba keys a cache on the calling function's file; petic-env's locator adds the laws' hash, so a
    changed law is never served from a stale cache (two interpreters on a copy of the package). The probe is
    written as every compiled engine module is: its ``njit`` from :mod:`petic_env.engines` (whose import installs
    the locator; ``import petic_env`` alone is lazy and compiles nothing)."""
    import shutil

    pkg = Path(pe.__file__).parent
    copy = tmp_path / "petic_env"
    shutil.copytree(pkg, copy, ignore=shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc"))
    (copy / "_cache_probe.py").write_text(textwrap.dedent("""
        from petic_env.engines.rows import njit
        from petic_env.laws import sde

        @njit(cache=True)
        def probe(s, drift, diffusion, dw, dt):
            return sde.euler_maruyama(s, drift, diffusion, dw, dt)
    """))
    code = "from petic_env._cache_probe import probe; print(probe(1.0, 2.0, 3.0, 0.5, 0.1))"
    env = {"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"}

    def run() -> float:
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300,
                             cwd=tmp_path)
        assert out.returncode == 0, out.stderr
        return float(out.stdout.strip())

    assert run() == 1.0 + 2.0 * 0.1 + 3.0 * 0.5
    assert list(copy.glob("__pycache__/_cache_probe.probe-*.nbi"))  # it was cached
    law = copy / "laws" / "sde.py"
    law.write_text(law.read_text().replace("return s + drift * dt + diffusion * dw",
                                           "return s + drift * dt + 2.0 * diffusion * dw"))
    assert run() == 1.0 + 2.0 * 0.1 + 2.0 * 3.0 * 0.5  # recompiled, not the cached machine code
