"""petic_env.blocks against scipy, its oracle: the same arrays for block_diag, the same labels for the components."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse
import scipy.sparse.csgraph
from hypothesis import given, settings
from hypothesis import strategies as st

from petic_env.blocks import block_diag, connected_components


@given(st.lists(st.tuples(st.integers(0, 4), st.integers(0, 4)), min_size=1, max_size=5), st.integers(0, 2**32 - 1))
@settings(max_examples=60, deadline=None)
def test_block_diag_is_scipys(shapes: list[tuple[int, int]], seed: int) -> None:
    rng = np.random.default_rng(seed)
    blocks = [rng.standard_normal(s) for s in shapes]
    ours, theirs = block_diag(*blocks), scipy.linalg.block_diag(*blocks)
    assert ours.shape == theirs.shape and ours.dtype == theirs.dtype
    np.testing.assert_array_equal(ours, theirs)


def test_block_diag_keeps_integer_dtype_and_refuses_non_2d() -> None:
    out = block_diag(np.eye(2, dtype=np.int64), np.ones((1, 3), dtype=np.int64))
    np.testing.assert_array_equal(out, scipy.linalg.block_diag(np.eye(2, dtype=np.int64), np.ones((1, 3), dtype=np.int64)))
    with pytest.raises(ValueError, match="block 1 must be 2-D"):
        block_diag(np.eye(2), np.ones(3))


@given(st.integers(1, 40), st.floats(0.0, 0.3), st.integers(0, 2**32 - 1), st.booleans())
@settings(max_examples=80, deadline=None)
def test_components_are_scipys(n: int, density: float, seed: int, symmetric: bool) -> None:
    rng = np.random.default_rng(seed)
    A = rng.random((n, n)) < density
    if symmetric:
        A = A | A.T
    k, labels = connected_components(A)
    k_ref, labels_ref = scipy.sparse.csgraph.connected_components(scipy.sparse.csr_matrix(A), directed=False)
    assert k == k_ref
    np.testing.assert_array_equal(labels, labels_ref)


def test_components_of_a_long_path_and_isolated_nodes() -> None:
    n = 300  # a path through the nodes in a shuffled order: many rounds of a naive propagation
    order = np.random.default_rng(0).permutation(n)
    A = np.zeros((n + 2, n + 2), dtype=bool)
    A[order[:-1], order[1:]] = True
    k, labels = connected_components(A)
    assert k == 3
    np.testing.assert_array_equal(labels, np.r_[np.zeros(n, int), 1, 2])
    with pytest.raises(ValueError, match="square"):
        connected_components(np.ones((2, 3)))
