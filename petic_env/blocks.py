"""Block structure of the stacked matrices: block-diagonal stacking and the blocks of a sparsity pattern.

The stacked system of the paper is block diagonal agent by agent (:math:`\\Phi = \\mathrm{diag}\\{\\Phi_i\\}`,
eq. (04); :math:`C = \\mathrm{diag}\\{C_i\\}`, eq. (05)), and the eigenproblems of :mod:`petic_env.theory` split
into the connected components of their joint sparsity pattern. Both are written here with numpy alone: they
give the same arrays as ``scipy.linalg.block_diag`` and ``scipy.sparse.csgraph.connected_components``
(``tests/test_blocks.py`` checks both against scipy), and keep scipy's import (~0.25 s, a third of the
start-up budget of ``petic simulate``, issue 22 item 6) off the paths that only simulate.
"""

from __future__ import annotations

import numpy as np

__all__ = ["block_diag", "connected_components"]


def block_diag(*blocks: np.ndarray) -> np.ndarray:
    """:math:`\\mathrm{diag}\\{M_1, \\dots, M_k\\}` for 2-D arrays ``M_j`` of shapes ``(r_j, c_j)``.

    Returns an ``(sum r_j, sum c_j)`` array of the blocks' common result dtype (``(0, 0)`` float64 for no block),
    as ``scipy.linalg.block_diag`` does for 2-D inputs.

    Raises
    ------
    ValueError
        If a block is not 2-D.
    """
    mats = [np.asarray(M) for M in blocks]
    for k, M in enumerate(mats):
        if M.ndim != 2:
            raise ValueError(f"block_diag: block {k} must be 2-D, got shape {M.shape}")
    dtype = np.result_type(*mats) if mats else np.float64
    out = np.zeros((sum(M.shape[0] for M in mats), sum(M.shape[1] for M in mats)), dtype=dtype)
    r = c = 0
    for M in mats:
        out[r:r + M.shape[0], c:c + M.shape[1]] = M
        r += M.shape[0]
        c += M.shape[1]
    return out


def connected_components(adjacency: np.ndarray) -> tuple[int, np.ndarray]:
    """The connected components of the undirected graph whose edges are the nonzeros of ``adjacency`` ``(n, n)``.

    Returns ``(n_components, labels)``, ``labels[i]`` in ``0 .. n_components - 1``, numbered in the order of
    each component's smallest node (the numbering of ``scipy.sparse.csgraph.connected_components`` with
    ``directed=False``).

    Each round sets every node's label to the smallest label among itself and its neighbours, then jumps each
    label to its label's label; labels only decrease and stay inside their component, and the fixed point gives
    each component its smallest node.
    """
    A = np.asarray(adjacency)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"connected_components: expected a square (n, n) adjacency, got shape {A.shape}")
    n = A.shape[0]
    i, j = np.nonzero(A)
    i, j = np.concatenate([i, j]), np.concatenate([j, i])  # undirected: each edge both ways
    root = np.arange(n)
    while True:
        new = root.copy()
        np.minimum.at(new, i, root[j])
        new = new[new]
        if np.array_equal(new, root):
            break
        root = new
    roots, labels = np.unique(root, return_inverse=True)
    return len(roots), labels.reshape(n).astype(np.int32)
