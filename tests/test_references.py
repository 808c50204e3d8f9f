"""The reference policies per task (``train/references.py``) and the burst and explicit-threshold PETMs."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from gymnasium.utils import seeding

import petic_env as pe
from agents import BurstPolicy, MixedPETMPolicy, PETMPolicy, ScheduledPETMPolicy, make_reference_policy
from petic_env.envs.core import PeticCore
from petic_env.envs.gym_view import actions_to_matrix, view_config
from petic_env.errors import ConfigError
from petic_env.tasks import FAMILIES, TASKS
from train import references as refs
from train.args import parse
from train.evaluation import METRICS, evaluate_policy


def _core(kwargs, view, seeds):
    cfg = view_config(view, kwargs)
    core = PeticCore(cfg, num_envs=len(seeds))
    core.reset(np.ones(len(seeds), dtype=bool), [seeding.np_random(s)[0] for s in seeds])
    return cfg, core


def _stand_in():
    from petic_env.scenarios.generated import generated_scenario

    return {"scenario": generated_scenario(8), "controller": "bench"}


# ---------------------------------------------------------------------- burst and PETM policies
@pytest.mark.parametrize("kwargs", [{"task": "paper"}, "stand-in"], ids=["paper", "generated-8"])
@pytest.mark.parametrize("k", [1, 3])
def test_burst_fires_all_at_first_k_instants_then_equals_petm(kwargs, k):
    kwargs = _stand_in() if kwargs == "stand-in" else kwargs
    view, seeds = "agent_trigger", [5, 6, 7]
    cfg, core = _core(kwargs, view, seeds)
    env = pe.envs.PeticGymEnv(view, **kwargs)
    burst, petm = make_reference_policy(f"burst:{k}", env), make_reference_policy("petm", env)
    assert isinstance(burst, BurstPolicy) and burst.k == k
    E, N, delta = len(seeds), core.N, cfg.resolved.sampling_period
    petm_fired_after = 0
    for step in range(1, k + 25):
        state = core.global_state()
        assert np.allclose(core.loop.t, step * delta)           # the step-th sampling instant
        a, b = burst.compute_action(state), petm.compute_action(state)
        if step <= k:
            np.testing.assert_array_equal(a, np.ones((E, N)))
        else:
            np.testing.assert_array_equal(a, b)
            petm_fired_after += int(b.sum())
        core.step(core.check_action(actions_to_matrix(view, a, E, N)))
    assert petm_fired_after > 0  # the comparison after the burst is not vacuous


def test_burst_with_dict_observations_and_time():
    env = pe.parallel_env(task="paper")
    b1, b2 = make_reference_policy("burst", env), make_reference_policy("burst:2", env)
    petm = make_reference_policy("petm", env)
    obs, _ = env.reset(seed=1)
    assert set(b1.compute_action(obs).values()) == {1}  # instant 1: every agent is pending, since = t
    obs, *_ = env.step(b1.compute_action(obs))
    assert b1.compute_action(obs) == petm.compute_action(obs)  # k = 1 needs no time once every agent fired
    with pytest.raises(ConfigError, match="^t: "):
        b2.compute_action(obs)
    assert set(b2.compute_action(obs, t=env.core.loop.t[0]).values()) == {1}


def test_petm_with_explicit_thresholds_and_offset():
    env = pe.envs.PeticGymEnv("agent_trigger", task="paper")
    pol = make_reference_policy("petm", env, psi=2.0, psi1=1.5)
    assert isinstance(pol, PETMPolicy) and (pol.psi1, pol.psi2) == (1.5, 2.0)
    assert make_reference_policy("petm", env, offset=0.0).psi2 == env.config.resolved.trigger_threshold
    mixed = make_reference_policy("petm", env, psi=1.001, offset=1e-3)
    assert isinstance(mixed, MixedPETMPolicy) and not isinstance(mixed, PETMPolicy)  # not certified
    zero = dataclasses.replace(mixed, offset=0.0)
    same = make_reference_policy("petm", env, psi=1.001)
    cfg, core = _core({"task": "paper"}, "agent_trigger", [0, 1])
    fired_petm = fired_mixed = 0
    for _ in range(60):
        state = core.global_state()
        x = np.asarray(state, dtype=np.float64)
        rows = x[:, :-1].reshape(2, core.N, -1)
        # W from the float32 observations equals the env's W to float32 rounding (2^-24 per entry, squared)
        np.testing.assert_allclose(mixed.W(rows, core.loop.t), core.W(), rtol=1e-6)
        a0, am, ap = zero.compute_action(state), mixed.compute_action(state), same.compute_action(state)
        np.testing.assert_array_equal(a0, ap)       # offset 0: the PETM's decisions
        assert np.all(am <= ap)                     # an offset only removes events
        fired_petm += int(ap.sum())
        fired_mixed += int(am.sum())
        core.step(core.check_action(actions_to_matrix("agent_trigger", ap, 2, core.N)))
    assert fired_mixed < fired_petm


def test_policy_arguments_are_checked():
    env = pe.envs.PeticGymEnv("trigger", task="paper")
    for name, kw, fld in [("burst:0", {}, "policy"), ("burst:x", {}, "policy"), ("fixed:2", {}, "policy"),
                          ("petm", {"psi": 0.5}, "psi"), ("petm", {"psi1": 0.9}, "psi1"),
                          ("petm", {"offset": -1.0}, "offset"), ("fixed", {"psi": 2.0}, "psi"),
                          ("petm", {"k": 2}, "k"), ("burst:2", {"k": 3}, "k"), ("always", {"k": 1}, "k")]:
        with pytest.raises(ConfigError, match=f"^{fld}: "):
            make_reference_policy(name, env, **kw)


# ---------------------------------------------------------------------- the harness
def test_run_episodes_agrees_with_evaluate_policy():
    kw, seeds = {"task": "paper"}, [3, 4]
    pol = make_reference_policy("petm", pe.envs.PeticGymEnv("trigger", **kw), psi=2.0)
    ours, theirs = refs.run_episodes(pol, "trigger", kw, seeds), evaluate_policy(pol, "trigger", kw, seeds)
    for m in METRICS:
        if m in ("bound_violation", "certified_rate"):
            continue
        # the whole integral is the sum of its two halves: equal up to float64 rounding of one addition
        np.testing.assert_allclose(ours[m], theirs[m], rtol=1e-12, err_msg=m, equal_nan=True)
    late = ours["sq_integral_late"]
    assert np.all((late > 0) & (late < ours["sq_integral"]))
    assert ours["steps"] == len(seeds) * 555 and ours["wall_s"] > 0


def test_summary_keeps_the_interval_of_tiny_values():
    tiny = refs.summary([3e-168, 2e-168, 4e-168])      # squares below the smallest double
    plain = refs.summary([3.0, 2.0, 4.0])
    assert tiny["n"] == plain["n"] == 3
    assert math.isclose(tiny["mean"] / 1e-168, plain["mean"], rel_tol=1e-12)
    assert math.isclose(tiny["ci95"] / 1e-168, plain["ci95"], rel_tol=1e-12)


def test_seeds_disjoint_and_from_the_family():
    args = refs.Args(tasks=",".join(TASKS), tune_episodes=50, eval_episodes=40, seed=3)
    seeds = refs.task_seeds(args)
    for task, split in seeds.items():
        fam = FAMILIES[TASKS[task].family]
        train, test = split["train"], split["test"]
        assert len(train) == 50 and len(test) == 40 and not set(train) & set(test)
        assert all(fam.train_seeds[0] <= s < fam.train_seeds[1] for s in train)
        assert all(fam.test_seeds[0] <= s < fam.test_seeds[1] for s in test)
        assert train[0] == fam.train_seeds[0] + 3 and test[0] == fam.test_seeds[0] + 3
    size = FAMILIES["paper"].test_seeds[1] - FAMILIES["paper"].test_seeds[0]
    with pytest.raises(ConfigError, match="^eval_episodes: "):
        refs.split_seeds("paper", "test", size, offset=1)


def test_candidates_search_the_offset_only_with_persistent_excitation(monkeypatch):
    args = refs.Args(tasks="paper", psi_grid=(1.5, 2.0), eps_grid=(0.0, 0.1))
    plain = refs.candidates("paper", args)
    assert [c.psi for c in plain] == [1.001, 1.5, 2.0] and {c.offset for c in plain} == {0.0}  # + the preset's
    monkeypatch.setattr(refs, "persistent_excitation", lambda task: True)
    mixed = refs.candidates("paper", args)
    assert len(mixed) == 6 and {c.eps_rel for c in mixed} == {0.0, 0.1}
    w0 = refs.initial_W(view_config("trigger", {"task": "paper"}))
    assert all(math.isclose(c.offset, c.eps_rel * w0) for c in mixed) and w0 > 0


# ---------------------------------------------------------------------- the command
@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("references")
    argv = ["--quick", "--tasks", "paper", "--out", str(out), "--no-progress"]
    assert refs.main(argv) == 0
    return out, argv


def _rows(out):
    return [json.loads(line) for line in (out / "references.jsonl").read_text().splitlines()]


def test_smoke_run_writes_the_three_files(quick_run):
    out, _ = quick_run
    rows = _rows(out)
    ev = [r for r in rows if r["kind"] == "eval"]
    q = refs.QUICK
    preset_psi = view_config("trigger", {"task": "paper"}).resolved.trigger_threshold
    assert len([r for r in rows if r["kind"] == "tune" and r["policy"] == "petm"]) == len(set(q["psi_grid"])
                                                                                      | {preset_psi})
    lambdas = refs.Args().lambdas
    expect = {("petm-tuned", f"lambda={lam:g}") for lam in lambdas} | {("petm-certified", "preset")} \
        | {("dynamic-tuned", f"lambda={lam:g}") for lam in lambdas} \
        | {(a, f"lambda={lam:g}") for a in ("petm-async", "petm-typed", "petm-scheduled") for lam in lambdas} \
        | {("burst", f"k={k}") for k in q["bursts"]} | {("fixed", f"period={p}") for p in q["periods"]} \
        | {("always", ""), ("never", "")} \
        | {("petm-sweep", f"psi={p:g}") for p in set(q["psi_grid"]) | {preset_psi}}  # paper: epsilon = 0 only
    expect |= {("petm-scheduled-sweep", r["setting"]) for r in ev if r["policy"] == "petm-scheduled-sweep"}
    assert {(r["policy"], r["setting"]) for r in ev} == expect
    sweep = {r["params"]["psi"]: r for r in ev if r["policy"] == "petm-sweep"}
    for r in ev:  # a tuned PETM is a point of the sweep: the same policy on the same episodes, the same numbers
        if r["policy"] == "petm-tuned":
            assert r["messages_per_follower_per_s"] == sweep[r["params"]["psi"]]["messages_per_follower_per_s"]
    for r in ev:
        assert r["episodes"] == q["eval_episodes"] and r["steps_per_s"] > 0
        assert r["seeds"][0] == FAMILIES["paper"].test_seeds[0]
    always = next(r for r in ev if r["policy"] == "always")
    assert always["messages_per_follower_per_s"]["ci95"] == 0.0  # the same messages in every episode
    table = (out / "tasks_table.md").read_text()
    n_sweep = sum(r["policy"] in ("petm-sweep", "petm-scheduled-sweep") for r in ev)  # in references.csv only
    assert table.count("\n| paper |") == len(ev) - n_sweep and "| paper | dynamic-tuned | lambda=0.01 |" in table
    assert "| petm-sweep |" not in table
    csv_lines = (out / "references.csv").read_text().splitlines()
    assert len(csv_lines) == 1 + len(ev) and csv_lines[0].startswith("task,policy,setting")


def test_tuning_picks_the_smallest_J_on_the_train_seeds(quick_run):
    """The oracle: every candidate's J computed directly (train.evaluation.evaluate_policy), the argmin."""
    out, _ = quick_run
    args = refs.Args(quick=True, tasks="paper")
    seeds = refs.split_seeds("paper", "train", args.tune_episodes, args.seed)
    env = pe.envs.PeticGymEnv("trigger", task="paper")
    cands = refs.candidates("paper", args)
    metrics = [evaluate_policy(make_reference_policy("petm", env, psi=c.psi), "trigger", {"task": "paper"}, seeds)
               for c in cands]
    rows = {(r["policy"], r["setting"]): r for r in _rows(out) if r["kind"] == "eval"}
    for lam in args.lambdas:
        N = env.unwrapped.config.scenario.num_followers
        J = np.array([np.mean(m["sq_integral"] + lam * m["messages"] / N) for m in metrics])
        best = int(np.argmin(J))
        row = rows[("petm-tuned", f"lambda={lam:g}")]
        assert row["params"]["psi"] == cands[best].psi
        # the same episodes: the same J up to the rounding of the two-part integral
        assert math.isclose(row["params"]["J_train"]["mean"], J[best], rel_tol=1e-12)


def _check_dynamic_rows(out, task, args):
    """The dynamic rows of ``task`` in ``out``: theta/theta_min in --theta-grid on every distinct tuned PETM, plus
    theta = inf (the tuned PETM's own row, first); never worse than the PETM on the train seeds; theta = inf
    evaluates as the PETM (its episodes shared). Returns the chosen theta/theta_min per lambda."""
    rows = [r for r in _rows(out) if r["task"] == task]
    ev = {(r["policy"], r["setting"]): r for r in rows if r["kind"] == "eval"}
    dyn_tune = [r for r in rows if r["kind"] == "tune" and r["policy"] == "dynamic"]
    petms = {(ev[("petm-tuned", f"lambda={lam:g}")]["params"]["psi"],
              ev[("petm-tuned", f"lambda={lam:g}")]["params"]["offset"]) for lam in args.lambdas}
    assert len(dyn_tune) == len(petms) * len(args.theta_grid)
    assert {(r["psi"], r["offset"]) for r in dyn_tune} == petms
    assert {r["theta_rel"] for r in dyn_tune} == set(args.theta_grid)
    unit = refs.theta_min(task, args)
    for r in dyn_tune:
        assert math.isclose(r["theta"], r["theta_rel"] * unit) and r["setting"].endswith(f",theta={r['theta_rel']:g}")
    chosen = {}
    for lam in args.lambdas:
        p, d = ev[("petm-tuned", f"lambda={lam:g}")], ev[("dynamic-tuned", f"lambda={lam:g}")]
        assert (d["params"]["psi"], d["params"]["offset"]) == (p["params"]["psi"], p["params"]["offset"])
        assert d["params"]["J_train"]["mean"] <= p["params"]["J_train"]["mean"]
        assert d["params"]["candidates"] == 1 + len(args.theta_grid)
        chosen[lam] = d["params"]["theta_rel"]
        if math.isinf(chosen[lam]):
            assert d["name"] == "petm" and d["sq_integral"] == p["sq_integral"]
            continue
        assert d["name"] == "dynamic" and chosen[lam] in args.theta_grid
        # its J_train is its tuning row's, on the PETM's train episodes
        t = next(r for r in dyn_tune if (r["psi"], r["offset"], r["theta_rel"]) == (
            d["params"]["psi"], d["params"]["offset"], chosen[lam]))
        assert t["seeds"] == next(r for r in rows if r["kind"] == "tune" and r["policy"] == "petm")["seeds"]
        J = np.mean(np.asarray(t["per_episode"]["sq_integral"]) + lam * np.asarray(t["per_episode"]["messages"])
                    / t["num_agents"])
        assert math.isclose(d["params"]["J_train"]["mean"], J, rel_tol=1e-12)
        # the evaluated policy is that dynamic trigger on the test seeds
        pol = refs.make_policy("dynamic", task, args, **dict((k, d["params"][k]) for k in ("psi", "offset", "theta")))
        seeds = refs.split_seeds(task, "test", args.eval_episodes, args.seed)
        m = evaluate_policy(pol, args.view, refs.env_kwargs(task, args), seeds)
        assert math.isclose(d["sq_integral"]["mean"], float(np.mean(m["sq_integral"])), rel_tol=1e-9)
    assert "theta_rel" in (out / "references.csv").read_text().splitlines()[0].split(",")
    return chosen


def test_dynamic_trigger_is_tuned_on_each_tuned_petm(quick_run, tmp_path):
    out, _ = quick_run
    _check_dynamic_rows(out, "paper", refs.Args(quick=True, tasks="paper"))
    # fleet-8 at lambda = 0.1: a finite theta wins on these train seeds (the dynamic row is a policy of its own)
    argv = ["--quick", "--tasks", "fleet-8", "--lambdas", "0.1", "--bursts", "1", "--periods", "2",
            "--out", str(tmp_path), "--no-progress"]
    assert refs.main(argv) == 0
    chosen = _check_dynamic_rows(tmp_path, "fleet-8", parse(refs.Args, argv))
    assert math.isfinite(chosen[0.1])


def test_rerun_resumes_and_skips_done_rows(quick_run, monkeypatch, capsys):
    out, argv = quick_run
    table = (out / "tasks_table.md").read_text()
    rows = _rows(out)
    calls = []
    real = refs.run_episodes
    monkeypatch.setattr(refs, "run_episodes", lambda *a, **k: calls.append(a) or real(*a, **k))
    assert refs.main(argv) == 0
    assert calls == [] and (out / "tasks_table.md").read_text() == table  # nothing redone
    # a folder of a run before --theta-grid existed: its args file lacks the field, the run is accepted
    args_file = out / "references_args.json"
    recorded = json.loads(args_file.read_text())
    args_file.write_text(json.dumps({k: v for k, v in recorded.items() if k != "theta_grid"}))
    assert refs.main(argv) == 0 and calls == [] and json.loads(args_file.read_text()) == recorded
    # drop two rows (as a kill before they were written would): only they are redone, with the same numbers
    dropped = [r for r in rows if (r["policy"], r["setting"]) in {("fixed", "period=2"), ("never", "")}]
    keep = [r for r in rows if r not in dropped]
    (out / "references.jsonl").write_text("".join(json.dumps(r) + "\n" for r in keep) + '{"kind": "ev')
    assert refs.main(argv) == 0
    assert len(calls) == 2 and "dropped" in capsys.readouterr().err  # the cut line is reported
    redone = {(r["policy"], r["setting"]): r for r in _rows(out)}
    for r in dropped:
        new = redone[(r["policy"], r["setting"])]
        for m in ("messages_per_follower_per_s", "sq_integral", "sq_integral_late"):
            assert new[m]["mean"] == r[m]["mean"]  # seeded: the same episodes
    assert refs.main([*argv, "--eval-episodes", "9"]) == 2
    assert "--eval-episodes" in capsys.readouterr().err


def test_bad_arguments_name_the_field(capsys):
    for argv, fld in [(["--tasks", "fleet-9"], "--tasks"), (["--tasks", "paper,paper"], "--tasks"),
                      (["--view", "gain"], "--view"), (["--psi-grid", "0.5"], "--psi-grid"),
                      (["--eps-grid", "-1"], "--eps-grid"), (["--lambdas", "-0.1"], "--lambdas"),
                      (["--periods", "0"], "--periods"), (["--bursts", "1", "1"], "--bursts"),
                      (["--theta-grid", "0.5"], "--theta-grid"), (["--theta-grid", "2", "2"], "--theta-grid"),
                      (["--tune-episodes", "0"], "--tune-episodes"), (["--eval-episodes", "0"], "--eval-episodes"),
                      (["--seed", "-1"], "--seed"), (["--horizon", "-1"], "--horizon"), (["--eps", "0"], "--eps")]:
        with pytest.raises(ConfigError) as info:
            parse(refs.Args, argv)
        assert info.value.field == fld, argv
    assert refs.main(["--tasks", "nope", "--no-progress"]) == 2
    assert "petic references: error: --tasks: unknown task 'nope'" in capsys.readouterr().err


# ---------------------------------------------------------------------- asynchronous PETMs (threshold view)
def test_petm_takes_one_threshold_per_follower():
    """psi as a sequence: follower i fires iff its ratio exceeds its own psi_i; the threshold view returns them."""
    env = pe.envs.PeticGymEnv("agent_trigger", task="paper")
    pol = make_reference_policy("petm", env, psi=(1.1, 1.1, 2.0, 2.0))
    assert isinstance(pol, PETMPolicy) and pol.psi2 == (1.1, 1.1, 2.0, 2.0)
    from petic_env.laws.reward import observation_layout

    lay = observation_layout(env.unwrapped.config.scenario.virtual_dim)
    rows = np.zeros((3, 4, pol.obs_dim))
    rows[..., lay["ratio"].start] = [[1.5, 1.5, 1.5, 1.5], [1.05, 3.0, 3.0, 1.05], [2.5, 2.5, 2.5, 2.5]]
    np.testing.assert_array_equal(pol.act_rows(rows), [[1, 1, 0, 0], [0, 1, 1, 0], [1, 1, 1, 1]])
    th = make_reference_policy("petm", pe.envs.PeticGymEnv("threshold", task="paper"), psi=[1.2, 1.3, 1.4, 1.5])
    np.testing.assert_array_equal(th.act_rows(rows), np.broadcast_to([1.2, 1.3, 1.4, 1.5], (3, 4)))
    for bad, field in (([1.1, 0.9, 2.0, 2.0], "psi[1]"), ([1.1, 2.0], "psi")):
        with pytest.raises(ConfigError) as err:
            make_reference_policy("petm", env, psi=bad)
        assert err.value.field == field


@pytest.mark.parametrize("task", ["paper", "noisy"])
def test_threshold_view_with_constant_thresholds_is_the_petm(task):
    """The oracle of petm-async: a constant psi in the threshold view fires exactly as the PETM of the trigger
    view (the same W, reference and mixed offset of the task), episode by episode."""
    seeds = refs.split_seeds(task, "test", 3)
    psi = 1.2
    trig = refs.run_episodes(make_reference_policy("petm", pe.envs.PeticGymEnv("trigger", task=task), psi=psi),
                             "trigger", {"task": task}, seeds)
    th_env = pe.envs.PeticGymEnv("threshold", task=task)
    th = refs.run_episodes(make_reference_policy("petm", th_env, psi=[psi] * th_env.unwrapped.config.scenario.num_followers),
                           "threshold", {"task": task}, seeds)
    for m in ("messages", "sq_integral"):
        np.testing.assert_array_equal(th[m], trig[m])


def test_typed_thresholds_are_a_coordinate_search_from_the_uniform_one(quick_run):
    """petm-typed starts at petm-async's psi and keeps a change only if it lowers J on the train seeds: its J is at
    most petm-async's at every lambda, each candidate it reports was run, and the uniform rows are async's grid."""
    out, _ = quick_run
    rows = {(r["kind"], r["policy"], r["setting"]): r for r in _rows(out)}
    args = refs.Args(quick=True, tasks="paper")
    grid = refs.threshold_grid("paper", args)
    assert grid[0] == 1.0 and grid[-1] == 2.0 and all(1.0 <= g <= 2.0 for g in grid)
    uniform = [r for (k, p, _), r in rows.items() if k == "tune" and p == "petm-typed" and len(set(r["types"].values())) == 1]
    assert sorted(r["types"]["uav"] for r in uniform) == list(grid)
    for lam in args.lambdas:
        a = rows[("eval", "petm-async", f"lambda={lam:g}")]["params"]
        t = rows[("eval", "petm-typed", f"lambda={lam:g}")]["params"]
        assert t["J_train"]["mean"] <= a["J_train"]["mean"]
        best_uniform = min(uniform, key=lambda r: refs.tune([r], lam)["J_train"]["mean"])
        assert a["J_train"]["mean"] == pytest.approx(refs.tune([best_uniform], lam)["J_train"]["mean"])
        assert ("tune", "petm-typed", ",".join(f"{k}={v:g}" for k, v in t["types"].items())) in rows
        assert t["psi"] == [t["types"][n] for n in refs.agent_types("paper")]


# ---------------------------------------------------------------------- the time-scheduled PETM
@pytest.mark.parametrize("view", ["threshold", "agent_trigger"])
def test_scheduled_petm_is_the_early_petm_until_instant_K_then_the_late_one(view):
    """The scheduled PETM's oracle: at the sampling instants Delta..K Delta it acts as the PETM of psi_early, after
    as the PETM of psi_late (the actions of both PETMs on the same states), in the threshold view (its action is
    psi_i(t)) and a trigger view (its decisions)."""
    kwargs, seeds, K = {"task": "paper"}, [5, 6, 7], 4
    cfg, core = _core(kwargs, view, seeds)
    env = pe.envs.PeticGymEnv(view, **kwargs)
    sched = make_reference_policy("scheduled", env, psi=2.0, psi_early=1.01, switch=K)
    assert isinstance(sched, ScheduledPETMPolicy) and sched.switch == K
    early, late = make_reference_policy("petm", env, psi=1.01), make_reference_policy("petm", env, psi=2.0)
    E, N, delta = len(seeds), core.N, cfg.resolved.sampling_period
    differ = 0
    for step in range(1, K + 30):
        state = core.global_state()
        assert np.allclose(core.loop.t, step * delta)
        a = sched.compute_action(state)
        want = (early if step <= K else late).compute_action(state)
        np.testing.assert_array_equal(a, want)
        differ += int(np.any(early.compute_action(state) != late.compute_action(state)))
        core.step(core.check_action(actions_to_matrix(view, a, E, N)))
    assert differ > K  # the two phases act differently, before and after the switch: the check is not vacuous


def test_scheduled_petm_arguments_are_checked():
    env = pe.envs.PeticGymEnv("threshold", task="paper")
    for kw, field in (({"switch": 0}, "switch"), ({"psi_early": 0.5}, "psi"), ({"k": 2}, "k")):
        with pytest.raises(ConfigError) as err:
            make_reference_policy("scheduled", env, **kw)
        assert err.value.field == field
    for name in ("petm", "burst", "fixed"):
        with pytest.raises(ConfigError) as err:
            make_reference_policy(name, env, switch=3)
        assert err.value.field == "switch"
    with pytest.raises(ConfigError) as err:  # per-agent rows carry no time after every agent's first update
        pol = make_reference_policy("scheduled", env)
        pol.act_rows(np.zeros((4, pol.obs_dim)))
    assert err.value.field == "t"


def test_scheduled_tuning_covers_the_grid_and_is_never_worse_than_async(quick_run):
    """petm-scheduled is the best candidate of the full grid (ordered pairs of distinct thresholds x K) and the
    constant thresholds of petm-async, by J on the train seeds: its J is at most petm-async's, every grid point
    was run once, and its evaluated policy is the tuned candidate's."""
    out, _ = quick_run
    rows = {(r["kind"], r["policy"], r["setting"]): r for r in _rows(out)}
    args = refs.Args(quick=True, tasks="paper")
    grid = refs.threshold_grid("paper", args)
    sched = [r for (k, p, _), r in rows.items() if k == "tune" and p == "petm-scheduled"]
    want = {f"early={a:g},late={b:g},switch={K}" for a in grid for b in grid if a != b for K in args.switch_grid}
    assert {r["setting"] for r in sched} == want
    uniform = [r for (k, p, _), r in rows.items() if k == "tune" and p == "petm-typed" and len(set(r["types"].values())) == 1]
    for lam in args.lambdas:
        a = rows[("eval", "petm-async", f"lambda={lam:g}")]["params"]
        s = rows[("eval", "petm-scheduled", f"lambda={lam:g}")]["params"]
        assert s["J_train"]["mean"] <= a["J_train"]["mean"]
        best = min(uniform + sched, key=lambda r: refs.tune([r], lam)["J_train"]["mean"])
        assert s["J_train"]["mean"] == pytest.approx(refs.tune([best], lam)["J_train"]["mean"])
        assert s["candidates"] == len(uniform) + len(sched)
        if best["policy"] == "petm-scheduled":
            assert (s["psi_early"], s["psi_late"], s["switch"]) == (best["psi_early"], best["psi_late"], best["switch"])
        else:
            assert s["psi_early"] == s["psi_late"] == best["types"]["uav"]


def test_scheduled_sweep_is_the_train_front_of_the_candidates_on_the_test_seeds(quick_run):
    """petm-scheduled-sweep evaluates on the test seeds exactly the scheduled candidates (constant ones included)
    that no other candidate dominates on the train seeds in (error, messages), the error of the task's fronts."""
    from train.fronts import pareto_front

    out, _ = quick_run
    rows = {(r["kind"], r["policy"], r["setting"]): r for r in _rows(out)}
    metric = refs.front_error("paper")
    assert metric == "sq_integral"  # no persistent excitation on the paper's task
    cands = [r for (k, p, _), r in rows.items() if k == "tune" and (
        p == "petm-scheduled" or (p == "petm-typed" and len(set(r["types"].values())) == 1))]
    key = [(r["psi_early"], r["psi"], r["switch"]) if r["policy"] == "petm-scheduled" else
           (r["types"]["uav"], r["types"]["uav"], 1) for r in cands]
    f = pareto_front([r["messages_per_follower_per_s"]["mean"] for r in cands], [r[metric]["mean"] for r in cands])
    want = {key[i] for i in f.index}
    sweep = [r for (k, p, _), r in rows.items() if k == "eval" and p == "petm-scheduled-sweep"]
    got = {(r["params"]["psi_early"], r["params"]["psi_late"], r["params"]["switch"]) for r in sweep}
    assert got == want and len(sweep) == len(want) >= 2
    for r in sweep:  # on the test seeds, as every evaluated row
        assert r["seeds"][0] == FAMILIES["paper"].test_seeds[0] and r["view"] == refs.THRESHOLD_VIEW
