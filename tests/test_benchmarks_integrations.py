"""benchmarks/integrations.py: the rows it returns (tiny rounds; the clients that are installed)."""

from __future__ import annotations

import importlib.util

from benchmarks.integrations import HEADER, integration_rows


def test_rows_of_the_installed_clients():
    rows = integration_rows(repeats=1, n_steps=5, log=None, slices=1)
    names = [r[0] for r in rows]
    assert "raw ParallelEnv, full infos" in names and "raw ParallelEnv, lean infos" in names
    for r in rows:
        assert len(r) == len(HEADER)
        assert float(r[1].split()[0]) > 0
    if importlib.util.find_spec("torchrl") is not None:  # with the [torchrl] extra
        assert "TorchRL PettingZooWrapper, lean infos" in names
        lean = rows[names.index("TorchRL PettingZooWrapper, lean infos")]
        assert lean[-1].startswith("lean/full ")
