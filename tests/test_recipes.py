"""The recipes of ``docs/architecture.md`` ("How to add ...") are true (issue 22, item 7).

Each recipe there (a trigger rule, a reward term, an action mode, an impulse form) is a worked example: an exact
unified diff against the current sources, in a ```diff block right after an HTML comment
``<!-- recipe: NAME -->``, and the list of files it touches right after ``<!-- recipe-files: NAME -->``. For each
recipe this file

1. copies the ``petic_env`` package to a temporary directory and applies the diff there (``patch -p1``, no fuzz):
   if the sources moved so that it no longer applies, the test fails -- the docs cannot rot -- and the files the
   doc lists must be exactly the files the diff touches;
2. in a subprocess with ``PYTHONPATH`` at the copy, checks that the new variant is in its registry and, on each
   engine that implements it, gives a known answer (a hand-computed case or a defining property);
3. applies only the diff's registering part (the name in the registry and what the configuration's validation
   reads, :data:`REGISTERS`) to a second copy and checks that every engine then refuses the variant with
   :class:`~petic_env.laws.registry.UnimplementedVariant` naming the registry, the variant and the engine; and
   that an engine the full diff leaves alone refuses it the same way.

The repository's sources are never changed. The compiled engines (``fast`` and the compiled env step) compile
afresh in each copy (about 1.5 minutes each here), so their checks, and the torch engine's, are marked ``slow``;
the reference engine and the numpy env step run in the default run for every recipe.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "architecture.md"
RECIPES = ("trigger-rule", "reward-term", "action-mode", "impulse-form")
#: the files of each diff that only register the name (the registry, and what the configuration's validation
#: reads): with only these applied, every engine must refuse the variant
REGISTERS = {"trigger-rule": ("petic_env/laws/trigger.py",),
             "reward-term": ("petic_env/laws/reward.py",),
             "action-mode": ("petic_env/laws/__init__.py",),
             "impulse-form": ("petic_env/laws/impulse.py",)}

pytestmark = pytest.mark.skipif(shutil.which("patch") is None, reason="needs the patch program")


# ---------------------------------------------------------------------- the doc's blocks
def recipe_diff(name: str) -> str:
    """The ```diff block right after ``<!-- recipe: name -->`` in docs/architecture.md."""
    text = DOC.read_text()
    m = re.search(rf"<!-- recipe: {re.escape(name)} -->\s*```diff\n(.*?)^```", text, re.S | re.M)
    assert m, f"docs/architecture.md has no ```diff block after <!-- recipe: {name} -->"
    return m.group(1)


def recipe_files(name: str) -> tuple[int, list[str]]:
    """The count and the files the doc says the recipe touches (the line after ``<!-- recipe-files: name -->``)."""
    text = DOC.read_text()
    m = re.search(rf"<!-- recipe-files: {re.escape(name)} -->\s*\n(.*)", text)
    assert m, f"docs/architecture.md has no file list after <!-- recipe-files: {name} -->"
    line = m.group(1)
    count = re.search(r"\((\d+)\)", line)
    assert count, f"the file list of {name} gives no count '(N)': {line!r}"
    return int(count.group(1)), re.findall(r"`([^`]+)`", line.split("`: ", 1)[-1])  # after "under `petic_env/`: "


def diff_files(diff: str) -> list[str]:
    return re.findall(r"^\+\+\+ b/(\S+)", diff, re.M)


def diff_part(diff: str, files: tuple[str, ...]) -> str:
    """The sections of ``diff`` that patch ``files``."""
    sections = re.split(r"(?m)^(?=--- a/)", diff)
    keep = [s for s in sections if (m := re.search(r"^\+\+\+ b/(\S+)", s, re.M)) and m.group(1) in files]
    assert len(keep) == len(files), f"the diff does not patch all of {files}"
    return "".join(keep)


def patched_copy(dest: Path, diff: str) -> Path:
    """``petic_env`` copied to ``dest`` with ``diff`` applied (no fuzz: a moved context line fails)."""
    shutil.copytree(ROOT / "petic_env", dest / "petic_env", ignore=shutil.ignore_patterns("__pycache__"))
    done = subprocess.run(["patch", "-p1", "--batch", "--forward", "--fuzz=0", "--no-backup-if-mismatch"],
                          cwd=dest, input=diff, capture_output=True, text=True)
    assert done.returncode == 0, ("the recipe's diff in docs/architecture.md no longer applies to the sources:\n"
                                  + done.stdout + done.stderr)
    return dest


def run_check(copy: Path, body: str, timeout: float) -> str:
    """Run :data:`PRELUDE` + ``body`` with ``petic_env`` imported from ``copy``; its output on success."""
    script = copy / "check_recipe.py"
    script.write_text(PRELUDE + textwrap.dedent(body))
    env = {**os.environ, "PYTHONPATH": str(copy), "NUMBA_CACHE_DIR": str(copy / "numba_cache"),
           "RECIPE_ROOT": str(copy)}
    done = subprocess.run([sys.executable, str(script)], cwd=copy, env=env, capture_output=True, text=True,
                          timeout=timeout)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-8000:]
    return done.stdout


PRELUDE = '''
import os
import warnings

import numpy as np

import petic_env as pe
from petic_env import laws
from petic_env.errors import ConfigError
from petic_env.laws import registry

assert pe.__file__.startswith(os.environ["RECIPE_ROOT"]), f"petic_env imported from {pe.__file__}, not the copy"
SC = pe.load_scenario("uav_ugv")
C = SC.controller("certified")
Q = round(C.sampling_period / SC.dt)  # SDE steps per sampling period


def refuses(registry_name, variant, engine, run):
    """``run()`` raises UnimplementedVariant naming the registry, the variant and the engine."""
    try:
        run()
    except registry.UnimplementedVariant as e:
        assert (e.registry, e.variant, e.engine) == (registry_name, variant, engine), (e.registry, e.variant, e.engine)
        assert repr(variant) in str(e) and repr(engine) in str(e), str(e)
        print("refused:", engine, registry_name, variant)
        return
    raise AssertionError(f"engine {engine} ran {registry_name} {variant!r} instead of refusing it")


def sim(engine, controller=C, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # SimulationDiverged: not expected, and not what is checked here
        return pe.simulate(SC, controller, engine=engine, **kw)


def core(backend, n=3, seed=10, **config):
    from petic_env.envs.core import EnvConfig, PeticCore

    c = PeticCore(EnvConfig(backend=backend, **config), num_envs=n)
    c.reset(np.ones(n, bool), [np.random.default_rng(seed + b) for b in range(n)])
    return c


def env_hook(engine, **kw):
    args = dict(scenario=SC, controller=C, trigger="action", scheme="euler", action_mode="trigger",
                reward_mode="integrated", shield=None)
    return lambda: registry.check_env_engine(engine, **{**args, **kw})
'''

# ---------------------------------------------------------------------- the checks, per recipe
#: ``registered``: the copy with only REGISTERS applied; ``python``: the full diff, reference engine / numpy env
#: step (default run); ``compiled``: the full diff, fast / torch / compiled env step (slow)
CHECKS = {
    "trigger-rule": {
        "registered": '''
            assert "absolute" in laws.REGISTRIES["trigger"]
            for engine in ("reference", "fast", "torch"):
                refuses("trigger", "absolute", engine, lambda: sim(engine, trigger="absolute", paths=2, horizon=0.05))
            for engine in ("env-numba", "env-numpy"):
                refuses("trigger", "absolute", engine, env_hook(engine, trigger="absolute"))
        ''',
        "python": '''
            from numba import njit

            from petic_env.laws import trigger as tl

            assert "absolute" in laws.REGISTRIES["trigger"] and "absolute" in tl.SIMULATION_RULES
            code = tl.rule_code("absolute")
            # the law on crafted values: fires exactly where W > epsilon (= 1), whatever psi, W_s and the action
            W = np.array([0.0, 0.5, 1.0, 1.0 + 1e-12, 3.0, np.inf, np.nan])
            want = np.array([False, False, False, True, True, True, False])
            np.testing.assert_array_equal(tl.fires(code, W, 1e-3, 1e9, 1.0, 1.0), want)
            compiled = njit(lambda r, w, psi, ws, a, eps: tl.fires(r, w, psi, ws, a, eps))
            assert [compiled(code, float(w), 1e-3, 1e9, 1.0, 1.0) for w in W] == want.tolist()
            # the env steps do not implement it (the diff leaves them alone): their hook refuses it
            for engine in ("env-numba", "env-numpy"):
                refuses("trigger", "absolute", engine, env_hook(engine, trigger="absolute"))
            check_engine("reference")
        ''',
        "compiled": '''
            import torch

            from petic_env.laws import trigger as tl

            W = np.array([0.0, 0.5, 1.0, 1.0 + 1e-12, 3.0])
            got = tl.fires(tl.rule_code("absolute"), torch.as_tensor(W), 1e-3, 1e9, 1.0, 1.0)
            assert got.tolist() == [False, False, False, True, True]
            for engine in ("fast", "torch"):
                check_engine(engine)
                # the same events as the reference, exactly, over a longer run with an epsilon that splits the paths
                eps, _ = split_epsilon("reference")
                kw = dict(trigger="absolute", paths=13, keep_paths=13, seed=5, horizon=0.4)
                ref, got = sim("reference", C.replace(trigger_offset=eps), **kw), sim(engine, C.replace(trigger_offset=eps), **kw)
                np.testing.assert_array_equal(got.fired, ref.fired)
                assert 0 < ref.fired.sum() < ref.fired.size
                np.testing.assert_allclose(got.x, ref.x, rtol=1e-10, atol=1e-10 * np.abs(ref.x).max())
        ''',
        "helpers": '''
            def split_epsilon(engine, P=40):
                """An epsilon between the two middle values of W(y(Delta)) over P paths (no impulse before Delta)."""
                base = dict(paths=P, keep_paths=P, seed=3, horizon=C.sampling_period, record_every=Q)
                none = sim(engine, C, trigger="none", **base)
                assert np.isclose(none.times[1], C.sampling_period)
                w = np.sort(none.W[:, 1])
                return 0.5 * (w[P // 2 - 1] + w[P // 2]), none.W[:, 1]


            def check_engine(engine):
                # a crafted state: at the first sampling instant, fires exactly on the paths with W(y) > epsilon
                eps, w = split_epsilon(engine)
                base = dict(paths=40, keep_paths=40, seed=3, horizon=C.sampling_period, record_every=Q)
                r = sim(engine, C.replace(trigger_offset=eps), trigger="absolute", **base)
                np.testing.assert_array_equal(r.fired[:, 0], w > eps)
                assert r.fired[:, 0].sum() == 20
                # epsilon = 0: W > 0 at every instant, the periodic rule; epsilon = 1e300: never, no control
                kw = dict(paths=8, keep_paths=8, seed=5, horizon=0.3)
                a0, per = sim(engine, C, trigger="absolute", **kw), sim(engine, C, trigger="periodic", **kw)
                assert a0.fired.all()
                np.testing.assert_array_equal(a0.fired, per.fired)
                np.testing.assert_array_equal(a0.x, per.x)
                big = C.replace(trigger_offset=1e300)
                a1, none = sim(engine, big, trigger="absolute", **kw), sim(engine, big, trigger="none", **kw)
                assert not a1.fired.any()
                np.testing.assert_array_equal(a1.x, none.x)
                print("absolute rule ok on", engine)
        ''',
    },
    "impulse-form": {
        "registered": '''
            damped = C.replace(impulse_form="damped")
            assert "damped" in laws.REGISTRIES["impulse_form"]
            for engine in ("reference", "fast", "torch"):
                refuses("impulse_form", "damped", engine, lambda: sim(engine, damped, paths=2, horizon=0.05))
            for backend in ("numba", "numpy"):
                refuses("impulse_form", "damped", "env-" + backend, lambda: core(backend, controller=damped, horizon=0.1))
        ''',
        "python": '''
            from numba import njit

            from petic_env.laws import impulse as il

            assert "damped" in laws.REGISTRIES["impulse_form"]
            code = il.form_code("damped")
            # the law by hand: dz = k U - (1 - theta) z with theta = 1/2, the mean of the additive and reset jumps
            u, s, z = np.array([1.0, -2.0, 0.5]), 0.8, np.array([4.0, 1.0, -6.0])
            np.testing.assert_array_equal(il.impulse_jump(u, s, z, code), [0.8 - 2.0, -1.6 - 0.5, 0.4 + 3.0])
            mean = 0.5 * (il.impulse_jump(u, s, z, il.ADDITIVE) + il.impulse_jump(u, s, z, il.RESET))
            np.testing.assert_allclose(il.impulse_jump(u, s, z, code), mean, rtol=1e-15)
            compiled = njit(lambda u, s, z, f: il.impulse_jump(u, s, z, f))
            assert [compiled(a, s, b, code) for a, b in zip(u, z)] == il.impulse_jump(u, s, z, code).tolist()
            check_engine("reference")
            check_env("numpy")
        ''',
        "compiled": '''
            import torch

            from petic_env.laws import impulse as il

            u, z = torch.tensor([1.0, -2.0], dtype=torch.float64), torch.tensor([4.0, 1.0], dtype=torch.float64)
            assert il.impulse_jump(u, 0.8, z, il.form_code("damped")).tolist() == [0.8 - 2.0, -1.6 - 0.5]
            for engine in ("fast", "torch"):
                check_engine(engine)
                for preset in ("certified", "certified-delay"):  # (00), and (000) with its delay history
                    c = SC.controller(preset).replace(impulse_form="damped")
                    kw = dict(paths=13, keep_paths=5, seed=5, horizon=0.6)
                    ref, got = sim("reference", c, **kw), sim(engine, c, **kw)
                    np.testing.assert_array_equal(got.fired, ref.fired)
                    np.testing.assert_allclose(got.z, ref.z, rtol=1e-10, atol=1e-10 * np.abs(ref.z).max())
            check_env("numba")
            a, b = env_effort("numba", "damped"), env_effort("numpy", "damped")
            np.testing.assert_allclose(a[0], b[0], rtol=1e-10)
        ''',
        "helpers": '''
            def check_engine(engine):
                # one impulse of every agent at t = Delta (periodic rule): the state after it is the mean of the
                # additive and reset ones (identical noise before it), and differs from the additive one
                for preset in ("certified", "certified-delay"):
                    kw = dict(trigger="periodic", paths=6, keep_paths=6, seed=2, horizon=SC.controller(preset).sampling_period,
                              record_every=round(SC.controller(preset).sampling_period / SC.dt))
                    z = {f: sim(engine, SC.controller(preset).replace(impulse_form=f), **kw).z[:, -1]
                         for f in ("additive", "reset", "damped")}
                    np.testing.assert_allclose(z["damped"], 0.5 * (z["additive"] + z["reset"]), rtol=1e-12,
                                               atol=1e-14 * np.abs(z["additive"]).max())
                    assert np.abs(z["damped"] - z["additive"]).max() > 1e-6
                print("damped form ok on", engine)


            def env_effort(backend, form):
                """One env step in which every agent fires: its |dz_i|^2 and |z_i(t_s^-)|^2, (B, N) each."""
                c = core(backend, controller=C.replace(impulse_form=form), horizon=0.2)
                z = c.loop.S[:, c.loop.n0:].copy()
                out = c.step(c.check_action(np.ones((c.B, c.N))))
                assert out["fired"].all()
                return out["effort"], (z * z) @ c._membership


            def check_env(backend):
                # dz_damped = (dz_add + dz_reset) / 2 and dz_add - dz_reset = z, hence
                # |dz_damped|^2 = (|dz_add|^2 + |dz_reset|^2) / 2 - |z|^2 / 4, per agent
                (ea, zsq), (er, _), (ed, _) = (env_effort(backend, f) for f in ("additive", "reset", "damped"))
                np.testing.assert_allclose(ed, 0.5 * (ea + er) - 0.25 * zsq, rtol=1e-9, atol=1e-12 * ea.max())
                assert np.abs(ed - ea).max() > 1e-9
                print("damped form ok on env-" + backend)
        ''',
    },
    "reward-term": {
        "registered": '''
            assert "impulse_count" in laws.REGISTRIES["reward_term"]
            for backend in ("numba", "numpy"):
                refuses("reward_term", "impulse_count", "env-" + backend, lambda: core(backend, horizon=0.1))
        ''',
        "python": '''
            from numba import njit

            from petic_env.laws import reward as rl

            assert "impulse_count" in laws.REGISTRIES["reward_term"]
            assert rl.REWARD_TERMS["impulse_count"] == "impulse_weight"
            # the law by hand
            assert rl.reward(1.0, 0.5, 2.0, 3.0, 4.0, 0.25, 0.7, 1.0) == -(3.0 + 2.0 + 0.5 + 0.7)
            assert njit(lambda *a: rl.reward(*a))(1.0, 0.5, 2.0, 3.0, 4, 0.25, 0.7, True) == -(3.0 + 2.0 + 0.5 + 0.7)
            check_env("numpy")
        ''',
        "compiled": '''
            check_env("numba")
            for w in ({"impulse_weight": 0.7}, {"impulse_weight": 0.3, "effort_weight": 0.2}):
                for a, b in zip(episode("numba", **w), episode("numpy", **w)):
                    np.testing.assert_array_equal(a["fired"], b["fired"])
                    np.testing.assert_allclose(a["reward"], b["reward"], rtol=1e-10, atol=1e-14)
        ''',
        "helpers": '''
            def episode(backend, **weights):
                c = core(backend, horizon=0.12, **weights)
                rng = np.random.default_rng(4)
                outs = []
                for _ in range(c.n_instants):  # trigger mode: each agent fires with probability 1/2
                    outs.append(c.step(c.check_action((rng.random((c.B, c.N)) < 0.5).astype(float))))
                return outs


            def check_env(backend):
                # alone at weight w: the reward is -w per impulse, exactly
                zero = dict(tracking_weight=0.0, communication_weight=0.0, effort_weight=0.0)
                outs = episode(backend, impulse_weight=0.7, **zero)
                fired = np.array([o["fired"] for o in outs])
                assert 0 < fired.sum() < fired.size
                np.testing.assert_array_equal(np.array([o["reward"] for o in outs]), -0.7 * fired)
                # with the default terms: linear in w (the same events whatever w: the trigger actions are given)
                base = episode(backend)
                for w in (0.3, 2.0):
                    outs = episode(backend, impulse_weight=w)
                    for o, b in zip(outs, base):
                        np.testing.assert_array_equal(o["fired"], b["fired"])
                        np.testing.assert_allclose(o["reward"] - b["reward"], -w * o["fired"], rtol=1e-12, atol=1e-12)
                print("impulse_count term ok on env-" + backend)
        ''',
    },
    "action-mode": {
        "registered": '''
            assert "soft-trigger" in laws.REGISTRIES["action_mode"]
            for backend in ("numba", "numpy"):
                refuses("action_mode", "soft-trigger", "env-" + backend,
                        lambda: core(backend, action_mode="soft-trigger", horizon=0.1))
        ''',
        "python": '''
            from petic_env.envs.config import EnvConfig

            assert "soft-trigger" in laws.REGISTRIES["action_mode"]
            cfg = EnvConfig(action_mode="soft-trigger")
            assert cfg.action_bounds == ((0.0,), (1.0,)) and cfg.action_width == 1
            # the simulation engines take no action mode: their check knows no such registry for them
            assert all("action_mode" not in registry.declarations()[e] for e in ("reference", "fast", "torch"))
            check_env("numpy")
        ''',
        "compiled": '''
            check_env("numba")
        ''',
        "helpers": '''
            def run(backend, mode, actions, **config):
                c = core(backend, action_mode=mode, horizon=0.12, **config)
                outs = [c.step(c.check_action(a)) for a in actions]
                return outs, c


            def check_env(backend):
                # a number in [0, 1] per agent that fires at 0.5 or above: the trigger mode on (a >= 0.5)
                rng = np.random.default_rng(7)
                acts = [rng.random((3, 4)) for _ in range(10)]
                acts[0][0, :] = [0.5, 0.5 - 1e-12, 0.0, 1.0]
                soft, c = run(backend, "soft-trigger", acts)
                hard, _ = run(backend, "trigger", [(a >= 0.5).astype(float) for a in acts])
                for s, h in zip(soft, hard):
                    assert s.keys() == h.keys()
                    for k in s:
                        np.testing.assert_array_equal(s[k], h[k], err_msg=k)
                np.testing.assert_array_equal(soft[0]["fired"][0], [True, False, False, True])
                for bad in (1.5, -0.1, np.nan):  # refused by check_action (numpy) or by the compiled step itself
                    try:
                        c.step(c.check_action(np.full((3, 4), bad)))
                    except ConfigError:
                        continue
                    raise AssertionError(f"soft-trigger action {bad} was accepted")
                # with the PETM shield and no action: the PETM's impulses alone, as in the trigger mode
                zero = [np.zeros((3, 4))] * 10
                shield = dict(shield="petm", coordination="synchronous")
                s_out, _ = run(backend, "soft-trigger", zero, **shield)
                t_out, _ = run(backend, "trigger", zero, **shield)
                for s, h in zip(s_out, t_out):
                    for k in s:
                        np.testing.assert_array_equal(s[k], h[k], err_msg=k)
                assert sum(o["fired"].sum() for o in s_out) > 0
                # the PettingZoo env: a Box(0, 1, (1,)) action per agent
                env = pe.parallel_env(action_mode="soft-trigger", backend=backend, horizon=0.05)
                space = env.action_space(env.possible_agents[0])
                assert (space.shape, float(space.low[0]), float(space.high[0])) == ((1,), 0.0, 1.0)
                env.reset(seed=0)
                env.step({a: np.array([0.7], np.float32) for a in env.agents})
                print("soft-trigger mode ok on env-" + backend)
        ''',
    },
}


# ---------------------------------------------------------------------- the tests
@pytest.mark.parametrize("recipe", RECIPES)
def test_the_recipe_diff_applies_and_the_doc_lists_the_files_it_touches(recipe, tmp_path):
    diff = recipe_diff(recipe)
    patched_copy(tmp_path, diff)
    files = diff_files(diff)
    count, listed = recipe_files(recipe)
    assert sorted(f"petic_env/{f}" for f in listed) == sorted(files), (listed, files)
    assert count == len(files), f"the doc says {count} files, the diff touches {len(files)}"
    assert set(REGISTERS[recipe]) <= set(files)


@pytest.mark.parametrize("recipe", RECIPES)
def test_a_registered_but_unimplemented_variant_is_refused_by_every_engine(recipe, tmp_path):
    """Only the diff's registering part applied: every engine that takes the registry refuses the variant."""
    copy = patched_copy(tmp_path, diff_part(recipe_diff(recipe), REGISTERS[recipe]))
    print(run_check(copy, CHECKS[recipe]["registered"], timeout=300))


@pytest.mark.parametrize("recipe", RECIPES)
def test_the_recipe_gives_its_known_answers_on_the_python_engines(recipe, tmp_path):
    """The reference engine (simulation recipes) and the numpy env step (env recipes)."""
    copy = patched_copy(tmp_path, recipe_diff(recipe))
    print(run_check(copy, CHECKS[recipe]["helpers"] + CHECKS[recipe]["python"], timeout=300))


@pytest.mark.slow
@pytest.mark.parametrize("recipe", RECIPES)
def test_the_recipe_gives_its_known_answers_on_the_compiled_engines(recipe, tmp_path):
    """The fast and torch simulation engines and the compiled env step (each compiled afresh in the copy)."""
    copy = patched_copy(tmp_path, recipe_diff(recipe))
    print(run_check(copy, CHECKS[recipe]["helpers"] + CHECKS[recipe]["compiled"], timeout=1500))
