"""Pieces of ``petic reproduce``: readings, horizon, update counts, bound check, resume."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from petic_env import simulate
from petic_env.reproduce import COUNT_HORIZON, _piece, bound_check, readings, update_counts
from tests.test_synthesis import unstable_pair


def test_count_horizon_gives_both_printed_counts():
    assert math.floor(COUNT_HORIZON / 0.009 + 1e-9) == 556
    assert math.floor(COUNT_HORIZON / 0.09 + 1e-9) == 55
    assert math.floor(5.0 / 0.009) == 555  # T = 5 s gives one fewer


def test_fixed_period_count_in_simulation(uav_ugv):
    r = simulate(uav_ugv, "certified", trigger="periodic", paths=2, horizon=COUNT_HORIZON, record_every=100)
    assert r.updates.tolist() == [556, 556]
    r = simulate(uav_ugv, "certified-delay", trigger="periodic", paths=2, horizon=COUNT_HORIZON, record_every=100)
    assert r.updates.tolist() == [55, 55]


def test_readings_by_hand(uav_ugv):
    rd = readings(uav_ugv)
    fp = {r["reading"]: r["value"] for r in rd["from_printed"]}
    margin = 2 * 12.34 * 0.003 - math.log(1.001) - math.log(0.98) - 10.99 * 0.009
    k = [x for x in fp if x.startswith("Assumption 6 margin")][0]
    assert fp[k] == pytest.approx(margin)
    assert margin < 0  # Assumption 6 fails even with the printed numbers
    g = [x for x in fp if x.startswith("gamma_bar' (Remark 13)")][0]
    assert fp[g] == pytest.approx(((2 * 2000 * 0.0047 - 8.19) * 0.09 - math.log(1.1) - math.log(1.16)) / 0.18)
    lt = {r["reading"]: r["value"] for r in rd["lambda_1_tilde"]}
    assert lt["lambda_max(J^T P J P^-1), H = -L+B"] == pytest.approx(1.1694, abs=1e-3)
    # lambda for P = p I can never be as small as the printed 8.19
    assert rd["lambda"][-1]["value"] > 8.19
    # every reading of lambda_1 for the printed PETIC gains is expanding
    assert all(r["value"] > 1 for r in rd["lambda_1"] if r["reading"].startswith("lambda_max"))


def test_update_counts_and_bound_check():
    s = unstable_pair()
    from petic_env.synthesis import synthesize

    res = synthesize(s, "petic", base="base", maxiter=8, seed=2, use_sdp=False)
    assert res.success
    s = s.replace(controllers={**s.controllers, "certified": res.controller})
    c = update_counts(s, "certified", paths=50, seed=0, horizon=1.0)
    assert c["periodic"]["mean"] == 20 and c["petm"]["mean"] <= 20
    d = bound_check(s, "certified", paths=300, seed=1, horizon=1.0)
    assert d["pass"] and d["diverged"] == 0 and d["certified"]
    assert np.all(np.asarray(d["bound"]) > 0)


def test_piece_resumes(tmp_path):
    calls = []

    def fn():
        calls.append(1)
        return {"x": 1}

    assert _piece(tmp_path, "a", fn) == {"x": 1}
    assert _piece(tmp_path, "a", fn) == {"x": 1}
    assert len(calls) == 1
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": 1}


@pytest.mark.ray
def test_reproduce_pieces_on_ray_equal_local_chunks(uav_ugv):
    """`petic reproduce --ray` equals `--chunks K` in one process (same seeded chunks)."""
    pytest.importorskip("ray")
    from petic_env import reproduce as rp

    saved = dict(rp.DISTRIBUTION)
    try:
        rp.DISTRIBUTION.update(chunks=4, ray=None)
        local = rp.update_counts(uav_ugv, "certified-delay", paths=8, seed=3, horizon=0.9)
        rp.DISTRIBUTION.update(chunks=4, ray="local")
        remote = rp.update_counts(uav_ugv, "certified-delay", paths=8, seed=3, horizon=0.9)
    finally:
        rp.DISTRIBUTION.clear()
        rp.DISTRIBUTION.update(saved)
    assert local == remote


def test_damaged_piece_is_moved_aside_and_recomputed(tmp_path, capsys):
    calls = []

    def fn():
        calls.append(1)
        return {"x": len(calls)}

    (tmp_path / "a.json").write_text('{"x": 1')  # cut short (a disk error, an editor)
    assert _piece(tmp_path, "a", fn) == {"x": 1} and len(calls) == 1
    assert "is damaged" in capsys.readouterr().err
    assert (tmp_path / "a.json.damaged").read_text() == '{"x": 1'
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": 1}
    assert not list(tmp_path.glob(".*~petic*"))  # written through a renamed temporary


# ---------------------------------------------------------------------- the output folder's lock
from tests.test_safeio import one_line, tree  # noqa: E402


@pytest.fixture()
def no_pieces(monkeypatch):
    """A refused reproduction must compute nothing: a piece or a scenario read fails the test at once."""
    from petic_env import reproduce as rp

    def computed(*_a, **_k):  # noqa: ANN002, ANN003, ANN202
        pytest.fail("petic reproduce started its work although its --out was locked by another run")

    monkeypatch.setattr(rp, "_piece", computed)
    monkeypatch.setattr(rp, "load_scenario", computed)


def test_reproduce_out_in_use_by_another_run_is_refused(tmp_path, capsys, other_run_holds, no_pieces):
    from petic_env.cli import main

    out = tmp_path / "repro"
    pid = other_run_holds(out)
    (out / "readings.json").write_text('{"the other run": 1}')
    before = tree(out)
    assert main(["reproduce", "--out", str(out), "--no-progress"]) == 2
    line = one_line(capsys.readouterr().err)
    assert line == (f"petic: error: --out: {out} is in use by another petic run (pid {pid}); wait for it to finish "
                    "or choose another folder"), line
    assert tree(out) == before  # no figures/, no piece, the other run's lock file untouched


def test_reproduce_api_refuses_a_locked_out_too(tmp_path, other_run_holds, no_pieces):
    from petic_env.errors import ConfigError
    from petic_env.reproduce import reproduce

    out = tmp_path / "repro"
    pid = other_run_holds(out)
    before = tree(out)
    with pytest.raises(ConfigError, match=rf"^out: {out} is in use by another petic run \(pid {pid}\)"):
        reproduce(out, progress=False)
    assert tree(out) == before


def test_reproduce_errors_name_the_option_it_came_from(tmp_path, capsys, no_pieces):
    """Under ``petic reproduce`` the folder errors of :func:`reproduce` name ``--out``; called from Python, ``out``."""
    from petic_env.cli import main
    from petic_env.errors import ConfigError
    from petic_env.reproduce import reproduce

    out = tmp_path / "repro"
    out.mkdir()
    (out / "figures").write_text("a file where the figures go")
    assert main(["reproduce", "--out", str(out), "--no-progress"]) == 2
    assert one_line(capsys.readouterr().err) == f"petic: error: --out: {out / 'figures'} is a file; expected a folder"
    api = tmp_path / "api"
    api.mkdir()
    (api / "figures").write_text("a file")
    with pytest.raises(ConfigError, match=rf"^out: {api / 'figures'} is a file"):
        reproduce(api, progress=False)
