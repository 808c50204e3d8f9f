"""``petic`` command line: checks before the work, one-line errors, default preset, warnings, outputs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from unittest import mock

import pytest

from petic_env import cli
from petic_env.cli import main, resolve_controller
from petic_env.errors import ConfigError
from petic_env.safeio import atomic_write_text, prepare_output_dir, prepare_output_file, read_structured


def _fail_if_run(*_a, **_k):  # noqa: ANN002, ANN003, ANN202
    raise AssertionError("the simulation started before the arguments were checked")


@pytest.fixture()
def no_compute():
    with mock.patch("petic_env.cli._run", _fail_if_run):
        yield


@pytest.fixture()
def afile(tmp_path):
    p = tmp_path / "afile"
    p.write_text("x")
    return p


@pytest.mark.parametrize("argv, text", [
    (["simulate", "--seed", "-1"], "--seed: expected a seed (an integer >= 0), got -1"),
    (["simulate", "--paths", "0"], "--paths: expected an integer >= 1, got 0"),
    (["simulate", "--horizon", "-1"], "--horizon: expected a horizon T > 0 in seconds, got -1"),
    (["simulate", "--horizon", "nan"], "--horizon: expected a horizon T > 0 in seconds, got nan"),
    (["simulate", "--chunks", "0"], "--chunks: expected an integer >= 1, got 0"),
    (["simulate", "--controller", "pettic"], "--controller: unknown controller 'pettic'; expected a preset "
                                             "(petic, petic-delay, certified, certified-delay) or one of fixed, none"),
    (["simulate", "--controller", "fixed", "--preset", "x"], "--preset: unknown preset 'x'"),
    (["simulate", "--json", "/proc/petic/x.json"], "--json: cannot create the folder /proc/petic"),
    (["simulate", "--json", "/proc/x.json"], "--json: cannot write /proc/x.json: /proc is not writable"),
    (["simulate", "--json", "{afile}/x.json"], "--json: {afile} is a file, so {afile}/x.json cannot be created"),
    (["simulate", "--json", "{tmp}"], "--json: {tmp} is a folder; expected a file name"),
    (["simulate", "--plot", "{afile}"], "--plot: {afile} is a file; expected a folder"),
    (["simulate", "--scenario", "nothere.yaml"], "scenario: file not found: nothere.yaml"),
    (["example", "--out", "{afile}/out"], "--out: {afile} is a file"),
    (["example", "--seed", "-3"], "--seed: expected a seed"),
    (["check", "--preset", "nope"], "--preset: unknown preset 'nope'"),
    (["check", "--json", "{afile}/c.json"], "--json: {afile} is a file"),
    (["check", "--horizon", "1e9"], "--horizon: the time-uniform conditions are checked at every sampling instant"),
    (["synthesize", "--out", "s.txt"], "--out: expected a .yaml, .yml or .json file, got 's.txt'"),
    (["synthesize", "--base", "nope"], "--base: unknown preset 'nope'"),
    (["synthesize", "--maxiter", "0"], "--maxiter: expected an integer >= 1, got 0"),
    (["synthesize", "--seed", "-1"], "--seed: expected a seed"),
    (["reproduce", "--paths", "10"], "--paths: expected an integer >= 100, got 10"),
    (["reproduce", "--out", "{afile}"], "--out: {afile} is a file; expected a folder"),
    (["scenario", "export"], "--out: export needs --out FILE"),
    (["scenario", "export", "--out", "/proc/x.yaml"], "--out: cannot write /proc/x.yaml"),
    (["compare", "--total-timesteps", "0"], "--total-timesteps: expected an integer >= 1, got 0"),
    (["compare", "--seeds", "1", "-2"], "--seeds: expected a seed (an integer in [0, 4294967295]), got -2"),
    (["compare", "--out", "{afile}"], "--out: {afile} is a file; expected a folder"),
    (["compare", "--printed-preset", "x"], "--printed-preset: unknown preset 'x'"),
    (["compare", "--horizon", "1e12"], "--horizon: an episode of 1e+12 s has"),
])
def test_errors_are_one_line_before_any_work(no_compute, capsys, tmp_path, afile, argv, text):
    argv = [a.format(afile=afile, tmp=tmp_path) for a in argv]
    with mock.patch("train.compare.train_all", _fail_if_run), mock.patch("petic_env.synthesis.synthesize",
                                                                          _fail_if_run), \
            mock.patch("petic_env.reproduce.reproduce", _fail_if_run):
        assert main(argv) == 2
    err = capsys.readouterr().err
    assert text.format(afile=afile, tmp=tmp_path) in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_output_folders_are_created_first(tmp_path):
    seen = []

    def fake_run(*_a, **_k):  # noqa: ANN002, ANN003, ANN202
        seen.append((tmp_path / "a" / "b").is_dir() and (tmp_path / "figs").is_dir())
        raise AssertionError("stop")

    with mock.patch("petic_env.cli._run", fake_run), pytest.raises(AssertionError, match="stop"):
        main(["simulate", "--json", str(tmp_path / "a" / "b" / "r.json"), "--plot", str(tmp_path / "figs")])
    assert seen == [True]  # the folders existed when the work started
    assert not (tmp_path / "a").exists() and not (tmp_path / "figs").exists()  # the failed run removed them
    assert main(["scenario", "export", "--out", str(tmp_path / "new" / "s.yaml")]) == 0  # parents created
    assert (tmp_path / "new" / "s.yaml").is_file()


def test_prepare_output_file_and_dir(tmp_path, afile):
    assert prepare_output_file(tmp_path / "x" / "y.json", "--json") == tmp_path / "x" / "y.json"
    assert (tmp_path / "x").is_dir() and not (tmp_path / "x" / "y.json").exists()
    for bad, field in (("", "--json"), (None, "--json"), ("a\x00b", "--json")):
        with pytest.raises(ConfigError, match=field):
            prepare_output_file(bad, field)
    with pytest.raises(ConfigError, match="is a folder"):
        prepare_output_file(tmp_path, "--json")
    with pytest.raises(ConfigError, match="cannot use|cannot create|too long"):
        prepare_output_file(tmp_path / ("n" * 300) / "x.json", "--json")
    assert prepare_output_dir(tmp_path / "d" / "e", "--out").is_dir()
    with pytest.raises(ConfigError, match="is a file; expected a folder"):
        prepare_output_dir(afile, "--out")
    assert list(tmp_path.rglob(".*~petic*")) == []  # the write probes leave nothing behind


def test_atomic_write_replaces_whole_files(tmp_path):
    p = tmp_path / "a.json"
    atomic_write_text(p, "old")
    with pytest.raises(RuntimeError), mock.patch("pathlib.Path.write_text", side_effect=RuntimeError("disk")):
        atomic_write_text(p, "new")
    assert p.read_text() == "old" and sorted(x.name for x in tmp_path.iterdir()) == ["a.json"]
    atomic_write_text(p, "new")
    assert p.read_text() == "new"


@pytest.mark.parametrize("name, content, text", [
    ("bad.yaml", b"leader: [1, 2\nfoo: }", "bad.yaml:2:4: YAML syntax error"),
    ("bad.json", b'{"leader": 1,\n "x": ]}', "bad.json:2:7: JSON syntax error: Expecting value"),
    ("bin.yaml", b"\x89PNG\r\n\x1a\n\x00\x00", "bin.yaml:1:1: not a text file (byte 0x89 is not UTF-8)"),
    ("bin.json", b"{\n  \"a\": \xff}", "bin.json:2:8: not a text file (byte 0xff"),
    ("ctl.yaml", b'a: "\x01"', "ctl.yaml:1:5: YAML does not allow the character '\\x01'"),
    ("empty.yaml", b"", "scenario: {p} is empty; expected a mapping with at least the keys 'leader' and 'followers'"),
    ("blank.yaml", b"# nothing\n\n", "is empty"),
    ("empty.json", b"  ", "empty.json:1:3: JSON syntax error"),
    ("list.yaml", b"- 1\n- 2\n", "scenario: expected a mapping with at least the keys 'leader' and 'followers', got list"),
    ("deep.json", b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
])
def test_scenario_file_errors_name_file_line_and_column(tmp_path, capsys, name, content, text):
    p = tmp_path / name
    p.write_bytes(content)
    assert main(["scenario", "show", "--scenario", str(p)]) == 2
    err = capsys.readouterr().err
    assert text.format(p=p) in err, err
    assert len(err.strip().splitlines()) == 1


def test_read_structured_folder_and_missing(tmp_path):
    (tmp_path / "d.yaml").mkdir()
    with pytest.raises(ConfigError, match="is a folder"):
        read_structured(tmp_path / "d.yaml")
    with pytest.raises(ConfigError, match="file not found"):
        read_structured(tmp_path / "none.json")


def test_invalid_field_in_a_file_names_field_and_file(tmp_path, capsys, uav_ugv):
    data = uav_ugv.to_dict()
    data["followers"][2]["power"] = "fast"
    p = tmp_path / "s.json"
    p.write_text(json.dumps(data))
    assert main(["scenario", "show", "--scenario", str(p)]) == 2
    err = capsys.readouterr().err
    assert f"followers[ugv_0].power: expected a finite beta_i >= 0, got the string 'fast' (in {p})" in err


# ---------------------------------------------------------------------- default preset, warnings
def test_default_preset_is_the_certified_one(uav_ugv, linear_scenario, controller_factory):
    assert resolve_controller(uav_ugv, None, None) == ("certified", "petm")
    assert resolve_controller(uav_ugv, "fixed", None) == ("certified", "periodic")
    assert resolve_controller(uav_ugv, "none", None) == ("certified", "none")
    assert resolve_controller(uav_ugv, "petic", None) == ("petic", "petm")  # printed presets by name
    assert resolve_controller(uav_ugv, "fixed", "petic-delay") == ("petic-delay", "periodic")
    s = linear_scenario(controller=controller_factory(2, name="mine"))
    assert resolve_controller(s, None, None) == ("mine", "petm")  # no certified preset: the first


def test_simulate_default_run_is_certified_and_quiet(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["simulate", "--paths", "3", "--horizon", "0.05", "--no-progress", "--json", str(out)]) == 0
    cap = capsys.readouterr()
    assert "| certified |" in cap.out and "warning" not in cap.err
    assert json.loads(out.read_text())["controller"] == "certified"


def test_api_default_preset_matches_the_cli(uav_ugv):
    from petic_env import simulate

    assert simulate(uav_ugv, paths=2, horizon=0.03).meta["controller"] == "certified"


@pytest.mark.parametrize("engine", ["reference", "torch"])
def test_engine_option_gives_the_fast_engines_numbers(tmp_path, engine):
    if engine == "torch":
        pytest.importorskip("torch")
    runs = {}
    for name in ("fast", engine):
        out = tmp_path / f"{name}.json"
        assert main(["simulate", "--paths", "4", "--horizon", "0.3", "--no-progress", "--engine", name,
                     "--json", str(out)]) == 0
        runs[name] = json.loads(out.read_text())
    assert runs[engine]["engine"] == engine and runs["fast"]["engine"] == "fast"
    assert runs[engine]["updates"] == runs["fast"]["updates"]
    assert runs[engine]["mean_square"] == pytest.approx(runs["fast"]["mean_square"], rel=1e-9, abs=1e-300)

def test_printed_preset_warns_once_and_points_to_check(capsys):
    cli._WARNED.clear()
    for _ in range(2):
        assert main(["simulate", "--controller", "petic", "--paths", "3", "--horizon", "0.05", "--no-progress"]) == 0
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("warning:") and "preset 'petic'" in ln]
    assert len(lines) == 1, err
    assert "Theorem 1" in lines[0] and "Assumption 6" in lines[0]
    assert "`petic check --case petic --preset petic`" in lines[0]


def test_warnings_for_unreachable_followers_and_positive_gains(tmp_path, capsys, uav_ugv):
    data = uav_ugv.to_dict()
    data.pop("paper_H", None)
    data["adjacency"] = [[0, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]]  # ugv_0 <-> ugv_1 only
    data["pinning"] = [1, 0, 0, 0]
    gains = data["controllers"]["certified"]["gains"]
    data["controllers"]["certified"]["gains"] = [abs(g) for g in gains]  # k_i > 0: not the law (00)
    p = tmp_path / "s.yaml"
    import yaml

    p.write_text(yaml.safe_dump(data))
    cli._WARNED.clear()
    assert main(["simulate", "--scenario", str(p), "--paths", "2", "--horizon", "0.05", "--no-progress"]) == 0
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("warning:")]
    assert any("followers ugv_0, ugv_1 cannot be reached from the leader" in ln
               and f"`petic check --scenario {p}`" in ln for ln in err), err
    assert any("the gains k_i must be negative for (00)" in ln for ln in err), err


def test_horizon_5_writes_one_trajectory_figure_named_5s(tmp_path):
    out = tmp_path / "figs"
    assert main(["simulate", "--paths", "2", "--horizon", "5", "--no-progress", "--plot", str(out),
                 "--json", str(tmp_path / "r.json")]) == 0
    names = sorted(p.name for p in out.glob("trajectories_*"))
    assert names == ["trajectories_5s.png"]
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["requested_horizon"] == 5.0 and data["horizon"] == pytest.approx(5.001)
    assert main(["simulate", "--paths", "2", "--horizon", "12", "--no-progress", "--plot", str(out)]) == 0
    assert sorted(p.name for p in out.glob("trajectories_*")) == ["trajectories_10s.png", "trajectories_12s.png",
                                                                   "trajectories_5s.png"]


def test_example_writes_everything_atomically(tmp_path, linear_scenario, controller_factory):
    sc = tmp_path / "s.yaml"
    linear_scenario(controller=controller_factory(2, name="mine")).save(sc)
    out = tmp_path / "ex"
    assert main(["example", "--scenario", str(sc), "--paths", "2", "--horizon", "0.2", "--no-progress",
                 "--out", str(out)]) == 0
    summary = (out / "summary.md").read_text()
    assert "| none (mine gains) |" in summary and "| fixed (mine gains) |" in summary and "| mine |" in summary
    assert {p.name for p in out.glob("*.json")} == {"none-mine.json", "fixed-mine.json", "mine.json"}
    assert len(list((out / "figures").glob("*.png"))) == 3 * 8  # 5 + one error per agent + trajectories_0.2s
    assert not list(out.rglob(".*~petic*"))  # no temporary left


# ---------------------------------------------------------------------- Ctrl-C
@pytest.mark.parametrize("cmd", [["compare", "--quick", "--no-progress"], ["reproduce", "--no-progress"]])
def test_ctrl_c_ends_cleanly_with_the_way_to_resume(tmp_path, cmd):
    """SIGINT during the work: exit 130, one line saying how to resume, no traceback (no second one at exit)."""
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "petic_env.cli", *cmd, "--out", str(out)], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONWARNINGS": "ignore"},
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # not ignored
    deadline = time.time() + 300

    def started() -> bool:  # training (its TensorBoard folder) or the first simulation piece
        return any(out.glob("runs/*/tb")) if cmd[0] == "compare" else (out / "check_petic.json").exists()

    while time.time() < deadline and not started():
        time.sleep(0.2)
    assert started()
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, (proc.returncode, stderr[-2000:])
    assert "Traceback" not in stderr and "Exception ignored" not in stderr, stderr[-3000:]
    last = stderr.strip().splitlines()[-1]
    assert last.startswith(f"petic{' compare' if cmd[0] == 'compare' else ''}: interrupted; ") and \
        "rerun the same command" in last, last
    assert "--resume" not in last  # petic compare and petic reproduce resume by rerunning


def test_internal_errors_keep_their_traceback(capsys):
    with mock.patch("petic_env.cli.cmd_scenario", side_effect=ZeroDivisionError("bug")), \
            pytest.raises(ZeroDivisionError):
        main(["scenario", "show"])


# ---------------------------------------------------------------------- output that survives (issue 25)
def _enospc_for(name: str):  # noqa: ANN202
    """An ``os.replace`` that fails with a full disk when it renames onto a file called ``name``."""
    import errno

    real = os.replace

    def replace(src, dst, *a, **k):  # noqa: ANN001, ANN002, ANN003, ANN202
        if os.path.basename(os.fspath(dst)) == name:
            raise OSError(errno.ENOSPC, "No space left on device", os.fspath(src))
        return real(src, dst, *a, **k)

    return replace


def _one_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("warning:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("kind", ["simulate", "export", "example"])
def test_full_disk_is_one_line_and_keeps_earlier_files(tmp_path, capsys, monkeypatch, kind, linear_scenario,
                                                       controller_factory):
    if kind == "simulate":
        target, field = tmp_path / "r.json", "--json"
        target.write_text("old")
        argv = ["simulate", "--paths", "2", "--horizon", "0.2", "--no-progress", "--json", str(target)]
    elif kind == "export":
        target, field = tmp_path / "s.yaml", "--out"
        target.write_text("old")
        argv = ["scenario", "export", "--out", str(target)]
    else:
        sc = tmp_path / "s.yaml"
        linear_scenario(controller=controller_factory(2, name="mine")).save(sc)
        target, field = tmp_path / "ex" / "summary.md", "--out"
        argv = ["example", "--scenario", str(sc), "--paths", "2", "--horizon", "0.2", "--no-progress",
                "--out", str(tmp_path / "ex")]
    monkeypatch.setattr(os, "replace", _enospc_for(target.name))
    assert main(argv) == 2
    line = _one_line(capsys.readouterr().err)
    assert line == f"petic: error: {field}: cannot write {target}: No space left on device", line
    if kind == "example":  # the controllers' JSON written before the summary are there, whole
        assert not target.exists()
        for name in ("none-mine.json", "fixed-mine.json", "mine.json"):
            assert json.loads((tmp_path / "ex" / name).read_text())["label"]
    else:
        assert target.read_text() == "old"
    assert list(tmp_path.rglob("*~petic*")) == []  # no temporary left


def test_permission_error_while_writing_is_one_line(tmp_path, capsys, monkeypatch):
    import errno
    from pathlib import Path

    def refuse(self, *a, **k):  # noqa: ANN001, ANN002, ANN003, ANN202
        raise OSError(errno.EACCES, "Permission denied", str(self))

    monkeypatch.setattr(Path, "write_text", refuse)
    target = tmp_path / "c.json"
    assert main(["check", "--json", str(target)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line == f"petic: error: --json: cannot write {target}: Permission denied"
    assert list(tmp_path.iterdir()) == []


def _tree(folder):  # noqa: ANN001, ANN202
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_out_folder_in_use_by_another_run_is_refused(tmp_path, capsys, other_run_holds, no_compute):
    out = tmp_path / "results"
    pid = other_run_holds(out)
    (out / "summary.md").write_text("seed 1")
    before = _tree(out)
    assert main(["example", "--paths", "2", "--horizon", "0.2", "--no-progress", "--out", str(out)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith(f"petic: error: --out: {out} is in use by another petic run (pid {pid})"), line
    assert _tree(out) == before and not (out / "figures").exists()  # nothing changed


def test_plot_folder_in_use_is_refused_and_json_folder_removed(tmp_path, capsys, other_run_holds, no_compute):
    figs = tmp_path / "figs"
    pid = other_run_holds(figs)
    assert main(["simulate", "--paths", "2", "--horizon", "0.2", "--json", str(tmp_path / "new" / "deep" / "r.json"),
                 "--plot", str(figs)]) == 2
    assert f"--plot: {figs} is in use by another petic run (pid {pid})" in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "new").exists()  # the folder this refused run created is gone


def test_refused_example_leaves_no_new_folder(tmp_path, capsys, monkeypatch):
    def refuse(*_a, **_k):  # noqa: ANN002, ANN003, ANN202
        raise ConfigError("--paths", "refused for the test")

    monkeypatch.setattr(cli, "_run", refuse)
    out = tmp_path / "new" / "out"
    assert main(["example", "--paths", "2", "--horizon", "0.2", "--no-progress", "--out", str(out)]) == 2
    assert _one_line(capsys.readouterr().err) == "petic: error: --paths: refused for the test"
    assert list(tmp_path.iterdir()) == []  # out, out/figures, the lock file and new/ all removed
    # a folder that existed before is kept (and so is what it held)
    (tmp_path / "kept").mkdir()
    (tmp_path / "kept" / "a.txt").write_text("a")
    assert main(["example", "--paths", "2", "--horizon", "0.2", "--no-progress", "--out", str(tmp_path / "kept")]) == 2
    assert (tmp_path / "kept" / "a.txt").read_text() == "a"


def test_memory_refusal_names_paths_and_existing_options(tmp_path, capsys, monkeypatch, no_compute):
    monkeypatch.setattr(sys.modules["petic_env.simulate"], "available_memory", lambda: 1000)
    out = tmp_path / "new"
    assert main(["example", "--paths", "2", "--horizon", "0.2", "--out", str(out)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("petic: error: --paths: ") and "use fewer --paths or a shorter --horizon" in line, line
    assert "--record-every" not in line and "--chunks" not in line
    assert not out.exists()


def test_stale_temporaries_are_removed_at_start(tmp_path, linear_scenario, controller_factory):
    sc = tmp_path / "s.yaml"
    linear_scenario(controller=controller_factory(2, name="mine")).save(sc)
    out = tmp_path / "ex"
    (out / "figures").mkdir(parents=True)
    stale = [out / ".summary.md.~petic.abcd1234.tmp.md", out / "figures" / ".a.png.~petic.x1y2.tmp.png"]
    for p in stale:
        p.write_text("half")
    assert main(["example", "--scenario", str(sc), "--paths", "2", "--horizon", "0.2", "--no-progress",
                 "--out", str(out)]) == 0
    assert not any(p.exists() for p in stale)
    assert (out / "summary.md").is_file()


def test_compute_estimate_beyond_a_day_is_refused_unless_yes(capsys, monkeypatch, no_compute):
    argv = ["simulate", "--paths", "1000000000", "--chunks", "1000", "--no-progress"]
    assert main(argv) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("petic: error: --paths: 1.67e+12 path-steps") and "more than a day" in line, line
    assert " h on the fast engine" in line and "pass --yes" in line and "docs/benchmarks.md" in line
    monkeypatch.setattr(sys.modules["petic_env.simulate"], "available_memory", lambda: None)  # the memory check aside
    with pytest.raises(AssertionError, match="before the arguments"):  # --yes: the run starts
        main([*argv, "--yes"])
    assert "estimate: 1.67e+12 path-steps" in capsys.readouterr().err


@pytest.mark.parametrize("horizon, text", [
    ("0.001", "--horizon: expected a horizon >= dt = 0.003 s (one step of the scenario 'uav_ugv'), got 0.001"),
    ("0.005", "--horizon: expected a horizon >= Delta = 0.009 s, the first sampling instant of preset 'certified'"),
])
def test_degenerate_horizon_is_refused(capsys, no_compute, tmp_path, horizon, text):
    assert main(["simulate", "--horizon", horizon, "--paths", "2"]) == 2
    assert text in _one_line(capsys.readouterr().err)
    if horizon == "0.005":  # every preset runs: the largest Delta (petic-delay's) is the minimum
        text = "--horizon: expected a horizon >= Delta = 0.09 s, the first sampling instant of preset 'petic-delay'"
    assert main(["example", "--out", str(tmp_path / "ex"), "--horizon", horizon, "--paths", "2"]) == 2
    assert text in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "ex").exists()
    with pytest.raises(AssertionError, match="before the arguments"):  # no trigger: one step of dt is enough
        main(["simulate", "--controller", "none", "--horizon", "0.005", "--paths", "2"])


# ---------------------------------------------------------------- start-up: a command imports only what it runs
#: modules no `petic simulate` imports: the RL environments and the heavy libraries of other commands
_NOT_FOR_SIMULATE = ("petic_env.envs", "gymnasium", "pettingzoo", "matplotlib", "cvxpy", "torch", "benchmarks",
                     "train", "tqdm", "ray", "scipy.optimize", "petic_env.synthesis", "petic_env.plotting")


def _fresh(code: str) -> str:
    """stdout of ``code`` run by a fresh interpreter (the repository first on its path)."""
    from pathlib import Path

    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=root,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip().splitlines()[-1]


def _imported(prefixes: tuple[str, ...]) -> str:
    return (f"print(json.dumps(sorted(m for m in sys.modules if any(m == p or m.startswith(p + '.') "
            f"for p in {prefixes!r}))))")


def test_cli_import_is_light():
    """``import petic_env.cli`` (what every ``petic`` command pays first) imports no simulator, theory, RL env,
    benchmark or heavy library: each sub-command imports what it runs."""
    heavy = _NOT_FOR_SIMULATE + ("petic_env.simulate", "petic_env.theory", "petic_env.engines", "petic_env.dynamics")
    code = "import json, sys; import petic_env.cli; " + _imported(heavy)
    assert json.loads(_fresh(code)) == []


def test_simulate_imports_no_env_package_nor_heavy_library():
    """What ``petic simulate`` imports (its parser, the run, the theory warnings, the fast engine's modules):
    never the RL environments, Gymnasium, PettingZoo, matplotlib, cvxpy, torch, the benchmarks. The run is on
    the reference engine (nothing to compile here) and the fast engine's modules are imported beside it."""
    code = ("import json, sys; from petic_env.cli import main; "
            "rc = main(['simulate', '--paths', '2', '--horizon', '0.05', '--no-progress', '--engine', 'reference']); "
            "assert rc == 0, rc; import petic_env.engines.fast; " + _imported(_NOT_FOR_SIMULATE))
    assert json.loads(_fresh(code)) == []


def test_parser_builds_only_the_command_run():
    """``build_parser(command)`` gives the command its options and lists the others (``petic --help``) with
    the same help lines as the complete parser; ``build_parser()`` builds every sub-command."""
    def subparsers(p):  # noqa: ANN001, ANN202
        action = next(a for a in p._actions if a.dest == "command")
        return action.choices, {c.dest: c.help for c in action._choices_actions}

    full, full_help = subparsers(cli.build_parser())
    only, only_help = subparsers(cli.build_parser("simulate"))
    assert list(full) == list(only) and full_help == only_help
    assert "--paths" in only["simulate"].format_help()
    assert "--paths" not in only["example"].format_help()  # listed only
    for name in full:
        if name not in ("compare", "evaluate", "references"):  # the training scripts' own parsers take their options
            assert "--" in full[name].format_help(), name
    assert "--quick" in subparsers(cli.build_parser("bench"))[0]["bench"].format_help()


def test_package_names_are_lazy_and_complete():
    """``import petic_env`` imports none of its public names' modules; every name of ``__all__`` is there on
    access (``from petic_env import X`` included), and ``petic_env.simulate`` stays the function once the
    module ``petic_env.simulate`` is imported."""
    code = ("import json, sys; import petic_env; before = sorted(m for m in sys.modules if m.startswith(("
            "'petic_env.simulate', 'petic_env.envs', 'gymnasium', 'numba'))); "
            "from petic_env import *; import petic_env.simulate; from petic_env import simulate, env; "
            "import petic_env.simulate as s; "
            "ok = [callable(simulate), s is simulate, petic_env.simulate is simulate, env is petic_env.envs.env, "
            "hasattr(petic_env, 'engines'), not hasattr(petic_env, 'no_such_name')]; "
            "missing = [n for n in petic_env.__all__ if n not in globals()]; "
            "print(json.dumps([before, ok, missing]))")
    before, ok, missing = json.loads(_fresh(code))
    assert before == [] and all(ok) and missing == [], (before, ok, missing)


@pytest.mark.parametrize("code", [
    "import petic_env, sys; assert 'gymnasium' not in sys.modules; import gymnasium as gym",  # petic_env first
    "import gymnasium as gym; import petic_env",  # Gymnasium first
    "import gymnasium as gym; from petic_env.simulate import simulate; import petic_env.envs",  # envs directly
    "from petic_env.envs import PeticGymEnv; import gymnasium as gym",  # envs before Gymnasium
])
def test_gym_ids_registered_whatever_the_import_order(code):
    """The ids are registered once Gymnasium and petic_env are both imported, in either order (``import
    petic_env`` then ``gymnasium.make("petic_env/...")``), each with its ``max_episode_steps``."""
    out = _fresh(code + "; from petic_env.envs import GYM_IDS; import json; "
                 "print(json.dumps({i: gym.spec(i).max_episode_steps for i in GYM_IDS}))")
    steps = json.loads(out)
    assert len(steps) == 7 and all(isinstance(v, int) and v > 0 for v in steps.values()), steps
