"""The compiled env step (petic_env.envs.kernel) against the numpy reference path of PeticCore.

Both paths draw the same Wiener increments; they differ only in summation order
and in the polynomial sine, so every output agrees to rounding: integers and
flags exactly, floats to a relative 1e-9 (absolute 1e-12 for observations,
whose consensus-error entries are differences of O(1) numbers).
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from env_configs import CONFIGS  # tests/ is on sys.path

from petic_env.envs.core import EnvConfig, PeticCore
from petic_env.envs.kernel import CHUNK, PARALLEL_MIN_ENVS, _run_parallel, _run_serial
from petic_env.errors import ConfigError


def _episodes(backend: str, B: int, steps: int, config: dict) -> list:
    kw = {k: (v() if callable(v) else v) for k, v in config.items()}
    core = PeticCore(EnvConfig(backend=backend, horizon=0.3, **kw), num_envs=B)
    core.reset(np.ones(B, bool), [np.random.default_rng(100 + b) for b in range(B)])
    arng = np.random.default_rng(1)
    mode = core.config.action_mode
    records = []
    for _ in range(steps):
        if mode == "trigger":
            a = arng.integers(0, 2, (B, core.N)) * (arng.random((B, 1)) < 0.5)
        elif mode == "threshold":
            a = arng.uniform(1.0, 2.0, (B, core.N))
        else:
            a = arng.uniform(-1.0, 1.0, (B, core.N))
        out = core.step(core.check_action(a))
        records.append((core.global_state().copy(), {k: np.copy(v) for k, v in out.items()}, core.W().copy(),
                        core.square_integral.copy(), core.loop.S.copy(), core.loop.k.copy()))
        if out["truncated"].any():
            core.reset(out["truncated"])
            records.append((core.global_state().copy(), None, core.W().copy(), core.square_integral.copy(),
                            core.loop.S.copy(), core.loop.k.copy()))
    return records


@pytest.mark.parametrize("name", list(CONFIGS))
@pytest.mark.parametrize("B", [1, CHUNK + 5, PARALLEL_MIN_ENVS + 3])
def test_compiled_step_equals_numpy_path(name, B):
    steps = 45 if B < PARALLEL_MIN_ENVS else 12
    fast = _episodes("numba", B, steps, CONFIGS[name])
    ref = _episodes("numpy", B, steps, CONFIGS[name])
    assert len(fast) == len(ref)
    for (g1, o1, w1, q1, s1, k1), (g2, o2, w2, q2, s2, k2) in zip(fast, ref, strict=True):
        np.testing.assert_array_equal(k1, k2)
        np.testing.assert_allclose(s1, s2, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(g1, g2, rtol=1e-6, atol=1e-12)    # float32 observations
        np.testing.assert_allclose(w1, w2, rtol=1e-9, atol=1e-300)
        np.testing.assert_allclose(q1, q2, rtol=1e-9)
        assert (o1 is None) == (o2 is None)
        if o1 is None:
            continue
        assert o1.keys() == o2.keys()
        for key in o1:
            if o1[key].dtype.kind in "bi":
                np.testing.assert_array_equal(o1[key], o2[key], err_msg=key)
            else:
                np.testing.assert_allclose(o1[key], o2[key], rtol=1e-8, atol=1e-20, err_msg=key)


@pytest.mark.parametrize("B", [CHUNK + 5, PARALLEL_MIN_ENVS + 3])
def test_divergence_inside_uniform_chunks_equals_numpy_path(B):
    """The printed gains diverge within the first second when agents fire often: with each env firing at its
    own rate, chunks that start a sub-step uniform (every env alive, inside a full period) lose envs in it,
    at different steps. Divergence steps, step counters, states and the integral of |y|^2 equal the numpy
    path's."""
    cores = {}
    for backend in ("numba", "numpy"):
        core = PeticCore(EnvConfig(backend=backend, controller="petic", horizon=1.0), num_envs=B)
        core.reset(np.ones(B, bool), [np.random.default_rng(300 + b) for b in range(B)])
        arng = np.random.default_rng(2)
        rate = np.linspace(0.3, 1.0, B)[:, None]  # (B, 1) firing probability of env b
        for _ in range(core.n_instants):
            core.step(core.check_action((arng.random((B, core.N)) < rate).astype(float)))
        cores[backend] = core
    fast, ref = cores["numba"], cores["numpy"]
    assert len(np.unique(ref.loop.diverged_step[~ref.loop.alive])) > 1  # at different steps within a chunk
    np.testing.assert_array_equal(fast.loop.alive, ref.loop.alive)
    np.testing.assert_array_equal(fast.loop.diverged_step, ref.loop.diverged_step)
    np.testing.assert_array_equal(fast.loop.k, ref.loop.k)
    np.testing.assert_allclose(fast.loop.S, ref.loop.S, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fast.square_integral, ref.square_integral, rtol=1e-9)


def test_kernel_driver_by_batch_size():
    """One step function (``_chunk``): chunks one after the other below ``PARALLEL_MIN_ENVS`` envs, in
    parallel threads from there on."""
    drivers = {B: PeticCore(EnvConfig(), num_envs=B).kernel._run for B in (1, 2, CHUNK + 1, PARALLEL_MIN_ENVS)}
    assert drivers[1] is _run_serial and drivers[2] is _run_serial and drivers[CHUNK + 1] is _run_serial
    assert drivers[PARALLEL_MIN_ENVS] is _run_parallel


def test_the_printed_gains_diverge_on_both_paths():
    """Firing every period with the printed gains runs away; both paths stop at the same step."""
    res = {}
    for backend in ("numba", "numpy"):
        core = PeticCore(EnvConfig(backend=backend, controller="petic"), num_envs=2)
        core.reset(np.ones(2, bool), [np.random.default_rng(b) for b in range(2)])
        for _ in range(100):
            out = core.step(np.ones((2, core.N)))
            if out["truncated"].all():
                break
        res[backend] = (out["diverged"].copy(), core.loop.diverged_step.copy())
    assert res["numba"][0].all()
    np.testing.assert_array_equal(res["numba"][1], res["numpy"][1])


@pytest.mark.parametrize("mode,bad", [("trigger", 2.0), ("trigger", np.nan), ("threshold", 0.5),
                                      ("threshold", np.nan), ("gain", 9.0), ("gain", np.inf)])
@pytest.mark.parametrize("block", [1, 1024])
@pytest.mark.parametrize("B", [1, 3, PARALLEL_MIN_ENVS + 3])
def test_invalid_action_changes_nothing(mode, bad, block, B):
    """With noise blocks of 1 sub-step a top-up is due before every step, and the actions are checked
    before it; with 1024 none is due after the first step, and the compiled driver checks them itself
    (the scalar, serial and parallel ones)."""
    cores = [PeticCore(EnvConfig(action_mode=mode, noise_block=block), num_envs=B) for _ in range(2)]
    good = np.ones((B, cores[0].N)) * (1.0 if mode != "gain" else 0.5)
    for core in cores:
        core.reset(np.ones(B, bool), [np.random.default_rng(b) for b in range(B)])
        core.step(core.check_action(good))
    core, twin = cores
    assert core.noise.ready(core.q) == (block > core.q)  # which check runs
    before = (core.loop.S.copy(), core.loop.k.copy(), core.noise.pos.copy(), core.noise.fill.copy(),
              core.noise.buf.copy(), core.instant.copy(), core.global_state().copy(), core.W().copy())
    a = good.copy()
    a[B // 2, 2] = bad
    slack = core.noise._slack  # the count of increments known to be left (a top-up is skipped on it)
    with pytest.raises(ConfigError, match="action"):
        core.step(core.check_action(a))
    assert core.noise._slack == slack
    after = (core.loop.S, core.loop.k, core.noise.pos, core.noise.fill, core.noise.buf, core.instant,
             core.global_state(), core.W())
    for x, y in zip(before, after, strict=True):
        np.testing.assert_array_equal(x, y)
    for _ in range(2):  # and the hidden state: the next steps equal those of a twin that never saw it
        o1, o2 = core.step(core.check_action(good)), twin.step(twin.check_action(good))
        for k in o1:
            np.testing.assert_array_equal(o1[k], o2[k])
        np.testing.assert_array_equal(core.global_state(), twin.global_state())


def test_backend_is_validated():
    with pytest.raises(ConfigError, match="backend"):
        EnvConfig(backend="cuda")


# ---------------------------------------------------------------------- outputs are never recycled while held
def test_held_outputs_are_not_overwritten():
    """Outputs come from a recycling pool; an array (or a view of it) the caller keeps is never reused."""
    import petic_env

    env = petic_env.parallel_env()
    obs, _ = env.reset(seed=0)
    kept = [(obs, {a: o.copy() for a, o in obs.items()})]
    for _ in range(12):
        obs, *_ = env.step({a: 1 for a in env.agents})
        kept.append((obs, {a: o.copy() for a, o in obs.items()}))
    for held, snapshot in kept:
        for a in held:
            np.testing.assert_array_equal(held[a], snapshot[a])
    for B in (5, PARALLEL_MIN_ENVS):  # fresh arrays, and the recycling pool of large batches
        core = PeticCore(EnvConfig(), num_envs=B)
        core.reset(np.ones(B, bool))
        outs = [core.step(np.ones((B, core.N))) for _ in range(10)]
        states = [core.global_state()]
        snap = [{k: v.copy() for k, v in o.items()} for o in outs]
        state_snap = states[0].copy()
        for _ in range(10):
            core.step(np.zeros((B, core.N)))
        for o, s in zip(outs, snap, strict=True):
            for k in o:
                np.testing.assert_array_equal(o[k], s[k])
        np.testing.assert_array_equal(states[0], state_snap)
        assert states[0] is not core.global_state()


def test_buffer_pool_reuses_only_released_arrays():
    from petic_env.envs.kernel import BufferPool

    pool = BufferPool(depth=2)
    a = pool.get((3,), np.float64)
    b = pool.get((3,), np.float64)
    assert a is not b                      # a is still held
    view = b[1:]
    del b
    assert pool.get((3,), np.float64) is not view.base  # a view keeps it alive
    a_id = id(a)
    del a
    assert id(pool.get((3,), np.float64)) == a_id       # released: recycled


# ---------------------------------------------------------------------- noise streams
@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_noise_block_size_does_not_change_an_episode(backend):
    """Top-up keeps the generator's sequence: blocks of 1 (< Delta/dt), 7 and 1024 give the same
    episodes, the ones after resets without a new generator included (the stream continues)."""
    finals = []
    for block in (1, 7, 1024):
        core = PeticCore(EnvConfig(noise_block=block, backend=backend, horizon=0.6), num_envs=2)
        rngs = [np.random.default_rng(5), np.random.default_rng(6)]
        core.reset(np.ones(2, bool), rngs)
        ends = []
        for episode in range(3):
            while not core.step(np.ones((2, core.N)))["truncated"].any():
                pass
            ends.append(core.loop.S.copy())
            core.reset(np.ones(2, bool), rngs if episode == 0 else None)  # same generators, or none
        finals.append(np.stack(ends))
    assert not np.array_equal(finals[0][0], finals[0][1])  # the episodes differ from each other
    np.testing.assert_array_equal(finals[0], finals[1])
    np.testing.assert_array_equal(finals[0], finals[2])


def test_compiled_refill_equals_one_generator_call_per_env():
    """The compiled top-up (numba's Generator, threads over envs) leaves the same buffers, positions and
    generator states as NumPy's ``standard_normal(out=...)`` per env, with reseeding in between."""
    from petic_env.envs.core import NoiseStreams

    B, n_noise, q = 300, 2, 3
    streams = []
    for compiled in (True, False):
        ns = NoiseStreams(B, n_noise, 0.003, block=7, max_draw=q, compiled=compiled)
        ns.COMPILED_REFILL_MIN = 1  # every refill through the compiled path
        for b in range(B):
            ns.seed(b, np.random.default_rng(1000 + b))
        streams.append(ns)
    use = np.random.default_rng(0)
    for it in range(80):
        take = use.integers(0, q + 1, size=B)
        reseed = use.choice(B, size=5, replace=False) if it % 10 == 3 else []
        for ns in streams:
            for b in reseed:
                ns.seed(int(b), np.random.default_rng(int(5000 + 7 * it + b)))
            ns.ensure(q)
            ns.pos += take
    a, b_ = streams
    assert a._typed is not None  # the compiled path ran
    np.testing.assert_array_equal(a.pos, b_.pos)
    np.testing.assert_array_equal(a.fill, b_.fill)
    for k in range(B):
        np.testing.assert_array_equal(a.buf[k, :a.fill[k]], b_.buf[k, :b_.fill[k]])
    assert [g.standard_normal() for g in a.rngs] == [g.standard_normal() for g in b_.rngs]
    copy = pickle.loads(pickle.dumps(a))  # the typed List is rebuilt after unpickling
    copy.ensure(q)
    assert copy._typed is None or len(copy._typed) == B
    # envs sharing one generator are topped up one after another (in env order), never from two threads
    shared = []
    for compiled in (True, False):
        ns = NoiseStreams(B, n_noise, 0.003, block=7, max_draw=q, compiled=compiled)
        ns.COMPILED_REFILL_MIN = 1
        g = np.random.default_rng(3)
        for k in range(B):
            ns.seed(k, g)
        ns.ensure(q)
        shared.append(ns.buf.copy())
    np.testing.assert_array_equal(shared[0], shared[1])


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_unseeded_reset_continues_the_stream(backend):
    """Two episodes after one seed use the generator's first 2 x (steps per episode) normals, in order:
    the second episode equals a run whose buffer was filled from the same generator after the first."""
    cfg = EnvConfig(backend=backend, horizon=0.3)
    core = PeticCore(cfg, num_envs=1)
    core.reset(np.ones(1, bool), [np.random.default_rng(9)])
    while not core.step(np.ones((1, core.N)))["truncated"].any():
        pass
    core.reset(np.ones(1, bool))
    while not core.step(np.ones((1, core.N)))["truncated"].any():
        pass
    second = core.loop.S.copy()
    # the same, with the first episode's normals drawn off the generator by hand
    rng = np.random.default_rng(9)
    rng.standard_normal(core.n_steps * core.noise.n_noise)
    fresh = PeticCore(cfg, num_envs=1)
    fresh.reset(np.ones(1, bool), [rng])
    while not fresh.step(np.ones((1, fresh.N)))["truncated"].any():
        pass
    np.testing.assert_array_equal(second, fresh.loop.S)


# ---------------------------------------------------------------------- ParallelEnv action parsing
def test_parallel_env_accepts_python_numpy_scalars_and_arrays():
    import petic_env

    results = []
    for make in (int, np.int64, np.bool_, lambda v: np.array(v), lambda v: np.array([v])):
        env = petic_env.parallel_env()
        env.reset(seed=3)
        for t in range(5):
            _, rew, *_ = env.step({a: make(t % 2) for a in env.agents})
        results.append(rew)
    assert all(r == results[0] for r in results)
    env = petic_env.parallel_env()
    env.reset(seed=3)
    with pytest.raises(ConfigError, match=r"actions\[uav_0\]"):
        env.step({a: np.array([1, 0]) if a == "uav_0" else 1 for a in env.agents})
    with pytest.raises(ConfigError, match="actions"):
        env.step({a: 3 for a in env.agents})


def test_env_survives_pickle_and_deepcopy():
    """A pickled or copied env (e.g. sent to a worker) goes on exactly like the original."""
    import copy
    import pickle

    import petic_env

    env = petic_env.parallel_env()
    env.reset(seed=1)
    for _ in range(5):
        env.step({a: 1 for a in env.agents})
    clones = [pickle.loads(pickle.dumps(env)), copy.deepcopy(env)]
    for _ in range(5):
        act = {a: 1 for a in env.agents}
        obs, rew, *_ = env.step(act)
        for c in clones:
            o, r, *_ = c.step(act)
            assert r == rew
            for a in obs:
                np.testing.assert_array_equal(o[a], obs[a])
    for c in clones:
        assert c.core.loop.S.base is c.core.kernel.S_T


def test_flush_subnormals_was_removed():
    """The opt-in MXCSR flush is gone (issue 22): the argument is an unknown one, naming the valid ones."""
    with pytest.raises(TypeError, match="flush_subnormals"):
        EnvConfig.from_kwargs({"flush_subnormals": True})


@pytest.mark.parametrize("backend", ["numba", "numpy"])
@pytest.mark.parametrize("B", [1, CHUNK + 5, PARALLEL_MIN_ENVS + 3])
def test_observations_have_no_float32_subnormals(backend, B):
    """Every impulse fires, so the fastest-decaying y_i and e_i entries are in float32's subnormal range
    (1.4e-45 to 1.2e-38) from about step 52; they must be zeros of the same sign, every other one as before."""
    tiny = np.finfo(np.float32).tiny
    core = PeticCore(EnvConfig(backend=backend), num_envs=B)
    core.reset(np.ones(B, bool), [np.random.default_rng(7 + b) for b in range(B)])
    N, m, od = core.N, core.m, 2 * core.m + 4
    H = core._H
    seen = 0
    for _ in range(100):
        core.step(core.check_action(np.ones((B, N), dtype=np.int64)))
        y = core.loop.y                                                # (B, N, m) float64
        ye = np.concatenate([y, np.einsum("ij,bjm->bim", H, y)], axis=2)  # (B, N, 2m)
        g = core.global_state()[:, :N * od].reshape(B, N, od)[:, :, :2 * m]
        sub = (ye != 0.0) & (np.abs(ye) < tiny)
        seen += int(sub.sum())
        assert np.all((g == 0.0) | (np.abs(g) >= tiny)), "a float32 subnormal in the observations"
        np.testing.assert_array_equal(g[sub], 0.0)
        np.testing.assert_array_equal(np.signbit(g[sub]), np.signbit(ye[sub]))
        normal = ~sub
        np.testing.assert_allclose(g[normal], ye[normal].astype(np.float32), rtol=1e-6, atol=0.0)
    assert seen > 0  # the run passed through the range (else this test could not fail)


def test_step_results_are_named_alike_on_both_paths():
    """The compiled step's results come by name (kernel.StepOutputs) with the numpy path's names, shapes and
    meaning: a step where every agent fires reports fired everywhere, its messages as sent + received, and
    updates equal to one."""
    from petic_env.envs.kernel import ENV_COLUMNS, FLAG_COLUMNS, FLOAT_ROWS, INT_ROWS

    outs = {}
    for backend in ("numba", "numpy"):
        core = PeticCore(EnvConfig(backend=backend), num_envs=3)
        core.reset(np.ones(3, bool), [np.random.default_rng(b) for b in range(3)])
        outs[backend] = core.step(core.check_action(np.ones((3, core.N), dtype=np.int64)))
    fast, ref = outs["numba"], outs["numpy"]
    assert fast.keys() == ref.keys()
    assert set(fast) == {*FLOAT_ROWS[:3], *INT_ROWS, *ENV_COLUMNS, *FLAG_COLUMNS}
    for key in fast:
        assert fast[key].shape == ref[key].shape, key
    assert fast["fired"].dtype == bool and fast["fired"].all()
    np.testing.assert_array_equal(fast["step_messages"], fast["sent"] + fast["received"])
    np.testing.assert_array_equal(fast["updates"], 1)
    np.testing.assert_allclose(fast["env_reward"], fast["reward"].sum(axis=1))
