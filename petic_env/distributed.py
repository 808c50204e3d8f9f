"""Scale-out: Monte Carlo batches and other independent tasks fanned out as Ray tasks.

Two pieces:

* :func:`map_tasks` -- a generic, order-preserving ``map`` of a picklable
  function over items, run in this process (``backend="local"``) or as Ray
  tasks on a local Ray or a cluster (``backend="ray"``), with a result cache
  on disk so that a rerun after a crash or ``Ctrl-C`` never recomputes what
  finished, and with retries of killed tasks;
* :func:`simulate_distributed` -- :func:`petic_env.simulate.simulate` with the
  ``paths`` split into ``chunks``, each chunk seeded with its own child of
  ``numpy.random.SeedSequence(seed)``, and the chunk results merged exactly
  into one :class:`~petic_env.simulate.SimulationResult`.

Reproducibility contract
------------------------
The numbers of a chunked run depend on ``(scenario, controller, trigger,
paths, horizon, seed, chunks, model, scheme, record_every, keep_paths,
divergence_bound)`` only -- never on the backend, the number of workers, the
order in which chunks finish or whether some came from the cache. So::

    petic simulate --paths 10000 --seed 0 --chunks 16           # one process
    petic simulate --paths 10000 --seed 0 --chunks 16 --ray     # local Ray, 2 CPUs
    petic simulate --paths 10000 --seed 0 --chunks 16 --ray HOST:6379

give the same JSON bit for bit (on workers with the same numpy build and CPU
architecture; tested). Chunking:

* chunk sizes are those of ``numpy.array_split``: the first ``paths % chunks``
  chunks hold one path more;
* with ``chunks > 1``, chunk ``i`` draws its noise from
  ``numpy.random.default_rng(numpy.random.SeedSequence(seed).spawn(chunks)[i])``;
* ``chunks == 1`` is the plain single-process run,
  ``numpy.random.default_rng(seed)``: the same numbers as
  ``simulate(..., seed=seed)`` and as ``petic simulate`` without ``--chunks``.

A run with ``chunks = K`` is a different (equally valid) Monte Carlo sample
from one with ``chunks = K'``: the sample paths differ, the estimates agree
within their standard errors.

Merging is exact: per-path arrays (``updates``, ``agent_updates``,
``diverged``, ``diverged_time``) are concatenated in chunk order;
the kept trajectories and impulse flags (``fired``) are those of the first ``keep_paths`` paths of the
whole batch;
the mean square at each time is the mean over every live path of the batch
and its standard error is recomputed from the pooled sums of squared
deviations (Chan's parallel formula), i.e. the same estimator as a single
batch holding all the paths.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import pickle
import sys
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from petic_env.errors import ConfigError, SimulationDiverged
from petic_env.scenario import ControllerConfig, Scenario
from petic_env.simulate import TRIGGERS, ClosedLoop, SimulationResult, _resolve, simulate

__all__ = ["BACKENDS", "DistributedTaskError", "TaskFailure", "chunk_sizes", "default_cache_dir", "init_ray",
           "map_tasks", "merge_results", "simulate_distributed"]

BACKENDS = ("local", "ray")
CACHE_FORMAT = 2  # bump when the cached chunk format changes (2: engines; fired of the kept paths)


@dataclass(frozen=True)
class TaskFailure:
    """One item whose task failed for good (after its retries)."""

    index: int
    key: str
    error: str


class DistributedTaskError(RuntimeError):
    """Some tasks of :func:`map_tasks` failed for good; the others finished (and are cached).

    Attributes
    ----------
    failures
        One :class:`TaskFailure` per failed item.
    results
        The results list, ``None`` at the failed items.
    """

    def __init__(self, failures: list[TaskFailure], results: list[Any]) -> None:
        self.failures = failures
        self.results = results
        first = failures[0]
        super().__init__(f"{len(failures)} of {len(results)} tasks failed; first: item {first.index} "
                         f"(key {first.key}): {first.error}. Finished results are kept in the cache "
                         "folder (if any): rerun to retry only the failed ones")


# ---------------------------------------------------------------------- helpers
def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/petic-env`` (default ``~/.cache/petic-env``)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "petic-env"


def chunk_sizes(paths: int, chunks: int) -> list[int]:
    """Sizes of the chunks of ``paths`` (``numpy.array_split`` rule: the first ``paths % chunks`` get one more).

    Raises
    ------
    ConfigError
        If ``chunks`` is not an integer in ``[1, paths]``.
    """
    if not isinstance(paths, int | np.integer) or paths < 1:
        raise ConfigError("paths", f"expected a positive integer number of paths, got {paths!r}")
    if not isinstance(chunks, int | np.integer) or not 1 <= chunks <= paths:
        raise ConfigError("chunks", f"expected an integer between 1 and paths = {paths}, got {chunks!r}")
    q, r = divmod(int(paths), int(chunks))
    return [q + 1 if i < r else q for i in range(int(chunks))]


def _default_key(fn: Callable[..., Any], item: Any) -> str:
    name = f"{getattr(fn, '__module__', '')}.{getattr(fn, '__qualname__', repr(fn))}"
    try:
        blob = pickle.dumps((name, item), protocol=4)
    except Exception as exc:  # noqa: BLE001 - any pickling failure
        raise ConfigError("items", f"an item cannot be pickled to build its cache key ({exc}); "
                          "pass key=... to map_tasks") from None
    return hashlib.sha256(blob).hexdigest()[:32]


def _check_key(key: str) -> str:
    if not isinstance(key, str) or not key or any(c in key for c in "/\\\0") or key in (".", ".."):
        raise ConfigError("key", f"a cache key must be a non-empty file name, got {key!r}")
    return key


def _write_atomic(path: Path, value: Any) -> None:
    """Pickle ``value`` to ``path`` through a renamed temporary (:func:`petic_env.safeio.atomic_path`): a
    reader sees the whole file or none, and a full disk is one line naming ``--cache``
    (:class:`~petic_env.safeio.OutputError`) with no temporary left."""
    from petic_env.safeio import atomic_path

    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        pickle.dump(value, fh, protocol=pickle.HIGHEST_PROTOCOL)


def _read_cached(path: Path) -> tuple[bool, Any]:
    try:
        with open(path, "rb") as fh:
            return True, pickle.load(fh)
    except FileNotFoundError:
        return False, None
    except Exception:  # noqa: BLE001 - a truncated or foreign file: recompute it
        return False, None


def init_ray(ray_address: str | None = None, num_cpus: int | None = 2) -> Any:
    """Connect to Ray (once per process) and return the ``ray`` module.

    Parameters
    ----------
    ray_address
        ``None`` or ``"local"``: start a local Ray with ``num_cpus`` CPUs.
        Anything else (``"auto"``, ``"HOST:6379"``, ``"ray://HOST:10001"``) is
        passed to ``ray.init(address=...)`` to join a running cluster.
    num_cpus
        CPUs of the local Ray (ignored when joining a cluster).

    Raises
    ------
    ConfigError
        If Ray is not installed (``pip install 'petic-env[ray]'``) or the cluster cannot be reached.
    """
    try:
        import ray
    except ImportError:
        raise ConfigError("ray", "Ray is not installed: pip install 'petic-env[ray]' torch==2.13.0") from None
    if ray.is_initialized():
        return ray
    kwargs: dict[str, Any] = {"include_dashboard": False, "logging_level": logging.WARNING}
    try:
        if ray_address in (None, "", "local"):
            ray.init(num_cpus=num_cpus, **kwargs)
        else:
            ray.init(address=ray_address, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise ConfigError("ray_address", f"cannot start or join Ray at {ray_address!r}: {exc}") from None
    return ray


def _call(fn: Callable[[Any], Any], item: Any) -> Any:
    return fn(item)


# ---------------------------------------------------------------------- map_tasks
def map_tasks(fn: Callable[[Any], Any], items: Iterable[Any], ray_address: str | None = None,
              cache_dir: str | Path | None = None, *, backend: str = "ray", key: Callable[[Any], str] | None = None,
              max_retries: int = 3, retry_exceptions: bool = False, num_cpus: int | None = 2,
              num_cpus_per_task: float = 1.0, on_result: Callable[[int, Any, bool], None] | None = None) -> list[Any]:
    """``[fn(item) for item in items]``, fanned out as Ray tasks, cached on disk, in item order.

    The building block of ``petic simulate --ray`` (and of any other batch of
    independent, deterministic jobs: ``petic compare`` policies x seeds,
    ``petic reproduce`` figures). Each item is one task; results come back
    in the order of ``items`` whatever the order in which they finish.

    Parameters
    ----------
    fn
        A picklable function of one item (module-level; Ray ships it to the
        workers with cloudpickle, so a worker must be able to import the
        modules it uses -- install ``petic-env[ray]`` on every node).
        It should be deterministic in its item: that is what makes a resumed
        or distributed run equal to a fresh local one. Seed inside ``fn``
        from the item (e.g. a child ``SeedSequence`` carried by the item),
        never from global state.
    items
        The inputs, picklable.
    ray_address
        ``None``/``"local"``: a local Ray with ``num_cpus`` CPUs (started once
        per process and left running for later calls; Ray stops it at exit).
        ``"auto"``, ``"HOST:PORT"`` or ``"ray://HOST:PORT"``: a running cluster
        (``ray start --head`` on the head node). If this process already
        called ``ray.init``, that connection is used. Ignored for ``backend="local"``.
    cache_dir
        Folder of the result cache, or ``None`` for none. Each finished
        result is pickled to ``cache_dir/<key>.pkl`` as soon as it arrives
        (written atomically: a crash leaves whole files only); items whose
        file exists are not run again. Deleting the folder forces a rerun.
        Only the driver reads and writes it (the workers need no shared disk).
    backend
        ``"ray"`` (tasks on Ray) or ``"local"`` (this process, one item after
        the other: the reference the Ray runs must match, and the way to run
        without Ray installed).
    key
        ``item -> str``: the cache file name (without ``.pkl``) of an item. By
        default the SHA-256 of the pickled ``(fn's qualified name, item)``: the
        same item of the same function hits the same file, a changed item
        misses. Pass your own when items don't pickle deterministically, or to
        add a code version.
    max_retries
        Ray ``max_retries``: how many times a task whose worker process died
        (killed, out of memory, node lost) is run again.
    retry_exceptions
        Also retry tasks that raised a Python exception (Ray ``retry_exceptions``).
        Off by default: a deterministic ``fn`` would raise again.
    num_cpus
        CPUs of a local Ray (``ray.init(num_cpus=...)``).
    num_cpus_per_task
        Ray resources of one task (``fn`` is expected to use one core; Ray
        sets ``OMP_NUM_THREADS`` accordingly).
    on_result
        Called in the driver as ``on_result(index, result, from_cache)`` when
        each result is there (progress reports, incremental output).

    Returns
    -------
    list
        ``fn(item)`` for each item, in item order.

    Raises
    ------
    DistributedTaskError
        After every task has finished or failed, if some failed for good (a
        Python exception, or a worker killed more than ``max_retries`` times);
        it lists them, and holds the other results. The finished results are
        in the cache, so a rerun computes only the failed items.
    ConfigError
        On a bad ``backend``, ``max_retries`` or cache key, or when Ray is
        missing or unreachable.

    Examples
    --------
    >>> from petic_env.distributed import map_tasks
    >>> map_tasks(abs, [-1, 2, -3], backend="local")
    [1, 2, 3]
    """
    if backend not in BACKENDS:
        raise ConfigError("backend", f"expected one of {BACKENDS}, got {backend!r}")
    if not isinstance(max_retries, int) or max_retries < 0:
        raise ConfigError("max_retries", f"expected an integer >= 0, got {max_retries!r}")
    items = list(items)
    keys = [_check_key(key(it) if key is not None else _default_key(fn, it)) for it in items]
    if len(set(keys)) != len(keys):
        raise ConfigError("key", "two items have the same cache key; pass a key function that tells them apart")
    results: list[Any] = [None] * len(items)
    done = [False] * len(items)
    cache = Path(cache_dir) if cache_dir is not None else None
    if cache is not None:
        from petic_env.safeio import output_field, prepare_output_dir

        # created (and probed) through safeio: a run that then fails removes the folders it made and left empty
        prepare_output_dir(cache, output_field(cache, "cache_dir"))
        for i, k in enumerate(keys):
            ok, value = _read_cached(cache / f"{k}.pkl")
            if ok:
                results[i], done[i] = value, True
                if on_result is not None:
                    on_result(i, value, True)

    def finish(i: int, value: Any) -> None:
        results[i], done[i] = value, True
        if cache is not None:
            _write_atomic(cache / f"{keys[i]}.pkl", value)
        if on_result is not None:
            on_result(i, value, False)

    todo = [i for i in range(len(items)) if not done[i]]
    failures: list[TaskFailure] = []
    if backend == "local":
        for i in todo:
            try:
                value = fn(items[i])
            except Exception as exc:  # noqa: BLE001 - reported below, like the Ray backend
                failures.append(TaskFailure(i, keys[i], f"{type(exc).__name__}: {exc}"))
                continue
            finish(i, value)
    elif todo:
        ray = init_ray(ray_address, num_cpus)
        remote = ray.remote(max_retries=max_retries, retry_exceptions=retry_exceptions,
                            num_cpus=num_cpus_per_task)(_call)
        fn_ref = ray.put(fn)
        pending = {remote.remote(fn_ref, items[i]): i for i in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                i = pending.pop(ref)
                try:
                    value = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - RayTaskError, WorkerCrashedError, ...
                    failures.append(TaskFailure(i, keys[i], f"{type(exc).__name__}: {exc}"))
                    continue
                finish(i, value)
    if failures:
        raise DistributedTaskError(sorted(failures, key=lambda f: f.index), results)
    return results


# ---------------------------------------------------------------------- simulate
@dataclass(frozen=True)
class _ChunkTask:
    """What one worker needs to simulate one chunk (picklable)."""

    scenario: Scenario
    controller: ControllerConfig
    trigger: str
    paths: int
    horizon: float | None
    seed: int | np.random.SeedSequence
    model: str
    scheme: str
    record_every: int
    keep_paths: int
    divergence_bound: float
    index: int
    chunks: int
    engine: str = "fast"


def _simulate_chunk(task: _ChunkTask) -> SimulationResult:
    """Run one chunk (in a worker or locally); diverged-path warnings are merged by the driver."""
    rng = np.random.default_rng(task.seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SimulationDiverged)
        return simulate(task.scenario, task.controller, trigger=task.trigger, paths=task.paths,
                        horizon=task.horizon, rng=rng, model=task.model, scheme=task.scheme,
                        record_every=task.record_every, keep_paths=task.keep_paths,
                        divergence_bound=task.divergence_bound, engine=task.engine)


def _pooled_moments(parts: Sequence[SimulationResult]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, SE and count over all live paths from per-chunk means, SEs and counts (Chan et al.)."""
    T = parts[0].times.shape[0]
    n_tot = np.zeros(T)
    mean = np.zeros(T)
    m2 = np.zeros(T)
    for r in parts:
        n = r.live_paths.astype(float)
        has = n > 0
        mu = np.where(has, r.mean_square, 0.0)
        # sum of squared deviations of the chunk: se^2 n (n - 1); 0 for n <= 1
        se = np.where(n > 1, r.mean_square_se, 0.0)
        m2_b = se * se * n * np.maximum(n - 1.0, 0.0)
        n_new = n_tot + n
        with np.errstate(invalid="ignore", divide="ignore"):
            delta = mu - mean
            frac = np.where(n_new > 0, n / np.where(n_new > 0, n_new, 1.0), 0.0)
            mean = np.where(has, mean + delta * frac, mean)
            m2 = np.where(has, m2 + m2_b + delta * delta * n_tot * frac, m2)
        n_tot = n_new
    with np.errstate(invalid="ignore", divide="ignore"):
        ms = np.where(n_tot > 0, mean, np.nan)
        se = np.where(n_tot > 1, np.sqrt(m2 / np.maximum(n_tot - 1.0, 1.0)) / np.sqrt(np.maximum(n_tot, 1.0)),
                      np.nan)
    return ms, se, n_tot.astype(np.int64)


def merge_results(parts: Sequence[SimulationResult], keep_paths: int | None = None) -> SimulationResult:
    """Merge chunk results (in chunk order) into the result of the whole batch.

    Per-path arrays are concatenated, the kept trajectories are the first
    ``keep_paths`` paths (default: all kept ones), and the mean square and its
    standard error are pooled over every live path (module docstring). A
    single part is returned unchanged (apart from ``keep_paths``).

    Raises
    ------
    ConfigError
        If ``parts`` is empty or the parts were recorded on different time grids.
    """
    if not parts:
        raise ConfigError("parts", "nothing to merge")
    first = parts[0]
    for k, r in enumerate(parts[1:], start=1):
        if r.times.shape != first.times.shape or not np.array_equal(r.times, first.times) \
                or not np.array_equal(r.sample_times, first.sample_times):
            raise ConfigError(f"parts[{k}]", "recorded on another time grid than parts[0]; "
                              "merge only chunks of the same run")
    K = sum(r.y.shape[0] for r in parts) if keep_paths is None else int(keep_paths)
    if len(parts) == 1:
        ms, se, live = first.mean_square, first.mean_square_se, first.live_paths
    else:
        ms, se, live = _pooled_moments(parts)

    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(r, name) for r in parts], axis=0)

    def kept(name: str) -> np.ndarray:
        return np.concatenate([getattr(r, name) for r in parts], axis=0)[:K]

    W = None if first.W is None else kept("W")
    meta = dict(first.meta)
    meta["paths"] = int(sum(r.updates.shape[0] for r in parts))
    return SimulationResult(
        times=first.times.copy(), mean_square=np.asarray(ms, float), mean_square_se=np.asarray(se, float),
        live_paths=np.asarray(live), y=kept("y"), x=kept("x"), z=kept("z"), W=W,
        sample_times=first.sample_times.copy(), fired=kept("fired"), updates=cat("updates"),
        agent_updates=cat("agent_updates"), diverged=cat("diverged"), diverged_time=cat("diverged_time"),
        follower_slices=list(first.follower_slices), leader_dim=first.leader_dim,
        agent_names=list(first.agent_names), agent_kinds=list(first.agent_kinds), meta=meta)


def _run_key(task: _ChunkTask, seed: int) -> str:
    spec = {"format": CACHE_FORMAT, "version": _version(), "scenario": task.scenario.to_dict(),
            "controller": task.controller.to_dict(), "trigger": task.trigger, "horizon": task.horizon,
            "seed": seed, "model": task.model, "scheme": task.scheme, "record_every": task.record_every,
            "divergence_bound": task.divergence_bound, "chunks": task.chunks, "engine": task.engine}
    blob = json.dumps(spec, sort_keys=True, default=lambda o: np.asarray(o).tolist())
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


def _version() -> str:
    try:
        from petic_env import __version__
    except ImportError:  # pragma: no cover - during the package's own import
        return "unknown"
    return __version__


def simulate_distributed(scenario: Scenario, controller: ControllerConfig | str | None = None, *,
                         trigger: str = "petm", paths: int = 1, horizon: float | None = None, seed: int = 0,
                         chunks: int = 1, ray_address: str | None = None, backend: str = "ray",
                         cache_dir: str | Path | None = None, model: str = "analysis", scheme: str = "euler",
                         record_every: int = 1, keep_paths: int = 8, divergence_bound: float = 1e12,
                         max_retries: int = 3, num_cpus: int | None = 2,
                         progress: Callable[[int, int, bool], None] | None = None,
                         engine: str = "fast") -> SimulationResult:
    """:func:`~petic_env.simulate.simulate` with the paths split into seeded chunks, run locally or on Ray.

    The result depends on ``seed`` and ``chunks`` but not on ``backend``, the
    cluster or the cache: ``backend="ray"`` equals ``backend="local"`` bit for
    bit, and ``chunks=1`` equals ``simulate(..., seed=seed)`` (module docstring).

    Parameters
    ----------
    scenario, controller, trigger, paths, horizon, model, scheme, record_every, keep_paths, divergence_bound
        As in :func:`~petic_env.simulate.simulate`.
    seed
        Non-negative integer root seed: chunk ``i`` of ``K > 1`` uses
        ``SeedSequence(seed).spawn(K)[i]``; a single chunk uses ``seed`` itself.
    chunks
        Number of chunks ``K`` (``1 <= K <= paths``), i.e. of tasks. Choose it
        for the largest cluster you will use (a few per core); it, not the
        cluster, fixes the numbers.
    ray_address
        See :func:`map_tasks` (``None``: a local Ray with ``num_cpus`` CPUs).
    backend
        ``"ray"`` or ``"local"`` (this process, chunk after chunk).
    cache_dir
        Folder of finished chunks (``None``: no cache). Chunks go to
        ``cache_dir/simulate-<hash of the run>/chunk-<i>-of-<K>.pkl`` as they
        arrive; a rerun of the same run loads them instead of recomputing.
    max_retries
        Ray retries of a chunk whose worker died.
    num_cpus
        CPUs of a local Ray.
    progress
        ``progress(done, total, from_cache)`` after each chunk.
    engine
        The engine of every chunk (:func:`~petic_env.simulate.simulate`); part of the cache key.

    Returns
    -------
    SimulationResult
        As :func:`~petic_env.simulate.simulate`; ``meta`` also holds ``chunks``
        and ``seeding``. A :class:`~petic_env.errors.SimulationDiverged`
        warning is issued when paths diverged.

    Raises
    ------
    ConfigError
        On bad arguments (checked before anything runs), or Ray missing.
    DistributedTaskError
        When chunks failed for good (the finished ones are in the cache).
    """
    if trigger not in TRIGGERS:
        raise ConfigError("trigger", f"expected one of {TRIGGERS}, got {trigger!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ConfigError("seed", f"a chunked run needs a non-negative integer seed, got {seed!r}")
    if not isinstance(keep_paths, int | np.integer) or keep_paths < 0:
        raise ConfigError("keep_paths", f"expected an integer >= 0, got {keep_paths!r}")
    if backend not in BACKENDS:
        raise ConfigError("backend", f"expected one of {BACKENDS}, got {backend!r}")
    sizes = chunk_sizes(paths, chunks)
    from petic_env.simulate import check_engine

    check_engine(engine)
    c = _resolve(scenario, controller)
    scenario.validate_controller(c)
    if horizon is not None and not (math.isfinite(float(horizon)) and float(horizon) > 0):
        raise ConfigError("horizon", f"expected a positive horizon, got {horizon}")
    seeds: list[int | np.random.SeedSequence] = (
        [int(seed)] if chunks == 1 else list(np.random.SeedSequence(int(seed)).spawn(int(chunks))))
    K = min(int(keep_paths), int(paths))
    tasks, offset = [], 0
    for i, size in enumerate(sizes):
        keep_i = max(1, min(size, K - offset))  # the first K paths are kept (simulate keeps >= 1 per chunk)
        tasks.append(_ChunkTask(scenario, c, trigger, size, None if horizon is None else float(horizon),
                                seeds[i], model, scheme, int(record_every), keep_i, float(divergence_bound),
                                i, int(chunks), engine))
        offset += size
    # validate model, scheme and divergence_bound here, before anything is fanned out
    ClosedLoop(scenario, c, 1, model=model, scheme=scheme, divergence_bound=divergence_bound)
    if not isinstance(record_every, int) or record_every < 1:
        raise ConfigError("record_every", f"expected a positive integer, got {record_every!r}")
    run_key = _run_key(tasks[0], int(seed))
    cache = None if cache_dir is None else Path(cache_dir) / f"simulate-{run_key}"
    count = [0]

    def on_result(i: int, _value: Any, from_cache: bool) -> None:
        count[0] += 1
        if progress is not None:
            progress(count[0], len(tasks), from_cache)

    parts = map_tasks(_simulate_chunk, tasks, ray_address, cache, backend=backend,
                      key=lambda t: f"chunk-{t.index:05d}-of-{t.chunks:05d}-p{t.paths}-k{t.keep_paths}",
                      max_retries=max_retries, num_cpus=num_cpus, on_result=on_result)
    result = merge_results(parts, keep_paths=K)
    result.meta.update({"seed": int(seed), "paths": int(paths), "chunks": int(chunks),
                        "seeding": "default_rng(seed)" if chunks == 1 else "SeedSequence(seed).spawn(chunks)[i]"})
    if result.diverged.any():
        warnings.warn(f"{int(result.diverged.sum())} of {paths} sample paths diverged (|state| > "
                      f"{divergence_bound:g} or non-finite) and were stopped; mean squares are over "
                      "the remaining paths", SimulationDiverged, stacklevel=2)
    return result


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use petic simulate --chunks K [--ray [ADDRESS]]")
