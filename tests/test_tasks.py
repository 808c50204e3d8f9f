"""The task suite (:mod:`petic_env.tasks`): registry, overrides, splits, ids, and every task through the checkers."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import petic_env
from petic_env.errors import ConfigError
from petic_env.tasks import FAMILIES, TASKS, Family, Task, gym_id, task_config, task_scenario

#: tasks cheap enough for the default run's checkers (the rest run under -m slow)
SMALL = [name for name in TASKS if TASKS[name].episode_steps and not name.endswith(("-128", "-256"))]
LARGE = [name for name in TASKS if name not in SMALL]


def _episode(env, seed: int, steps: int = 12) -> list:
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for k in range(steps):
        out.append(env.step({a: int((k + i) % 3 == 0) for i, a in enumerate(env.agents)}))
    return out


def test_public_names() -> None:
    assert petic_env.TASKS is TASKS
    assert petic_env.FAMILIES is FAMILIES
    assert len(TASKS) >= 6
    with pytest.raises(TypeError):
        TASKS["x"] = TASKS["paper"]  # read-only


def test_paper_task_is_the_default_env() -> None:
    """Same seed, same actions: the paper's task gives the default env's episode bit for bit."""
    a = _episode(petic_env.parallel_env(task="paper"), seed=7)
    b = _episode(petic_env.parallel_env(), seed=7)
    for x, y in zip(a[1:], b[1:], strict=True):
        for part_x, part_y in zip(x[:2], y[:2], strict=True):  # observations, rewards
            for agent in part_x:
                np.testing.assert_array_equal(part_x[agent], part_y[agent])


def test_paper_delay_task_is_the_delay_preset() -> None:
    env = petic_env.parallel_env(task="paper-delay")
    assert env.config.resolved.name == "certified-delay"


def test_overrides_replace_the_task_values() -> None:
    env = petic_env.parallel_env(task="paper-delay", controller="certified", horizon=1.0)
    assert env.config.resolved.name == "certified"
    assert env.config.T == 1.0
    assert task_config("paper-delay")["controller"] == "certified-delay"  # the task itself is unchanged


def test_bad_tasks_are_refused_by_name() -> None:
    with pytest.raises(ConfigError, match="task.*unknown task 'papr'.*did you mean 'paper'"):
        petic_env.parallel_env(task="papr")
    with pytest.raises(ConfigError, match="scenario"):
        petic_env.parallel_env(task="paper", scenario="uav_ugv")
    with pytest.raises(ConfigError, match="task"):
        task_scenario(3)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="task.name"):
        Task("Fleet_8", "fleet", "", lambda: None)  # type: ignore[arg-type, return-value]
    with pytest.raises(ConfigError, match="scenario"):
        Task("x", "fleet", "", lambda: None, {"scenario": "uav_ugv"})  # type: ignore[arg-type, return-value]
    with pytest.raises(ConfigError, match="view"):
        gym_id("paper-delay", "gain")
    with pytest.raises(TypeError, match="unexpected keyword argument 'horizn'"):
        petic_env.parallel_env(task="paper", horizn=1.0)


def test_families_split_tasks_and_seeds() -> None:
    seen: set[str] = set()
    for fam in FAMILIES.values():
        assert not set(fam.train) & set(fam.test)
        (a, b), (c, d) = fam.train_seeds, fam.test_seeds
        assert b <= c or d <= a
        for name in fam.train + fam.test:
            assert name in TASKS and TASKS[name].family == fam.name
        assert not seen & set(fam.train + fam.test), "a task in two families"
        seen |= set(fam.train + fam.test)
    assert seen == set(TASKS), "every task belongs to a family split"
    with pytest.raises(ConfigError, match="both splits"):
        Family("f", train=("a",), test=("a",), summary="")
    with pytest.raises(ConfigError, match="disjoint"):
        Family("f", train=("a",), test=("b",), summary="", train_seeds=(0, 10), test_seeds=(5, 20))


def test_id_names() -> None:
    assert TASKS["fleet-32"].id_name == "Fleet32"
    assert TASKS["paper-delay"].id_name == "PaperDelay"
    assert gym_id("fleet-32", "agent_trigger") == "petic_env/Fleet32-AgentTrigger-v0"


def test_every_task_id_is_registered_and_the_old_ids_are_unchanged() -> None:
    from petic_env.envs import GYM_IDS, TASK_IDS

    for env_id, (task, view) in TASK_IDS.items():
        spec = gym.spec(env_id)
        assert spec.kwargs == {"view": view, "task": task}
        assert spec.max_episode_steps == TASKS[task].episode_steps
    for env_id in GYM_IDS:
        assert "task" not in gym.spec(env_id).kwargs
    assert len(TASK_IDS) == sum(len(t.views) for t in TASKS.values())


@pytest.mark.parametrize("name", SMALL)
def test_declared_episode_steps_match_the_built_task(name: str) -> None:
    env = petic_env.parallel_env(task=name)
    assert env.config.episode_steps == TASKS[name].episode_steps
    assert env.core.n_instants == TASKS[name].episode_steps


@pytest.mark.parametrize("name", SMALL)
def test_pettingzoo_checkers_on_every_task(name: str) -> None:
    from pettingzoo.test import parallel_api_test, parallel_seed_test

    parallel_api_test(petic_env.parallel_env(task=name, max_cycles=8), num_cycles=8)
    parallel_seed_test(lambda: petic_env.parallel_env(task=name, max_cycles=8), num_cycles=8)


@pytest.mark.parametrize("name", SMALL)
def test_gymnasium_checker_on_every_view_of_every_task(name: str) -> None:
    from gymnasium.utils.env_checker import check_env

    for view in TASKS[name].views:
        env = gym.make(gym_id(name, view), max_cycles=8, max_episode_steps=8)
        check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("name", SMALL)
def test_vector_and_sb3_envs_from_a_task(name: str) -> None:
    from petic_env.envs import PeticVectorEnv, make_sb3_vec_env

    vec = PeticVectorEnv(3, "agent_trigger", task=name)
    obs, _ = vec.reset(seed=1)
    N = task_scenario(name).num_followers
    assert obs.shape[0] == 3 and vec.single_action_space.shape == (N,)
    obs, rew, term, trunc, _ = vec.step(vec.action_space.sample())
    assert np.all(np.isfinite(rew))
    sb3 = make_sb3_vec_env(2, "trigger", task=name)
    assert sb3.reset().shape[0] == 2
    sb3.close()


@pytest.mark.slow
@pytest.mark.parametrize("name", LARGE)
def test_large_tasks_through_the_checkers(name: str) -> None:
    from gymnasium.utils.env_checker import check_env
    from pettingzoo.test import parallel_api_test

    env = petic_env.parallel_env(task=name, max_cycles=4)
    assert env.config.episode_steps <= TASKS[name].episode_steps
    assert petic_env.parallel_env(task=name).core.n_instants == TASKS[name].episode_steps
    parallel_api_test(env, num_cycles=4)
    check_env(gym.make(gym_id(name, "agent_trigger"), max_cycles=4, max_episode_steps=4).unwrapped,
              skip_render_check=True)


def test_petic_tasks_lists_every_task(capsys: pytest.CaptureFixture[str]) -> None:
    from petic_env.cli import main

    assert main(["tasks"]) == 0
    out = capsys.readouterr().out
    for name in TASKS:
        assert name in out


@pytest.mark.parametrize("name", [n for n in SMALL if "backend" not in TASKS[n].config])
def test_both_env_engines_agree_on_every_task(name: str) -> None:
    """The compiled and the numpy env steps on the same task, seed and actions: the same episode (to round-off).
    Tasks that need the numpy step (a lossy channel, a time-varying graph) are refused by the compiled one
    (``tests/test_registries.py``)."""
    envs = [petic_env.parallel_env(task=name, backend=b, max_cycles=15) for b in ("numba", "numpy")]
    runs = [_episode(e, seed=4, steps=15) for e in envs]
    for x, y in zip(runs[0][1:], runs[1][1:], strict=True):
        for agent in x[0]:
            np.testing.assert_allclose(x[0][agent], y[0][agent], rtol=1e-6, atol=1e-9)
            np.testing.assert_allclose(x[1][agent], y[1][agent], rtol=1e-7, atol=1e-12)


def test_the_excited_tasks_keep_an_error_floor() -> None:
    """Persistent excitation: under the PETM firing at every instant the error stays away from 0 on the noisy
    task (it vanishes on the paper's), so when to communicate matters all episode."""
    def late_error(task: str) -> float:
        env = petic_env.parallel_env(task=task)
        obs, _ = env.reset(seed=0)
        errs = []
        while env.agents:
            obs, *_ = env.step(dict.fromkeys(env.agents, 1))
            errs.append(sum(float(o[:6] @ o[:6]) for o in obs.values()))
        return float(np.mean(errs[len(errs) // 2:]))

    noisy = late_error("noisy")
    # the additive noise alone puts sum_i n_i sigma^2 Delta = 20 * 0.01 * 0.009 = 1.8e-3 into |z|^2 = |y|^2 between two
    # instants (before the impulse contracts it): a floor of that order, against ~1e-70 on the paper's task
    assert noisy > 1e-4 > 1e30 * late_error("paper")
