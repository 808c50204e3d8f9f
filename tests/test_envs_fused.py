"""The generated lane loops (petic_env.envs.fused) against the row helpers they replace.

The lane loops keep the order of every sum of the row helpers, in the working
precision, so a kernel that uses them must give bitwise the same episodes as
one that does not (``EnvKernel(core, use_fused=False)``): the same states,
observations, rewards, infos and step counters, on full chunks and on the
partial chunk that falls back to the row helpers.
"""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest

from petic_env.envs import fused
from petic_env.envs.core import EnvConfig, PeticCore
from petic_env.envs.kernel import CHUNK, FUSED_MIN_CHUNK, PARALLEL_MIN_ENVS, EnvKernel
from petic_env.nonlinearity import Nonlinearity
from petic_env.scenarios import load_scenario
from petic_env.scenarios.generated import generated_scenario


def _variant_scenario():
    """uav_ugv with tanh terms on two followers, independent noise and per-update energy."""
    sc = load_scenario("uav_ugv")
    tanh = Nonlinearity("tanh", amplitude=(0.3, 0.2), frequency=(1.5, 0.7), inputs=(0, 1), outputs=(2, 3))
    fol = tuple(dataclasses.replace(f, nonlinearity=tanh) if i % 2 else f for i, f in enumerate(sc.followers))
    return dataclasses.replace(sc, followers=fol, noise="independent", energy_model="per_update", update_cost=0.05)


CONFIGS = {
    "certified-trigger": {},
    "printed-petic-diverges": {"controller": "petic"},
    "delay-reset-form": {"controller": "certified-delay"},
    "threshold": {"action_mode": "threshold"},
    "gain-sync-team": {"action_mode": "gain", "coordination": "synchronous", "team_reward": True,
                       "effort_weight": 0.1},
    "milstein-physical": {"scheme": "milstein", "model": "physical"},
    "tanh-independent-per-update": {"scenario": _variant_scenario, "controller": "certified-delay"},
    "generated-csr": {"scenario": lambda: generated_scenario(8, "random", seed=3), "action_mode": "threshold"},
}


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


@pytest.mark.parametrize("name", ["certified-trigger", "milstein-physical"])
def test_fused_float32(name):
    config = {**CONFIGS[name], "precision": "float32"}
    B = PARALLEL_MIN_ENVS + 3
    with_lanes, without = _core(B, config, True), _core(B, config, False)
    assert "np.float32(" in fused.generate_source(with_lanes.kernel.lanes.spec)
    _assert_bitwise(_episodes(with_lanes, 60), _episodes(without, 60))


def test_lane_loops_only_from_the_minimum_chunk():
    assert _core(FUSED_MIN_CHUNK - 1, {}, True).kernel.lanes is None
    k = _core(PARALLEL_MIN_ENVS + 3, {}, True).kernel
    assert k.lanes.spec.chunk == CHUNK and k.ic[22] == 1 and k.ic[23] == CHUNK
    assert tuple(k.ic[24:32]) == k.lanes.addresses and all(a != 0 for a in k.lanes.addresses)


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
    assert state["lanes"] is None and not state["ic"][22:32].any()  # no process-specific addresses
    copy = pickle.loads(pickle.dumps(core))
    assert copy.kernel.lanes is not None and tuple(copy.kernel.ic[24:32]) == copy.kernel.lanes.addresses
    _assert_bitwise(_episodes(copy, 20), _episodes(core, 20))
