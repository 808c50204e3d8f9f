"""Chunked Monte Carlo and map_tasks: local (default run) and on a local Ray (``-m ray``)."""

from __future__ import annotations

import json
import os
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import petic_env
from petic_env import distributed as dist
from petic_env.cli import main as petic_main
from petic_env.distributed import (
    DistributedTaskError,
    chunk_sizes,
    map_tasks,
    merge_results,
    simulate_distributed,
)
from petic_env.errors import ConfigError, SimulationDiverged

SHORT = {"trigger": "petm", "horizon": 0.12}
ARRAYS = ("times", "mean_square", "mean_square_se", "live_paths", "y", "x", "z", "W", "sample_times", "fired",
          "updates", "agent_updates", "diverged", "diverged_time")


def assert_identical(a: petic_env.SimulationResult, b: petic_env.SimulationResult) -> None:
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, name
        assert np.array_equal(x, y, equal_nan=True), name
    assert a.meta == b.meta


# ---------------------------------------------------------------------- chunking and seeding
def test_chunk_sizes_follow_array_split():
    for paths, chunks in [(10, 3), (7, 7), (100, 16), (5, 1)]:
        assert chunk_sizes(paths, chunks) == [len(c) for c in np.array_split(np.arange(paths), chunks)]
    for bad in (0, 11, 2.5):
        with pytest.raises(ConfigError, match="chunks"):
            chunk_sizes(10, bad)


def test_one_chunk_is_the_plain_run(uav_ugv):
    plain = petic_env.simulate(uav_ugv, "petic", paths=6, seed=5, keep_paths=6, **SHORT)
    one = simulate_distributed(uav_ugv, "petic", paths=6, seed=5, chunks=1, backend="local", keep_paths=6, **SHORT)
    for name in ARRAYS:
        assert np.array_equal(getattr(plain, name), getattr(one, name), equal_nan=True), name


def test_chunks_use_spawned_seeds_and_merge_exactly(uav_ugv):
    paths, K, seed = 11, 3, 7
    res = simulate_distributed(uav_ugv, "petic", paths=paths, seed=seed, chunks=K, backend="local",
                               keep_paths=paths, **SHORT)
    # chunk i is simulate() of its size on default_rng(SeedSequence(seed).spawn(K)[i])
    children = np.random.SeedSequence(seed).spawn(K)
    offs = np.cumsum([0] + chunk_sizes(paths, K))
    for i, size in enumerate(chunk_sizes(paths, K)):
        part = petic_env.simulate(uav_ugv, "petic", paths=size, rng=np.random.default_rng(children[i]),
                                  keep_paths=size, **SHORT)
        sl = slice(offs[i], offs[i + 1])
        assert np.array_equal(res.updates[sl], part.updates)
        assert np.array_equal(res.fired[sl], part.fired)
        assert np.array_equal(res.y[sl], part.y)
    # mean square and its SE are those of one batch of all paths
    sq = np.einsum("ktim,ktim->kt", res.y, res.y)
    np.testing.assert_allclose(res.mean_square, sq.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(res.mean_square_se, sq.std(axis=0, ddof=1) / np.sqrt(paths), rtol=1e-9, atol=1e-12)
    assert res.live_paths.tolist() == [paths] * res.times.size
    assert res.meta["chunks"] == K and res.meta["paths"] == paths
    np.testing.assert_array_equal(res.event_times(0), res.sample_times[res.fired[0]])


def test_keep_paths_are_the_first_paths(uav_ugv):
    full = simulate_distributed(uav_ugv, "petic", paths=9, seed=1, chunks=4, backend="local", keep_paths=9, **SHORT)
    few = simulate_distributed(uav_ugv, "petic", paths=9, seed=1, chunks=4, backend="local", keep_paths=4, **SHORT)
    assert few.y.shape[0] == 4
    np.testing.assert_array_equal(few.y, full.y[:4])
    np.testing.assert_array_equal(few.mean_square, full.mean_square)


def test_merge_with_diverged_paths(uav_ugv):
    kw = {"paths": 12, "seed": 0, "chunks": 4, "backend": "local", "keep_paths": 12, "divergence_bound": 15.0,
          "horizon": 0.3, "trigger": "none"}
    with pytest.warns(SimulationDiverged):
        res = simulate_distributed(uav_ugv, "petic", **kw)
    assert 0 < res.diverged.sum() < 12
    live = (~res.diverged).sum()
    assert res.live_paths[-1] == live
    ok = ~res.diverged
    sq = np.einsum("kim,kim->k", res.y[:, -1], res.y[:, -1])[ok]
    np.testing.assert_allclose(res.mean_square[-1], sq.mean(), rtol=1e-12)
    assert np.isnan(res.diverged_time[ok]).all() and np.isfinite(res.diverged_time[res.diverged]).all()


def test_merge_rejects_other_grids(uav_ugv):
    a = petic_env.simulate(uav_ugv, "petic", paths=2, seed=0, horizon=0.06)
    b = petic_env.simulate(uav_ugv, "petic", paths=2, seed=0, horizon=0.09)
    with pytest.raises(ConfigError, match="time grid"):
        merge_results([a, b])
    with pytest.raises(ConfigError):
        merge_results([])


@pytest.mark.parametrize("kwargs, field", [({"seed": None}, "seed"), ({"seed": -1}, "seed"),
                                           ({"chunks": 0}, "chunks"), ({"chunks": 50}, "chunks"),
                                           ({"backend": "mpi"}, "backend"), ({"model": "nope"}, "model"),
                                           ({"trigger": "sometimes"}, "trigger")])
def test_bad_arguments_fail_before_running(uav_ugv, kwargs, field):
    args = {"paths": 10, "seed": 0, "chunks": 2, "backend": "local", "horizon": 0.06, **kwargs}
    with pytest.raises(ConfigError, match=field):
        simulate_distributed(uav_ugv, "petic", **args)


# ---------------------------------------------------------------------- map_tasks (local)
def _square(x: int) -> int:
    return x * x


def _fails_on_three(x: int) -> int:
    if x == 3:
        raise ValueError("three")
    return x * x


def test_map_tasks_local_order_and_cache(tmp_path):
    seen = []
    out = map_tasks(_square, [3, 1, 2], backend="local", cache_dir=tmp_path,
                    on_result=lambda i, v, c: seen.append((i, v, c)))
    assert out == [9, 1, 4]
    assert seen == [(0, 9, False), (1, 1, False), (2, 4, False)]
    assert len(list(tmp_path.glob("*.pkl"))) == 3
    seen.clear()
    assert map_tasks(_square, [3, 1, 2], backend="local", cache_dir=tmp_path,
                     on_result=lambda i, v, c: seen.append(c)) == [9, 1, 4]
    assert seen == [True, True, True]  # nothing recomputed


def test_map_tasks_local_failure_is_reported_and_rest_cached(tmp_path):
    with pytest.raises(DistributedTaskError, match="1 of 4 tasks failed") as info:
        map_tasks(_fails_on_three, [1, 2, 3, 4], backend="local", cache_dir=tmp_path,
                  key=lambda x: f"item{x}")
    assert info.value.results == [1, 4, None, 16]
    assert [f.index for f in info.value.failures] == [2]
    assert "ValueError: three" in info.value.failures[0].error
    assert sorted(p.name for p in tmp_path.glob("*.pkl")) == ["item1.pkl", "item2.pkl", "item4.pkl"]
    computed = []

    def fixed(x: int) -> int:
        computed.append(x)
        return x * x

    assert map_tasks(fixed, [1, 2, 3, 4], backend="local", cache_dir=tmp_path,
                     key=lambda x: f"item{x}") == [1, 4, 9, 16]
    assert computed == [3]  # the resumed run computed only the failed item


def test_map_tasks_rejects_bad_keys(tmp_path):
    with pytest.raises(ConfigError, match="key"):
        map_tasks(_square, [1, 2], backend="local", key=lambda x: "same")
    with pytest.raises(ConfigError, match="key"):
        map_tasks(_square, [1], backend="local", key=lambda x: "../up")
    with pytest.raises(ConfigError, match="backend"):
        map_tasks(_square, [1], backend="threads")


def test_simulate_cache_resumes_without_recomputing(uav_ugv, tmp_path, monkeypatch):
    kw = {"paths": 8, "seed": 2, "chunks": 4, "backend": "local", "keep_paths": 3, **SHORT}
    first = simulate_distributed(uav_ugv, "petic", cache_dir=tmp_path, **kw)
    files = list(tmp_path.glob("simulate-*/chunk-*.pkl"))
    assert len(files) == 4
    files[0].unlink()  # as if the run had been killed before the last chunk

    calls = []
    real = dist._simulate_chunk

    def counting(task):
        calls.append(task.index)
        return real(task)

    monkeypatch.setattr(dist, "_simulate_chunk", counting)
    again = simulate_distributed(uav_ugv, "petic", cache_dir=tmp_path, **kw)
    assert len(calls) == 1
    assert_identical(first, again)
    # another seed is another run: nothing reused
    simulate_distributed(uav_ugv, "petic", cache_dir=tmp_path, **{**kw, "seed": 3})
    assert len(calls) == 5


def test_cli_chunks_equals_library(uav_ugv, tmp_path, capsys):
    out = tmp_path / "run.json"
    rc = petic_main(["simulate", "--controller", "petic", "--paths", "9", "--horizon", "0.12", "--seed", "4",
                     "--chunks", "3", "--no-progress", "--json", str(out)])
    assert rc == 0
    data = json.loads(out.read_text())
    ref = simulate_distributed(uav_ugv, "petic", paths=9, seed=4, chunks=3, backend="local", keep_paths=4, **SHORT)
    assert data["mean_square"] == ref.to_json_dict()["mean_square"]
    assert data["updates"] == ref.updates.tolist()
    assert data["chunks"] == 3
    # --chunks 1 is the plain run
    rc = petic_main(["simulate", "--paths", "9", "--horizon", "0.12", "--seed", "4", "--chunks", "1",
                     "--no-progress", "--json", str(tmp_path / "one.json")])
    rc2 = petic_main(["simulate", "--paths", "9", "--horizon", "0.12", "--seed", "4",
                      "--no-progress", "--json", str(tmp_path / "plain.json")])
    assert rc == rc2 == 0
    one, plain = (json.loads((tmp_path / f).read_text()) for f in ("one.json", "plain.json"))
    assert one["mean_square"] == plain["mean_square"] and one["updates"] == plain["updates"]
    capsys.readouterr()
    assert petic_main(["simulate", "--paths", "3", "--chunks", "5", "--no-progress"]) == 2
    assert "chunks" in capsys.readouterr().err


# ---------------------------------------------------------------------- on Ray
@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    dist.init_ray(None, num_cpus=2)
    # the helper functions of this module travel to the workers by value
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield ray


def _kill_worker_once(item: tuple[str, int]) -> int:
    marker, x = item
    if x == 2 and not os.path.exists(marker):
        Path(marker).write_text("killed")
        os._exit(1)  # the worker process dies: Ray retries the task (max_retries)
    return x * 10


def _always_fails(item: tuple[str, int]) -> int:
    folder, x = item
    Path(folder, f"call-{x}-{os.getpid()}-{np.random.default_rng().integers(1 << 30)}").write_text("")
    if x == 1:
        raise RuntimeError("boom")
    return x


@pytest.mark.ray
def test_ray_equals_local_bit_for_bit(ray_local, uav_ugv, tmp_path):
    kw = {"paths": 10, "seed": 11, "chunks": 4, "keep_paths": 5, **SHORT}
    local = simulate_distributed(uav_ugv, "petic-delay", backend="local", **kw)
    on_ray = simulate_distributed(uav_ugv, "petic-delay", backend="ray", cache_dir=tmp_path, **kw)
    assert_identical(local, on_ray)
    cached = simulate_distributed(uav_ugv, "petic-delay", backend="ray", cache_dir=tmp_path, **kw)
    assert_identical(local, cached)


@pytest.mark.ray
def test_ray_cli_equals_chunks_cli(ray_local, tmp_path):
    common = ["simulate", "--paths", "12", "--horizon", "0.12", "--seed", "3", "--chunks", "4", "--no-progress"]
    assert petic_main([*common, "--json", str(tmp_path / "local.json")]) == 0
    assert petic_main([*common, "--ray", "--cache", str(tmp_path / "cache"), "--json", str(tmp_path / "ray.json")]) == 0
    assert (tmp_path / "local.json").read_bytes() == (tmp_path / "ray.json").read_bytes()
    assert len(list((tmp_path / "cache").glob("simulate-*/chunk-*.pkl"))) == 4


@pytest.mark.ray
def test_ray_killed_task_is_retried(ray_local, tmp_path):
    marker = str(tmp_path / "killed-once")
    out = map_tasks(_kill_worker_once, [(marker, x) for x in range(4)], backend="ray", max_retries=2)
    assert out == [0, 10, 20, 30]
    assert os.path.exists(marker)  # the worker really died once


@pytest.mark.ray
def test_ray_killed_task_without_retries_is_reported(ray_local, tmp_path):
    marker = str(tmp_path / "killed")
    with pytest.raises(DistributedTaskError) as info:
        map_tasks(_kill_worker_once, [(marker, x) for x in range(3)], backend="ray", max_retries=0)
    assert [f.index for f in info.value.failures] == [2]
    assert info.value.results[:2] == [0, 10]


@pytest.mark.ray
def test_ray_failed_task_reported_rest_cached(ray_local, tmp_path):
    calls = tmp_path / "calls"
    calls.mkdir()
    items = [(str(calls), x) for x in range(4)]
    with pytest.raises(DistributedTaskError, match="boom"):
        map_tasks(_always_fails, items, backend="ray", cache_dir=tmp_path / "cache", key=lambda it: f"x{it[1]}")
    assert sorted(p.name for p in (tmp_path / "cache").glob("*.pkl")) == ["x0.pkl", "x2.pkl", "x3.pkl"]
    n_before = len(list(calls.iterdir()))
    with warnings.catch_warnings():
        with pytest.raises(DistributedTaskError):
            map_tasks(_always_fails, items, backend="ray", cache_dir=tmp_path / "cache", key=lambda it: f"x{it[1]}")
    assert len(list(calls.iterdir())) == n_before + 1  # only the failed item ran again
