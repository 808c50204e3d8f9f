"""The generated lane loops (petic_env.envs.fused) against the row helpers they replace.

The lane loops call the same laws as the row helpers and keep the order of
every sum, so a kernel that uses them must give bitwise the same episodes as
one that does not (``EnvKernel(core, use_fused=False)``): the same states,
observations, rewards, infos and step counters, on full chunks and on the
partial chunk that falls back to the row helpers.
"""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest
from env_configs import CONFIGS  # tests/ is on sys.path

from petic_env.envs import fused
from petic_env.envs.core import EnvConfig, PeticCore
from petic_env.envs.kernel import CHUNK, FUSED_MIN_CHUNK, LANE_FIELDS, PARALLEL_MIN_ENVS, EnvKernel
from petic_env.scenarios.generated import generated_scenario


def _core(B: int, config: dict, use_fused: bool) -> PeticCore:
    kw = {k: (v() if callable(v) else v) for k, v in config.items()}
    core = PeticCore(EnvConfig(horizon=0.3, **kw), num_envs=B)
    core.kernel = EnvKernel(core, use_fused=use_fused)
    core._run_kernel(0, None, np.zeros(B, dtype=bool))
    core.reset(np.ones(B, bool), [np.random.default_rng(100 + b) for b in range(B)])
    return core


def _actions(core: PeticCore, arng: np.random.Generator) -> np.ndarray:
    B, N, mode = core.B, core.N, core.config.action_mode
    if mode == "trigger":
        return arng.integers(0, 2, (B, N)) * (arng.random((B, 1)) < 0.5)
    if mode == "threshold":
        return arng.uniform(1.0, 2.0, (B, N))
    return arng.uniform(-1.0, 1.0, (B, N))


def _snapshot(core: PeticCore, out: dict | None) -> list[np.ndarray]:
    arrays = [core.global_state(), core.W(), core.square_integral, core.loop.S, core.loop.k, core.loop.alive,
              core.last_W, core.psi, core.last_update_t]
    if out is not None:
        arrays += [out[k] for k in sorted(out)]
    return [np.array(a, copy=True) for a in arrays]


def _episodes(core: PeticCore, steps: int) -> list[list[np.ndarray]]:
    arng = np.random.default_rng(1)
    records = [_snapshot(core, None)]
    for _ in range(steps):
        out = core.step(core.check_action(_actions(core, arng)))
        records.append(_snapshot(core, out))
        if out["truncated"].any():
            core.reset(out["truncated"])
            records.append(_snapshot(core, None))
    return records


def _assert_bitwise(a: list, b: list) -> None:
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        for x, y in zip(ra, rb, strict=True):
            assert x.dtype == y.dtype and x.shape == y.shape
            assert np.array_equal(x, y, equal_nan=True)
            if x.dtype.kind == "f":  # the sign of zeros too
                assert np.array_equal(np.signbit(x), np.signbit(y))


@pytest.mark.parametrize("name", list(CONFIGS))
def test_fused_kernel_is_bitwise_the_row_kernel(name):
    B = PARALLEL_MIN_ENVS + 3  # two full chunks (lane loops) and a partial one (row helpers)
    with_lanes = _core(B, CONFIGS[name], True)
    without = _core(B, CONFIGS[name], False)
    assert with_lanes.kernel.lanes is not None and without.kernel.lanes is None
    _assert_bitwise(_episodes(with_lanes, 110), _episodes(without, 110))  # 33 instants an episode: three resets


@pytest.mark.parametrize("name", ["certified-trigger", "threshold", "generated-csr"])
def test_fused_single_chunk_of_small_batches(name):
    B = FUSED_MIN_CHUNK  # the serial driver, one chunk as wide as the batch
    with_lanes, without = _core(B, CONFIGS[name], True), _core(B, CONFIGS[name], False)
    assert with_lanes.kernel.lanes.spec.chunk == B
    _assert_bitwise(_episodes(with_lanes, 110), _episodes(without, 110))


def test_lane_loops_only_from_the_minimum_chunk():
    assert _core(FUSED_MIN_CHUNK - 1, {}, True).kernel.lanes is None
    k = _core(PARALLEL_MIN_ENVS + 3, {}, True).kernel
    v = k._plan_values
    assert k.lanes.spec.chunk == CHUNK and v["fused"] and v["fused_chunk"] == CHUNK
    assert tuple(v[f] for f in LANE_FIELDS) == k.lanes.addresses and all(a != 0 for a in k.lanes.addresses)


def test_generated_source_goes_to_the_cache_directory(tmp_path, monkeypatch):
    monkeypatch.setenv("PETIC_ENV_CACHE", str(tmp_path))
    spec = _core(FUSED_MIN_CHUNK, {}, True).kernel.lanes.spec
    spec = dataclasses.replace(spec, chunk=spec.chunk + 1)  # not built in this process yet
    lanes = fused.build(spec)
    sources = fused.generate_sources(spec)
    assert set(lanes.paths) == set(fused.FUNCTIONS) == set(sources)
    for name, path in lanes.paths.items():
        assert path.parent == tmp_path / "fused" and path.read_text() == sources[name]
    again = fused.build(spec)
    assert again.addresses == lanes.addresses  # memoised per source


def test_reward_weights_are_run_time_values():
    """Configurations that differ only in the reward weights share every compiled lane function."""
    a = _core(PARALLEL_MIN_ENVS + 3, {}, True).kernel
    b = _core(PARALLEL_MIN_ENVS + 3, {"communication_weight": 0.37, "tracking_weight": 2.5}, True).kernel
    assert a.lanes.addresses == b.lanes.addresses
    config = {"communication_weight": 0.37, "tracking_weight": 2.5, "effort_weight": 0.2}
    B = PARALLEL_MIN_ENVS + 3
    _assert_bitwise(_episodes(_core(B, config, True), 40), _episodes(_core(B, config, False), 40))


def test_pickled_kernel_rebuilds_its_lane_addresses():
    core = _core(PARALLEL_MIN_ENVS + 3, {}, True)
    state = core.kernel.__getstate__()
    v = state["_plan_values"]
    assert state["lanes"] is None and state["plan"] is None  # no process-specific addresses or structrefs
    assert not v["fused"] and not any(v[f] for f in LANE_FIELDS)
    copy = pickle.loads(pickle.dumps(core))
    cv = copy.kernel._plan_values
    assert copy.kernel.lanes is not None and tuple(cv[f] for f in LANE_FIELDS) == copy.kernel.lanes.addresses
    _assert_bitwise(_episodes(copy, 20), _episodes(core, 20))


def test_dense_weight_matrix_builds_and_matches():
    """A dense P (300 upper-triangle terms in y^T P y): the sums are statements, not one nested expression
    (a nested expression of ~200 terms is a SyntaxError in Python's parser)."""
    core = PeticCore(EnvConfig(horizon=0.3, backend="numpy"), num_envs=1)
    dim = core.N * core.m
    A = np.random.default_rng(0).standard_normal((dim, dim))
    config = {"controller": core.controller.replace(trigger_weight=A @ A.T / dim + np.eye(dim)),
              "action_mode": "threshold"}
    B = PARALLEL_MIN_ENVS + 3
    with_lanes, without = _core(B, config, True), _core(B, config, False)
    assert len(with_lanes.kernel.lanes.spec.qk) == dim * (dim + 1) // 2
    _assert_bitwise(_episodes(with_lanes, 40), _episodes(without, 40))


def test_large_scenarios_use_the_row_code():
    sc = generated_scenario(40, "ring", seed=3)  # N m = 240 rows of y: beyond FUSED_MAX_ROWS
    core = _core(FUSED_MIN_CHUNK, {"scenario": sc}, True)
    assert core.kernel.lanes is None and not core.kernel.use_lanes
    out = core.step(core.check_action(np.ones((core.B, core.N))))
    assert np.isfinite(out["env_reward"]).all()


@pytest.mark.parametrize("milstein", [False, True])
def test_csr_substep_equals_the_row_helpers(milstein):
    """The sub-step of a pattern with more than two entries per row (the CSR branch; the configurations
    above are all two-entry ELL rows) against ``nonlinear_rows`` + ``sde_csr`` on random lanes."""
    from petic_env.engines.plan import KernelPlan, step_pattern
    from petic_env.engines.rows import nonlinear_rows, sde_csr

    core = _core(FUSED_MIN_CHUNK, {}, True)
    base = core.kernel.lanes.spec
    plan = KernelPlan.build(core.scenario, core.controller, model=core.config.model)
    plan.A, plan.G2 = plan.A.copy(), plan.G2.copy()
    plan.A[9, 0], plan.A[20, 5], plan.G2[9, 9] = 0.013, -0.2, 0.05  # rows 9 and 20 get a third entry
    ell, ptr, cols, (ca, cg, ch) = step_pattern(plan)
    assert not ell
    fl = lambda a: tuple(float(v) for v in np.ravel(a))  # noqa: E731
    CH = 32
    spec = dataclasses.replace(base, chunk=CH, ell=False, step_ptr=tuple(int(v) for v in ptr),
                               step_cols=tuple(int(v) for v in cols.ravel()), ca=fl(ca), cg=fl(cg), ch=fl(ch),
                               milstein=milstein)
    fn = fused._load("substep", fused.generate_sources(spec)["substep"])[0]
    rng = np.random.default_rng(0)
    D, n_terms, n_noise = spec.D, len(spec.term_in), max(spec.noise_index) + 1
    S = rng.standard_normal((D, CH)) * 3
    wb = rng.standard_normal((n_noise, CH)) * 0.05
    N1, a1, big = np.zeros((D, CH)), np.zeros(CH), np.ones(1, np.int64)
    fn.ctypes(S.ctypes.data, N1.ctypes.data, wb.ctypes.data, a1.ctypes.data, big.ctypes.data)
    F = np.zeros((n_terms + 1, CH))
    N2, a2, r = np.zeros((D, CH)), np.zeros(CH), np.zeros((3, CH))
    nonlinear_rows(S, F, np.array(spec.term_in), np.array(spec.term_code), np.array(spec.term_amp),
                   np.array(spec.term_rate))
    sde_csr(S, N2, ptr, cols, ca, cg, ch, np.array(spec.fidx), F, np.array(spec.noise_index), wb,
            core.scenario.dt, milstein, a2, r[0], r[1], r[2])
    assert big[0] == 0
    _assert_bitwise([[N1, a1]], [[N2, a2]])


def test_a_failed_build_falls_back_to_the_row_code(monkeypatch):
    def broken(spec):
        raise SyntaxError("generated source")

    monkeypatch.setattr(fused, "build", broken)
    with pytest.warns(RuntimeWarning, match="row code"):
        core = PeticCore(EnvConfig(horizon=0.3), num_envs=FUSED_MIN_CHUNK)
    assert core.kernel.lanes is None and not core.kernel.use_lanes
    core.reset(np.ones(core.B, bool))
    core.step(core.check_action(np.ones((core.B, core.N))))


def test_kernel_pickled_by_an_earlier_release_is_refused_with_a_message():
    """The packed-array layout of earlier releases (``fc``/``ic``) cannot be restored: a clear error."""
    kernel = _core(FUSED_MIN_CHUNK, {}, True).kernel
    state = kernel.__getstate__()
    state["ic"] = np.zeros(32, np.int64)
    del state["_plan_values"]
    old = EnvKernel.__new__(EnvKernel)
    with pytest.raises(ValueError, match="earlier release"):
        old.__setstate__(state)


def test_generated_sources_carry_the_generator_hash():
    spec = _core(FUSED_MIN_CHUNK, {}, True).kernel.lanes.spec
    for src in fused.generate_sources(spec).values():
        assert f"# generator {fused._generator_hash()}" in src
