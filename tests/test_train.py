"""Training scripts, resume, loading, evaluation and the comparison (tiny budgets)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from petic_env.errors import ConfigError  # noqa: E402
from train import compare, ppo, ppo_shared  # noqa: E402
from train.args import parse  # noqa: E402
from train.common import latest_checkpoint, load_policy  # noqa: E402
from train.evaluation import METRICS, evaluate_policy, summarize  # noqa: E402

TINY = ["--controller", "petic-delay", "--horizon", "0.45", "--no-progress"]


def test_args_parser_types_and_help():
    a = parse(compare.Args, ["--seeds", "4", "5", "--no-shared", "--psi2-sweep", "1.0", "1.5"])
    assert a.seeds == (4, 5) and a.shared is False and a.psi2_sweep == (1.0, 1.5)
    with pytest.raises(SystemExit):
        parse(compare.Args, ["--sedes", "1"])  # a typo is an error


def test_ppo_central_trains_checkpoints_resumes_and_loads(tmp_path):
    argv = ["--view", "agent_trigger", "--total-timesteps", "256", "--num-envs", "4", "--n-steps", "32",
            "--checkpoint-freq", "128", "--run-dir", str(tmp_path), "--seed", "3", *TINY]
    assert ppo.main(argv) == 0
    run = tmp_path / "ppo_agent_trigger_uav_ugv_s3"          # seed in the run name
    assert (run / "model.zip").exists() and (run / "tb").exists()
    assert latest_checkpoint(run).name == "model_256_steps.zip"
    # resume to a larger budget continues from 256 steps, not from zero
    assert ppo.main([*argv[:2], "--total-timesteps", "384", *argv[4:], "--resume"]) == 0
    from stable_baselines3 import PPO

    assert PPO.load(run / "model.zip").num_timesteps == 384
    # a loaded policy acts like the saved model
    pol = load_policy(run)
    model = PPO.load(run / "model.zip", device="cpu")
    obs = np.random.default_rng(0).normal(size=(6, 65)).astype(np.float32)
    from train.common import symlog

    np.testing.assert_array_equal(pol.compute_action(obs), model.predict(symlog(obs), deterministic=True)[0])


def test_resume_when_finished_does_nothing(tmp_path, capsys):
    argv = ["--view", "trigger", "--total-timesteps", "128", "--num-envs", "2", "--n-steps", "32",
            "--checkpoint-freq", "64", "--run-dir", str(tmp_path), *TINY]
    ppo.main(argv)
    capsys.readouterr()
    ppo.main([*argv, "--resume"])
    assert "nothing to do" in capsys.readouterr().out


def test_sac_needs_continuous_view(tmp_path, capsys):
    from petic_env.errors import ConfigError

    with pytest.raises(ConfigError, match="continuous"):
        parse(ppo.Args, ["--algo", "sac", "--view", "trigger", "--run-dir", str(tmp_path), *TINY])
    assert ppo.main(["--algo", "sac", "--view", "trigger", "--run-dir", str(tmp_path), *TINY]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--algo: sac needs a continuous view" in err
    assert not any(tmp_path.iterdir())  # nothing created


def test_sac_threshold_smoke(tmp_path):
    assert ppo.main(["--algo", "sac", "--view", "threshold", "--total-timesteps", "64", "--num-envs", "2",
                     "--net-arch", "16", "8", "--gradient-steps", "-1", "--run-dir", str(tmp_path), *TINY]) == 0
    run = tmp_path / "ppo_threshold_uav_ugv_s1".replace("ppo", "sac")
    pol = load_policy(run)
    act = pol.compute_action(np.zeros((3, 65), np.float32))
    assert act.shape == (3, 4) and np.all((act >= 1.0) & (act <= 2.0))
    import stable_baselines3 as sb3

    model = sb3.SAC.load(run / "model.zip", device="cpu")
    sizes = [m.out_features for m in model.actor.latent_pi if hasattr(m, "out_features")]
    assert sizes == [16, 8]  # --net-arch reached the networks
    assert model.gradient_steps == -1 and model.replay_buffer.buffer_size == 64 // 2 + 1  # the whole run, per env


@pytest.mark.parametrize("argv, field", [(["--gradient-steps", "0"], "--gradient-steps"),
                                         (["--gradient-steps", "-2"], "--gradient-steps"),
                                         (["--net-arch", "0"], "--net-arch")])
def test_sac_network_arguments_are_checked(argv, field):
    with pytest.raises(ConfigError) as err:
        parse(ppo.Args, ["--algo", "sac", "--view", "threshold", *argv])
    assert err.value.field == field


def test_to_box_maps_the_unit_box_onto_the_env_box():
    from train.common import to_box

    low, high = np.array([1.0, 0.5]), np.array([2.0, 4.5])
    np.testing.assert_allclose(to_box(np.array([[-1.0, -1.0], [0.0, 0.0], [1.0, 1.0], [5.0, -7.0]]), low, high),
                               [[1.0, 0.5], [1.5, 2.5], [2.0, 4.5], [2.0, 0.5]])


@pytest.mark.parametrize("script", ["ppo", "ppo_shared"])
def test_action_rescale_trains_in_the_unit_box_and_acts_in_the_env_box(tmp_path, script):
    """With --action-rescale the model's action space is [-1, 1] (a Gaussian policy's mean 0 is the box's
    middle, not its edge), run.json records the env's box, and the loaded policy maps the model's actions onto
    it: exactly to_box of the raw prediction."""
    from stable_baselines3 import PPO

    from train.common import symlog, to_box

    if script == "ppo":
        argv = ["--view", "threshold"]
        name = "ppo_threshold_uav_ugv_s1"
    else:
        argv = ["--action-mode", "threshold"]
        name = "ppo_shared_threshold_uav_ugv_s1"
    main = ppo.main if script == "ppo" else ppo_shared.main
    assert main([*argv, "--action-rescale", "--total-timesteps", "64", "--num-envs", "2", "--n-steps", "32",
                 "--run-dir", str(tmp_path), *TINY]) == 0
    run = tmp_path / name
    info = json.loads((run / "run.json").read_text())
    low, high = np.array(info["action_rescale"]["low"]), np.array(info["action_rescale"]["high"])
    assert np.all(low == 1.0) and np.all(high == 2.0)
    model = PPO.load(run / "model.zip", device="cpu")
    assert float(model.action_space.low.min()) == -1.0 and float(model.action_space.high.max()) == 1.0
    pol = load_policy(run)
    obs = np.random.default_rng(0).normal(size=(6, 65)).astype(np.float32)
    act = pol.compute_action(obs)
    assert act.shape == (6, 4) and np.all((act >= 1.0) & (act <= 2.0))
    if script == "ppo":
        raw = model.predict(symlog(obs), deterministic=True)[0]
        np.testing.assert_allclose(act, to_box(raw, low, high), rtol=1e-6)


def test_action_rescale_needs_a_box_view(tmp_path):
    with pytest.raises(ConfigError, match="action_rescale"):
        ppo.Args(view="agent_trigger", action_rescale=True, run_dir=str(tmp_path))
    with pytest.raises(ConfigError, match="action_rescale"):
        ppo_shared.Args(action_mode="trigger", action_rescale=True, run_dir=str(tmp_path))


@pytest.mark.parametrize("backend", ["batched", "supersuit"])
def test_shared_policy_backends(tmp_path, backend):
    assert ppo_shared.main(["--total-timesteps", "256", "--num-envs", "2", "--n-steps", "32",
                            "--backend", backend, "--run-dir", str(tmp_path), *TINY]) == 0
    pol = load_policy(tmp_path / "ppo_shared_trigger_uav_ugv_s1")
    state = np.zeros((5, 65), np.float32)
    assert pol.compute_action(state).shape == (5, 4)
    obs = {a: np.zeros(16, np.float32) for a in ("uav_0", "uav_1", "ugv_0", "ugv_1")}
    assert set(pol.compute_action(obs)) == set(obs)


def test_evaluation_is_seeded_and_counts():
    from agents import make_reference_policy
    from petic_env.envs import PeticGymEnv

    kw = {"controller": "petic-delay", "horizon": 0.9}
    pol = make_reference_policy("always", PeticGymEnv("agent_trigger", **kw))
    a = evaluate_policy(pol, "agent_trigger", kw, [1, 2, 3])
    b = evaluate_policy(pol, "agent_trigger", kw, [1, 2, 3])
    for m in METRICS:
        np.testing.assert_array_equal(a[m], b[m])
    assert np.all(a["updates"] == 10) and np.all(a["agent_updates"] == 40)
    np.testing.assert_allclose(a["min_interval"], 0.09)
    # messages of one synchronous firing: 2 * edges + pinned followers (2 * 5 + 2 = 12)
    assert np.all(a["messages"] == 10 * 12)


def test_summarize_ci_matches_t_interval():
    from scipy import stats

    v = np.array([1.0, 2.0, 4.0, 8.0])
    mean, half, n = summarize(v)
    assert (mean, n) == (3.75, 4)
    lo, hi = stats.t.interval(0.95, 3, loc=v.mean(), scale=stats.sem(v))
    assert half == pytest.approx((hi - lo) / 2)


def test_compare_end_to_end_resume_and_table_from_csv(tmp_path):
    out = tmp_path / "cmp"
    argv = ["--learn-views", "agent_trigger", "--seeds", "1", "--total-timesteps", "128", "--num-envs", "2",
            "--eval-episodes", "6", "--psi2-sweep", "1.0", "1.2", "--period-sweep", "1", "3",
            "--out", str(out), "--no-shared", *TINY]
    assert compare.main(argv) == 0
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    policies = {r["policy"] for r in rows}
    # every learned policy twice: sampled and in its mode (the deployed controller), as separate rows
    assert {"ppo_agent_trigger_s1 (sampled)", "ppo_agent_trigger_s1 (mode)", "fixed every 1", "fixed every 3",
            "no control"} <= policies
    assert any(p.startswith("PETM petic-delay") for p in policies)
    assert any("(printed)" in p for p in policies)
    assert len(rows) == 6 * len(policies)
    assert all(set(compare.FIELDS) == set(r) for r in rows)
    assert (out / "figures" / "pareto.png").stat().st_size > 0
    assert (out / "figures" / "learning_curves.png").stat().st_size > 0
    # the table's numbers are a recomputation from the CSV
    table = (out / "summary.md").read_text()
    fixed = [float(r["messages"]) for r in rows if r["policy"] == "fixed every 3"]
    mean, half, _ = summarize(fixed)
    assert "| fixed every 3 | fixed period | " in table
    line = next(ln for ln in table.splitlines() if ln.startswith("| fixed every 3 |"))
    assert f"{mean:.4g}" in line.split("|")[3]
    # resume: nothing is redone (same CSV, model untouched)
    mtime = (out / "runs" / "ppo_agent_trigger_s1" / "model.zip").stat().st_mtime
    assert compare.main(argv) == 0
    assert len(list(csv.DictReader((out / "episodes.csv").open()))) == len(rows)
    assert (out / "runs" / "ppo_agent_trigger_s1" / "model.zip").stat().st_mtime == mtime
    assert (out / "summary.md").read_text() == table  # the same table (bootstrap intervals seeded)
    # an interrupted evaluation continues with the missing policies only
    kept = [r for r in rows if r["policy"] != "no control"]
    with (out / "episodes.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=compare.FIELDS)
        w.writeheader()
        w.writerows(kept)
    assert compare.main(argv) == 0
    again = list(csv.DictReader((out / "episodes.csv").open()))
    assert len(again) == len(rows) and again[-1]["policy"] == "no control"


def test_petic_evaluate_cli(tmp_path):
    from petic_env.cli import main

    out = tmp_path / "ev.json"
    assert main(["evaluate", "--policy", "petm", "--controller", "petic-delay", "--episodes", "4",
                 "--horizon", "0.9", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["no_zeno"] is True and data["min_inter_event_time"] >= 0.09 - 1e-12
    assert data["bound"]["instants"] == 10
    assert main(["evaluate", "--policy", "greedy"]) == 2


def test_a_trained_run_is_evaluated_in_its_own_env(tmp_path):
    """``petic evaluate`` and ``--extra-runs`` use the run's safe mode (what its actions mean) and preset."""
    from train import evaluate

    argv = ["--view", "agent_trigger", "--total-timesteps", "64", "--num-envs", "2", "--n-steps", "32",
            "--run-dir", str(tmp_path), "--seed", "1", "--shield", "petm", "--terminal-weight", "2",
            "--controller", "certified", "--horizon", "0.45", "--no-progress"]
    assert ppo.main(argv) == 0
    run = tmp_path / "ppo_agent_trigger_uav_ugv_s1"
    view, _, kw, _ = evaluate.resolve(evaluate.Args(policy=str(run), episodes=2))
    assert view == "agent_trigger" and kw["shield"] == "petm" and kw["terminal_weight"] == 2
    assert kw["controller"] == "certified" and kw["horizon"] == 0.45
    # --horizon is the one override; another preset is refused with the reason
    assert evaluate.resolve(evaluate.Args(policy=str(run), episodes=2, horizon=0.3))[2]["horizon"] == 0.3
    with pytest.raises(ConfigError, match="trained with controller 'certified'"):
        evaluate.resolve(evaluate.Args(policy=str(run), episodes=2, controller="petic"))
    from petic_env.cli import main as cli

    out = tmp_path / "ev.json"
    assert cli(["evaluate", "--policy", str(run), "--episodes", "2", "--no-progress", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["policy_bound"]["certified"] is True and res["policy_bound"]["source"] == "shield"
    # the comparison evaluates an extra run with its shield; one of another preset is refused
    a = parse(compare.Args, ["--controller", "certified", "--horizon", "0.45"])
    kind, view, kw = compare.extra_run_env(a, str(run))
    assert (kind, view, kw["shield"]) == ("central", "agent_trigger", "petm")
    with pytest.raises(ConfigError, match="extra_runs"):
        compare.extra_run_env(parse(compare.Args, ["--controller", "petic", "--horizon", "0.45"]), str(run))


def _rows_by_policy(path):
    rows = list(csv.DictReader(path.open()))
    return sorted((r["policy"], r["episode_seed"], tuple(r[m] for m in METRICS)) for r in rows)


@pytest.mark.ray
def test_compare_on_ray_equals_single_process(tmp_path):
    """Evaluations fanned out as Ray tasks give the same episodes as one process."""
    pytest.importorskip("ray")
    base = ["--learn-views", "none", "--no-shared", "--eval-episodes", "4", "--psi2-sweep", "1.0", "1.3",
            "--period-sweep", "2", *TINY]
    assert compare.main([*base, "--out", str(tmp_path / "local")]) == 0
    assert compare.main([*base, "--out", str(tmp_path / "ray"), "--ray"]) == 0
    assert _rows_by_policy(tmp_path / "local" / "episodes.csv") == _rows_by_policy(tmp_path / "ray" / "episodes.csv")


def _params(run):
    from stable_baselines3 import PPO

    model = PPO.load(run / "model.zip", device="cpu")
    return {k: v.detach().numpy().copy() for k, v in model.policy.state_dict().items()}


def test_resumed_training_equals_uninterrupted(tmp_path):
    """Training in seeded segments: 128 steps then a resume to 256 gives the uninterrupted 256-step model,
    bit for bit (same parameters, same VecNormalize statistics)."""
    import pickle

    argv = ["--view", "agent_trigger", "--num-envs", "4", "--n-steps", "32", "--checkpoint-freq", "128",
            "--seed", "5", *TINY]
    assert ppo.main([*argv, "--total-timesteps", "256", "--run-dir", str(tmp_path / "a")]) == 0
    assert ppo.main([*argv, "--total-timesteps", "128", "--run-dir", str(tmp_path / "b")]) == 0
    assert ppo.main([*argv, "--total-timesteps", "256", "--run-dir", str(tmp_path / "b"), "--resume"]) == 0
    name = "ppo_agent_trigger_uav_ugv_s5"
    pa, pb = _params(tmp_path / "a" / name), _params(tmp_path / "b" / name)
    assert pa.keys() == pb.keys()
    for k in pa:
        np.testing.assert_array_equal(pa[k], pb[k], err_msg=k)
    sa, sb = (pickle.loads((tmp_path / d / name / "vecnormalize.pkl").read_bytes()).ret_rms for d in "ab")
    assert sa.count == sb.count and sa.var == sb.var
    # and a different seed gives a different model (the comparison can fail)
    assert ppo.main([*argv[:-len(TINY) - 2], "--seed", "6", *TINY, "--total-timesteps", "128",
                     "--run-dir", str(tmp_path / "c")]) == 0
    pc = _params(tmp_path / "c" / "ppo_agent_trigger_uav_ugv_s6")
    assert any(not np.array_equal(pa[k], pc[k]) for k in pa)


def test_damaged_checkpoint_is_moved_aside(tmp_path, capsys):
    argv = ["--view", "trigger", "--total-timesteps", "128", "--num-envs", "2", "--n-steps", "32",
            "--checkpoint-freq", "64", "--run-dir", str(tmp_path), *TINY]
    assert ppo.main(argv) == 0
    run = tmp_path / "ppo_trigger_uav_ugv_s1"
    newest = latest_checkpoint(run)
    assert newest.name == "model_128_steps.zip"
    newest.write_bytes(newest.read_bytes()[:100])  # a disk error, or an older non-atomic save
    assert latest_checkpoint(run).name == "model_64_steps.zip"
    assert (run / "checkpoints" / "model_128_steps.zip.damaged").exists()
    assert "damaged" in capsys.readouterr().out


def test_corrupted_run_files_are_one_line_errors(tmp_path, capsys):
    from petic_env.cli import main

    argv = ["--view", "trigger", "--total-timesteps", "64", "--num-envs", "2", "--n-steps", "32",
            "--run-dir", str(tmp_path), *TINY]
    assert ppo.main(argv) == 0
    run = tmp_path / "ppo_trigger_uav_ugv_s1"
    (run / "model.zip").write_bytes(b"PK\x03\x04 not really a zip")
    capsys.readouterr()
    assert main(["evaluate", "--policy", str(run), "--episodes", "2", "--horizon", "0.45"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "model.zip is not a readable PPO model" in err
    (run / "run.json").write_text('{"kind": "central",\n "args": ')
    assert main(["evaluate", "--policy", str(run), "--episodes", "2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "run.json:2:10: JSON syntax error" in err
    (run / "run.json").write_text('{"kind": "central"}')
    assert main(["evaluate", "--policy", str(run), "--episodes", "2"]) == 2
    assert "required key 'args' is missing" in capsys.readouterr().err


@pytest.mark.parametrize("argv, text", [
    (["--gamma", "2"], "--gamma: expected a discount factor in (0, 1], got 2"),
    (["--gamma", "0"], "--gamma: expected a discount factor in (0, 1], got 0"),
    (["--total-timesteps", "0"], "--total-timesteps: expected an integer >= 1, got 0"),
    (["--seed", "-1"], "--seed: expected a seed (an integer in [0, 4294967295]), got -1"),
    (["--seed", str(2 ** 32)], "--seed: expected a seed (an integer in [0, 4294967295]), got 4294967296"),
    (["--algo", "ddpg"], "--algo: expected one of ppo, sac; got 'ddpg'"),
    (["--view", "bogus"], "--view: expected one of trigger, agent_trigger, threshold, gain, impulse; got 'bogus'"),
    (["--learning-rate", "-1"], "--learning-rate: expected a step size > 0"),
    (["--horizon", "-1"], "--horizon: expected an episode length in seconds >= 0"),
    (["--controller", "nope"], "unknown preset 'nope'"),
])
def test_ppo_argument_errors_before_any_folder(tmp_path, capsys, argv, text):
    assert ppo.main([*argv, "--run-dir", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err
    assert text in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("argv, text", [
    (["--episodes", "-1"], "--episodes: expected an integer >= 1, got -1"),
    (["--episodes", "0"], "--episodes: expected an integer >= 1, got 0"),
    (["--period", "0"], "--period: expected an integer >= 1, got 0"),
    (["--period", "-2"], "--period: expected an integer >= 1, got -2"),
    (["--horizon", "-1"], "--horizon: expected an episode length in seconds >= 0"),
    (["--eval-seed", "-1"], "--eval-seed: expected a seed"),
    (["--policy", "pettm"], "--policy: expected petm, petm:<preset>, fixed, always, never, burst, burst:<K>, dynamic, dynamic:<preset>, or a training run folder"),
    (["--policy", "petm:nope"], "--policy: unknown preset 'nope'; expected one of petic, petic-delay, certified"),
    (["--json", "/proc/x/y.json"], "--json: cannot create the folder /proc/x"),
])
def test_evaluate_argument_errors(capsys, argv, text):
    from petic_env.cli import main

    assert main(["evaluate", *argv]) == 2
    err = capsys.readouterr().err
    assert text in err and err.count("\n") == 1, err


def test_csv_damage_is_detected_moved_aside_and_repaired(tmp_path, capsys):
    seeds = [10, 11]
    csv_path = tmp_path / "episodes.csv"
    m = {k: np.array([1.5, 2.5]) for k in METRICS}
    compare.write_episodes(csv_path, {"a": compare.metric_rows("a", "fam", "agent_trigger", seeds, m),
                                      "b": compare.metric_rows("b", "fam", "agent_trigger", seeds, m)})
    good = csv_path.read_text()
    assert compare.read_episodes(csv_path, seeds) == (compare.read_episodes(csv_path, seeds)[0], [])
    cases = {"truncated": good[:-7], "empty": "", "no header": good.split("\n", 1)[1],
             "garbage row": good + "a,fam,agent_trigger,12,x\n", "binary": good[:40] + "\udcff",
             "other seeds": good.replace(",11,", ",13,")}
    for label, text in cases.items():
        csv_path.write_bytes(text.encode("utf-8", "surrogateescape"))
        blocks = compare.repair_episodes(csv_path, seeds)
        err = capsys.readouterr().err
        assert "was damaged" in err, label
        assert "damaged" in str(sorted(p.name for p in tmp_path.iterdir())), label
        # the rewritten file is sound and holds exactly the whole blocks
        again, problems = compare.read_episodes(csv_path, seeds)
        assert problems == [] and again == blocks, label
        for p in tmp_path.glob("episodes.csv.damaged*"):
            p.unlink()
    assert set(compare.repair_episodes(csv_path, seeds)) <= {"a", "b"}
    csv_path.write_text(good)
    assert set(compare.repair_episodes(csv_path, seeds)) == {"a", "b"} and capsys.readouterr().err == ""
    # another episode count: not damage, the block is just evaluated again
    assert compare.repair_episodes(csv_path, [10, 11, 12]) == {} and capsys.readouterr().err == ""


def test_compare_quick_smoke_every_column_rliable_and_docs(tmp_path):
    """``--quick`` (budgets cut further here): free and safe learned policies, both ways of acting, every new
    column, rliable's aggregation over the two seeds, the figures and the results page."""
    out, docs = tmp_path / "quick", tmp_path / "docs"
    argv = ["--quick", "--total-timesteps", "256", "--num-envs", "2", "--eval-episodes", "6",
            "--controller", "certified-delay", "--horizon", "0.45", "--no-progress", "--out", str(out),
            "--docs", str(docs)]
    assert compare.main(argv) == 0
    table = compare.read_table(out / "episodes.csv")
    learned = {n for n, t in table.items() if t["train_seed"] >= 0}
    assert learned == {f"ppo_agent_trigger{s}_s{k} ({m})" for s in ("", "_safe") for k in (1, 2)
                       for m in ("sampled", "mode")}
    fams = {t["family"] for t in table.values()}
    assert {"PETM margin line", "PETM certified-delay sweep", "fixed period", "no control", "PPO agent_trigger safe"} <= fams
    for name, t in table.items():
        assert set(METRICS) <= set(t)
        assert np.all(np.isin(t["converged"], (0.0, 1.0)))
        assert np.all(np.isfinite(t["decay_rate"]) | (t["diverged"] > 0))
        assert np.all((t["bound_violation"] >= 0) & (t["bound_violation"] <= 1))
        if "safe" in t["family"] or t["family"] == "PETM margin line":
            assert np.all(np.isfinite(t["certified_rate"])), name  # the shield certifies whatever the policy does
    summary = (out / "summary.md").read_text()
    assert "IQM score" in summary and "P(X > Y)" in summary and "## Aims" in summary
    page = (docs / "results-headline.md").read_text()
    assert "petic compare --quick" in page and "Wall time" in page
    for f in ("pareto.png", "learning_curves.png", "event_raster.png", "rliable_aggregate.png",
              "performance_profiles.png", "probability_of_improvement.png"):
        assert (docs / "figures" / "results" / f).stat().st_size > 0, f
    assert json.loads((out / "timing.json").read_text())["total_seconds"] > 0
    for run in learned:
        curve = np.loadtxt(out / "runs" / run.rsplit(" (", 1)[0] / "learning_curve.csv", delimiter=",", skiprows=1,
                           ndmin=2)
        assert curve.shape[1] == 3 and np.all(np.diff(curve[:, 0]) >= 0)


def test_resume_with_other_arguments_is_refused(tmp_path):
    """A comparison resumed with arguments that change its numbers would mix two configurations' rows."""
    import json as _json

    a = parse(compare.Args, ["--out", str(tmp_path), "--eps", "1e-6", "--jobs", "1"])
    compare.check_same_arguments(a, tmp_path)  # nothing to resume: fine
    (tmp_path / "compare.json").write_text(_json.dumps({k: getattr(a, k) for k in a.__dataclass_fields__},
                                                       default=list))
    compare.check_same_arguments(a, tmp_path)
    # what does not change the numbers may change
    compare.check_same_arguments(parse(compare.Args, ["--out", str(tmp_path), "--jobs", "2", "--no-progress",
                                                      "--bootstrap-reps", "10"]), tmp_path)
    with pytest.raises(ConfigError, match="--eps: differs.*eps"):
        compare.check_same_arguments(parse(compare.Args, ["--out", str(tmp_path), "--eps", "1e-4"]), tmp_path)
    with pytest.raises(ConfigError, match="seeds, psi2_sweep"):
        compare.check_same_arguments(parse(compare.Args, ["--out", str(tmp_path), "--seeds", "1",
                                                          "--psi2-sweep", "1.0"]), tmp_path)
    # a field absent from an older compare.json counts as its default
    old = _json.loads((tmp_path / "compare.json").read_text())
    del old["gamma"]
    (tmp_path / "compare.json").write_text(_json.dumps(old))
    compare.check_same_arguments(a, tmp_path)
    (tmp_path / "compare.json").write_text("{not json")
    with pytest.raises(ConfigError, match="damaged"):
        compare.check_same_arguments(a, tmp_path)


# ---------------------------------------------------------------------- output folders: locks and write errors
from tests.test_safeio import one_line, tree  # noqa: E402

QUICK = ["--quick", "--total-timesteps", "256", "--num-envs", "2", "--eval-episodes", "2", "--controller",
         "certified-delay", "--horizon", "0.45", "--no-progress"]


@pytest.fixture()
def no_training(monkeypatch):
    """A refused command must stop before training or evaluating anything: either fails the test at once."""
    def computed(*_a, **_k):  # noqa: ANN002, ANN003, ANN202
        pytest.fail("the command trained or evaluated although it should have been refused")

    monkeypatch.setattr(compare, "train_all", computed)
    monkeypatch.setattr(compare, "_eval_job", computed)
    monkeypatch.setattr(ppo, "learn_with_checkpoints", computed)
    monkeypatch.setattr(ppo_shared, "learn_with_checkpoints", computed)


@pytest.fixture()
def full_disk(monkeypatch):
    """``fill(folder)``: from now on every atomic write under ``folder`` fails with ENOSPC (the rename of its
    temporary, as on a full disk); writes elsewhere go on."""
    import errno
    import os

    real = os.replace

    def fill(folder):  # noqa: ANN001, ANN202
        def replace(src, dst, *a, **k):  # noqa: ANN001, ANN002, ANN003, ANN202
            if os.path.abspath(dst).startswith(str(folder) + os.sep):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(src))
            return real(src, dst, *a, **k)

        monkeypatch.setattr(os, "replace", replace)

    return fill


def test_compare_out_in_use_by_another_run_is_refused(tmp_path, capsys, other_run_holds, no_training):
    out = tmp_path / "cmp"
    pid = other_run_holds(out)
    (out / "summary.md").write_text("the other run's table")
    before = tree(out)
    assert compare.main([*QUICK, "--out", str(out)]) == 2
    line = one_line(capsys.readouterr().err)
    assert line == (f"petic compare: error: --out: {out} is in use by another petic run (pid {pid}); wait for it to "
                    "finish or choose another folder"), line
    assert tree(out) == before  # nothing written, no runs/ or figures/, the other run's lock file untouched


def test_compare_write_error_is_one_line_and_leaves_nothing(tmp_path, capsys, full_disk, no_training):
    out = tmp_path / "new" / "cmp"
    full_disk(tmp_path)
    assert compare.main([*QUICK, "--out", str(out)]) == 2
    line = one_line(capsys.readouterr().err)
    assert line == f"petic compare: error: --out: cannot write {out / 'compare.json'}: No space left on device", line
    assert list(tmp_path.iterdir()) == []  # new/, cmp/, runs/ and the lock file it created are removed again
    # into a folder that exists: what was there stays, and no temporary is left
    out.mkdir(parents=True)
    (out / "summary.md").write_text("an earlier table")
    assert compare.main([*QUICK, "--out", str(out)]) == 2
    assert one_line(capsys.readouterr().err).endswith(f"cannot write {out / 'compare.json'}: No space left on device")
    assert {k: v for k, v in tree(out).items() if k != ".petic.lock"} == {"summary.md": b"an earlier table"}


@pytest.mark.parametrize("script", [ppo, ppo_shared])
def test_training_run_folder_in_use_by_another_run_is_refused(tmp_path, capsys, other_run_holds, no_training,
                                                              script):
    run = tmp_path / "runs" / "r"
    pid = other_run_holds(run)
    (run / "run.json").write_text('{"the other run": 1}')
    before = tree(run)
    argv = ["--view", "trigger", "--total-timesteps", "64", "--num-envs", "2", "--n-steps", "32",
            "--run-dir", str(tmp_path / "runs"), "--run-name", "r", *TINY]
    if script is ppo_shared:
        argv = [a for a in argv if a not in ("--view", "trigger")]
    assert script.main(argv) == 2
    line = one_line(capsys.readouterr().err)
    prog = script.__name__
    assert line == (f"python -m {prog}: error: --run-dir: {run} is in use by another petic run (pid {pid}); wait for "
                    "it to finish or choose another folder"), line
    assert tree(run) == before  # no run.json rewritten, no checkpoints/, no tb/


# ---------------------------------------------------------------------- --task (issue 23: the task suite)
def test_task_argument_trains_on_the_task_and_names_the_run(tmp_path):
    """``--task NAME`` builds the task's env (the options given replacing the task's), names the run after the
    task and records ``task`` in ``run.json``, so the run is evaluated on its own task."""
    from petic_env.envs import PeticGymEnv
    from train.common import run_env_kwargs

    argv = ["--task", "fleet-8", "--view", "agent_trigger", "--total-timesteps", "64", "--num-envs", "2",
            "--n-steps", "16", "--horizon", "0.45", "--no-progress", "--run-dir", str(tmp_path), "--seed", "2"]
    assert ppo.main(argv) == 0
    run = tmp_path / "ppo_agent_trigger_fleet-8_s2"
    assert (run / "model.zip").exists()
    info = json.loads((run / "run.json").read_text())
    assert info["num_agents"] == 8 and info["args"]["task"] == "fleet-8"
    kw = run_env_kwargs(run)
    assert kw["task"] == "fleet-8" and "scenario" not in kw and kw["horizon"] == 0.45
    env = PeticGymEnv("agent_trigger", **kw)
    obs, _ = env.reset(seed=0)
    pol = load_policy(run)
    assert pol.compute_action(obs[None]).shape == (1, 8)
    # without --task: today's behaviour (the scenario's stem in the run name, no task in run.json)
    a = parse(ppo.Args, ["--horizon", "0.45"])
    assert a.task == "" and "task" not in ppo.env_kwargs(a) and ppo.env_kwargs(a)["scenario"] == "uav_ugv"
    assert ppo.run_label(a) == "uav_ugv"
    b = parse(ppo_shared.Args, ["--task", "paper-delay"])
    assert ppo_shared.env_kwargs(b)["task"] == "paper-delay" and "scenario" not in ppo_shared.env_kwargs(b)


@pytest.mark.parametrize("script", [ppo, ppo_shared])
@pytest.mark.parametrize("argv, text", [
    (["--task", "fleet-33"], "--task: unknown task 'fleet-33' (did you mean 'fleet-32'?); expected one of paper,"),
    (["--task", "fleet-8", "--scenario", "my.yaml"],
     "--scenario: --task fleet-8 is its own scenario; pass either --task or --scenario, got --scenario my.yaml"),
])
def test_task_argument_errors_before_any_folder(tmp_path, capsys, script, argv, text):
    assert script.main([*argv, "--run-dir", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err
    assert text in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_shared_policy_baseline_trains_on_fleet_128(tmp_path):
    """The shared-policy baseline (one network over every follower) runs unchanged at N = 128: a few hundred
    agent-steps on task fleet-128 (one env of 128 follower slots), then the policy acts for all 128 agents."""
    argv = ["--task", "fleet-128", "--total-timesteps", "512", "--num-envs", "1", "--n-steps", "2",
            "--horizon", "0.45", "--no-progress", "--run-dir", str(tmp_path)]
    assert ppo_shared.main(argv) == 0
    run = tmp_path / "ppo_shared_trigger_fleet-128_s1"
    from stable_baselines3 import PPO

    assert PPO.load(run / "model.zip").num_timesteps >= 512
    info = json.loads((run / "run.json").read_text())
    assert info["num_agents"] == 128 and info["env_kwargs"]["task"] == "fleet-128"
    pol = load_policy(run)
    obs = {f"a{i}": np.zeros(info["obs_dim"], np.float32) for i in range(128)}
    act = pol.compute_action(obs)
    assert set(act) == set(obs) and all(a in (0, 1) for a in act.values())
