"""Wiener increments of the batched engines: :func:`simulate`'s stream, drawn fast, in blocks of steps.

Every engine of :func:`petic_env.simulate.simulate` draws the increments of a block of paths from one
``numpy.random.Generator`` in the same order: per step, ``(B, n_noise)`` standard normals (times
:math:`\\sqrt{dt}`). The compiled engine draws them in blocks of steps with numba's ``Generator``
support, which runs NumPy's algorithm on the same bit-generator state: the same numbers, 2-3x faster
(``tests/test_engines.py``; ``docs/benchmarks.md``), and prefetches the next block in a thread.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np

from petic_env.engines.rows import HAVE_NUMBA, njit

__all__ = ["BLOCK_BYTES", "block_steps", "noise_blocks", "prefetch", "standard_normal"]

BLOCK_BYTES = 4 << 20  # increments per engine call: about 4 MB, whatever the number of paths


def block_steps(B: int, n_noise: int, n_steps: int) -> int:
    """Steps per block of increments so that a ``(K, n_noise, B)`` float64 block holds about :data:`BLOCK_BYTES`."""
    return max(1, min(n_steps, BLOCK_BYTES // max(1, 8 * B * n_noise)))


@njit(cache=True, nogil=True)
def _fill_normal(rng, out):  # noqa: ANN001, ANN202
    """``rng.standard_normal(out=out)`` for a 1-D ``out`` (numba's Generator: NumPy's numbers)."""
    for k in range(out.shape[0]):
        out[k] = rng.standard_normal()


def standard_normal(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """``rng.standard_normal(shape)`` (float64), drawn by the compiled loop when numba is there."""
    if not HAVE_NUMBA:
        return rng.standard_normal(shape)
    z = np.empty(shape)
    _fill_normal(rng, z.reshape(-1))
    return z


def noise_blocks(rng: np.random.Generator, B: int, n_noise: int, n_steps: int, block: int) -> Iterator[np.ndarray]:
    """Yield ``(K, n_noise, B)`` standard normal blocks in :func:`simulate`'s order (``(B, n_noise)`` per step)."""
    done = 0
    while done < n_steps:
        K = min(block, n_steps - done)
        z = standard_normal(rng, (K, B, n_noise))
        yield np.ascontiguousarray(z.transpose(0, 2, 1))
        done += K


def prefetch(blocks: Iterable[np.ndarray], enabled: bool) -> Iterator[np.ndarray]:
    """Draw the next block in a background thread while the caller works on this one (the draw releases
    the GIL)."""
    if not enabled:
        yield from blocks
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as pool:
        it = iter(blocks)
        fut = pool.submit(next, it, None)
        while True:
            cur = fut.result()
            if cur is None:
                return
            fut = pool.submit(next, it, None)
            yield cur
