"""The task suite: named, documented configurations of the PETIC environments, grouped in families with splits.

A *task* is a scenario (the system: agents, graph, noise, leader) and the env arguments that go with it
(controller preset, horizon, backend where a feature needs one), under one name. Every env takes it:

.. code-block:: python

    import petic_env
    env = petic_env.parallel_env(task="fleet-32")                      # PettingZoo
    env = petic_env.parallel_env(task="fleet-32", horizon=2.0)         # an argument overrides the task's
    vec = petic_env.envs.PeticVectorEnv(64, "agent_trigger", task="fleet-32")
    gym_env = gymnasium.make("petic_env/Fleet32-AgentTrigger-v0")

An argument given beside ``task`` replaces the task's value of that argument (a VMAS/BenchMARL-style
override); ``scenario`` cannot be overridden (it *is* the task: name another task or pass no ``task``).

A *family* (:data:`FAMILIES`) groups tasks into a ``train`` and a ``test`` split with disjoint episode
seeds (:attr:`Family.train_seeds`, :attr:`Family.test_seeds`), so that generalisation (more followers, an
unseen configuration) can be reported: train on the train tasks with train seeds, report on the test tasks
with test seeds.

The paper's task (``paper``) is exactly the default env: ``parallel_env(task="paper")`` and
``parallel_env()`` give the same episodes for the same seed, and the ids registered before the suite
(``petic_env/PETIC-Trigger-v0``, ...) are unchanged. ``docs/tasks.md`` has the table of every task.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

from petic_env.errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from petic_env.scenario import Scenario

__all__ = ["EXCITATION", "FAMILIES", "TASKS", "TASK_VIEWS", "Family", "Task", "check_task", "excited", "gym_id",
           "task_config", "task_names",
           "task_scenario"]

#: the Gymnasium views (:data:`petic_env.envs.gym_view.GYM_VIEWS`) registered for every task; ``gain`` and
#: ``impulse`` are registered for the paper's tasks only (their action boxes are the paper's gain ranges)
TASK_VIEWS = ("trigger", "agent_trigger", "threshold")
_VIEW_ID = {"trigger": "Trigger", "agent_trigger": "AgentTrigger", "threshold": "Threshold", "gain": "Gain",
            "impulse": "Impulse"}
_TASK_NAME = re.compile(r"[a-z][a-z0-9]*(-[a-z0-9.]+)*")


@dataclass(frozen=True)
class Task:
    """One task of the suite.

    Parameters
    ----------
    name
        Lower-case name, words joined by ``-`` (``fleet-32``); its Gymnasium id segment is :attr:`id_name`.
    family
        The :class:`Family` it belongs to.
    summary
        One line for ``petic tasks`` and ``docs/tasks.md``.
    build
        ``() -> Scenario``: builds the task's scenario (called once per process, cached by
        :func:`task_scenario`).
    config
        The env arguments of the task (:class:`~petic_env.envs.config.EnvConfig` fields, ``scenario``
        excluded); any of them can be overridden by the caller.
    features
        What makes the task: ``fleet``, ``additive-noise``, ``maneuvering-leader``, ``packet-loss``, ...
        (for the table of ``docs/tasks.md``).
    certified
        Whether the task's default preset meets Theorem 1 or 2 (``petic check`` on it), so that the safe
        modes apply; ``False`` for tasks the theorems do not cover (and then the safe modes refuse it).
    references
        The reference policies reported for the task (:mod:`agents.policies` names).
    views
        The Gymnasium views registered as ``petic_env/<Task>-<View>-v0``.
    episode_steps
        Env steps per episode under the task's own arguments: the ``max_episode_steps`` of its Gymnasium ids,
        declared so that registering the ids builds no scenario (a test checks it against the built task).
    """

    name: str
    family: str
    summary: str
    build: Callable[[], Scenario]
    config: Mapping[str, Any] = field(default_factory=dict)
    features: tuple[str, ...] = ()
    certified: bool = False
    references: tuple[str, ...] = ("petm", "fixed", "always", "never")
    views: tuple[str, ...] = TASK_VIEWS
    episode_steps: int = 555

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _TASK_NAME.fullmatch(self.name):
            raise ConfigError("task.name", f"expected lower-case words joined by '-' (e.g. 'fleet-32'), "
                                           f"got {self.name!r}")
        if "scenario" in self.config:
            raise ConfigError(f"tasks.{self.name}.config", "the scenario is the task's build(), not an argument")
        object.__setattr__(self, "config", MappingProxyType(dict(self.config)))

    @property
    def id_name(self) -> str:
        """The task's segment of its Gymnasium ids: ``fleet-32`` -> ``Fleet32``, ``lossy-0.1`` -> ``Lossy01``."""
        return "".join(part[:1].upper() + part[1:] for part in self.name.replace(".", "").split("-"))


@dataclass(frozen=True)
class Family:
    """A family of tasks with a train and a test split and disjoint episode seeds.

    Parameters
    ----------
    name
        The family's name.
    train, test
        Task names of each split (disjoint).
    summary
        What generalisation the split measures.
    train_seeds, test_seeds
        Half-open ranges ``(start, stop)`` of episode seeds for each split (disjoint).
    """

    name: str
    train: tuple[str, ...]
    test: tuple[str, ...]
    summary: str
    train_seeds: tuple[int, int] = (0, 1_000_000)
    test_seeds: tuple[int, int] = (1_000_000, 1_001_000)

    def __post_init__(self) -> None:
        if set(self.train) & set(self.test):
            raise ConfigError(f"families.{self.name}", f"a task in both splits: {sorted(set(self.train) & set(self.test))}")
        (a, b), (c, d) = self.train_seeds, self.test_seeds
        if not (a < b and c < d and (b <= c or d <= a)):
            raise ConfigError(f"families.{self.name}", f"expected disjoint non-empty seed ranges, got "
                                                       f"{self.train_seeds} and {self.test_seeds}")


# ---------------------------------------------------------------------- scenario builders
def _paper() -> Scenario:
    from petic_env.scenarios import load_scenario

    return load_scenario("uav_ugv")


def _fleet(n: int, seed: int = 0) -> Callable[[], Scenario]:
    def build() -> Scenario:
        from petic_env.scenarios.fleet import fleet_scenario

        return fleet_scenario(n, seed=seed)

    build.__qualname__ = f"fleet_scenario({n}, seed={seed})"
    return build


#: the persistent excitation of the ``noisy`` tasks: additive noise :math:`G_i = \\sigma I_{n_i}` on every
#: follower and the leader's input on its velocity rows (3, 4, 5 of :math:`x_0`): amplitudes (m/s^2), rad/s
EXCITATION = {"sigma": 0.1, "amplitude": (1.0, 1.0, 0.5), "frequency": (0.8, 1.3, 0.5), "rows": (3, 4, 5)}


def excited(scenario: Scenario, sigma: float = EXCITATION["sigma"], scale: float = 1.0) -> Scenario:
    """``scenario`` with persistent excitation: :math:`dx_i \\mathrel{+}= \\sigma I_{n_i}\\,dw^a_i` on every
    follower (``Follower.additive_noise``) and the maneuvering leader :math:`u_0(t) = \\sum_k a_k
    \\sin(\\omega_k t + \\phi_k) e_{r_k}` of :data:`EXCITATION` with amplitudes times ``scale``
    (``Scenario.leader_input``; phases drawn per episode), so the consensus error has a floor and the
    messages/error trade-off lasts the whole episode."""
    import dataclasses

    import numpy as np

    from petic_env.scenario import LeaderInput

    followers = tuple(dataclasses.replace(f, additive_noise=sigma * np.eye(f.dim)) for f in scenario.followers)
    leader_input = LeaderInput(amplitude=[scale * a for a in EXCITATION["amplitude"]],
                               frequency=list(EXCITATION["frequency"]), rows=list(EXCITATION["rows"]))
    return scenario.replace(followers=followers, leader_input=leader_input, name=f"{scenario.name}_excited",
                            description=f"{scenario.description} + additive noise sigma = {sigma:g} and a "
                                        f"maneuvering leader (x{scale:g})")


def _noisy(sigma: float, base: Callable[[], Scenario] | None = None) -> Callable[[], Scenario]:
    def build() -> Scenario:
        return excited((base or _paper)(), sigma)

    return build


def _tasks() -> dict[str, Task]:
    paper_refs = ("petm", "fixed", "always", "never")
    tasks = [
        Task("paper", "paper", "the paper's UAV-UGV example (section IV): 4 followers, certified PETIC (Theorem 1)",
             _paper, {}, ("paper",), certified=True, references=paper_refs,
             views=("trigger", "agent_trigger", "threshold", "gain", "impulse")),
        Task("paper-delay", "paper", "the paper's example under the certified delayed PETIC (Theorem 2)",
             _paper, {"controller": "certified-delay"}, ("paper", "actuation-delay"), certified=True,
             references=paper_refs, views=("trigger", "threshold"), episode_steps=55),
    ]
    for n in (8, 32, 128, 256):
        tasks.append(Task(f"fleet-{n}", "fleet", f"{n} followers of three types (UAV 6, UGV 4, rail 2 states) on a "
                                                 f"sparse connected graph, the leader pinned to a quarter of them",
                          _fleet(n), {}, ("fleet",), certified=True))
    sig = EXCITATION["sigma"]
    exc = ("additive-noise", "maneuvering-leader")
    refs = ("petm", "fixed", "burst", "always", "never")
    tasks += [
        Task("noisy", "excitation", f"the paper's system with additive noise (sigma = {sig:g}) on every follower and a "
                                    "maneuvering leader: the error has a floor, so messages matter all episode",
             _noisy(sig), {}, exc, references=refs),
        Task("noisy-2x", "excitation", f"as noisy with twice the additive noise (sigma = {2 * sig:g})",
             _noisy(2 * sig), {}, exc, references=refs),
        Task("lossy-0.1", "channel", "noisy, and every message of an impulse lost with probability 0.1 (per link)",
             _noisy(sig), {"packet_loss": 0.1, "backend": "numpy"}, (*exc, "packet-loss"), references=refs),
        Task("lossy-0.3", "channel", "noisy, and every message lost with probability 0.3 (an unseen loss rate)",
             _noisy(sig), {"packet_loss": 0.3, "backend": "numpy"}, (*exc, "packet-loss"), references=refs),
        Task("delayed", "channel", "noisy, and each neighbour's state in an impulse up to 3 sampling periods old "
                                   "(uniform per message, 27 ms at most)",
             _noisy(sig), {"message_delay": 3, "backend": "numpy"}, (*exc, "message-delay"), references=refs),
        Task("switching", "graph", "fleet-8 with persistent excitation on 3 Markov-switching subgraphs of its graph "
                                   "(each may lack a spanning tree; their union has one), stay probability 0.8",
             _noisy(sig, _fleet(8)), {"switching": {"graphs": 3, "stay": 0.8, "drop": 0.5, "seed": 0},
                                      "backend": "numpy"}, (*exc, "fleet", "switching-graph"), references=refs),
        Task("proximity", "graph", "fleet-8 with persistent excitation; follower i hears j only within 12 m "
                                   "(a proximity graph on its graph's edges; the leader links fixed)",
             _noisy(sig, _fleet(8)), {"proximity_radius": 12.0, "backend": "numpy"},
             (*exc, "fleet", "proximity-graph"), references=refs),
    ]
    return {t.name: t for t in tasks}


#: every task of the suite, by name (read-only)
TASKS: Mapping[str, Task] = MappingProxyType(_tasks())

#: the families of tasks with their splits (read-only)
FAMILIES: Mapping[str, Family] = MappingProxyType({
    "paper": Family("paper", train=("paper",), test=("paper-delay",),
                    summary="the paper's system: train without, test with the actuation delay"),
    "fleet": Family("fleet", train=("fleet-8",), test=("fleet-32", "fleet-128", "fleet-256"),
                    summary="train on 8 followers, test on 32, 128 and 256 (a policy shared over followers)"),
    "excitation": Family("excitation", train=("noisy",), test=("noisy-2x",),
                         summary="train with the additive noise, test with twice as much"),
    "channel": Family("channel", train=("lossy-0.1",), test=("lossy-0.3", "delayed"),
                      summary="train at loss rate 0.1, test at the unseen rate 0.3 and on a delayed channel"),
    "graph": Family("graph", train=("switching",), test=("proximity",),
                    summary="train on Markov-switching graphs, test on proximity graphs (another time-varying "
                            "topology)"),
})


def check_task(name: object, field: str = "task") -> Task:
    """The task ``name`` of :data:`TASKS`.

    Raises
    ------
    ConfigError
        Naming ``field``: an unknown task, with the closest name and the valid ones.
    """
    if not isinstance(name, str) or name not in TASKS:
        import difflib

        close = difflib.get_close_matches(str(name), list(TASKS), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(field, f"unknown task {name!r}{hint}; expected one of {', '.join(TASKS)}")
    return TASKS[name]


def task_names(text: object, field: str = "tasks", empty: tuple[str, ...] | None = None) -> tuple[str, ...]:
    """The task names of a comma-separated list (``"paper,noisy"``), each checked by :func:`check_task`, none
    twice; ``empty``: what an empty list means (``None``: an empty list is refused).

    Raises
    ------
    ConfigError
        Naming ``field``, with what was expected.
    """
    if not isinstance(text, str):
        raise ConfigError(field, f"expected comma-separated task names, got {text!r}")
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    if not names:
        if empty is None:
            raise ConfigError(field, f"expected comma-separated task names, got {text!r}")
        return empty
    for name in names:
        check_task(name, field)
    if len(set(names)) != len(names):
        raise ConfigError(field, f"a task named twice in {text!r}")
    return names


@functools.cache
def _scenario(name: str) -> Scenario:
    return TASKS[name].build()


def task_scenario(name: str) -> Scenario:
    """The scenario of task ``name``, built once per process (scenarios are immutable).

    Raises
    ------
    ConfigError
        For an unknown task, naming ``task`` and the valid names.
    """
    check_task(name)
    return _scenario(name)


def task_config(name: str, overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The env arguments of task ``name`` with ``overrides`` replacing the task's values.

    Parameters
    ----------
    name
        A task of :data:`TASKS`.
    overrides
        Env arguments given beside ``task`` (they win); ``scenario`` is refused (it is the task).

    Returns
    -------
    dict
        The arguments for :class:`~petic_env.envs.config.EnvConfig` (``scenario`` included).
    """
    task = check_task(name)
    overrides = dict(overrides or {})
    if "scenario" in overrides:
        raise ConfigError("scenario", f"task {name!r} is its own scenario; pass either task= or scenario=")
    return {"scenario": task_scenario(name), **task.config, **overrides}


def gym_id(task: str, view: str) -> str:
    """The Gymnasium id of ``task`` under ``view``: ``petic_env/<Task>-<View>-v0``."""
    t = check_task(task)
    if view not in t.views:
        raise ConfigError("view", f"task {task!r} registers the views {t.views}, got {view!r}")
    return f"petic_env/{t.id_name}-{_VIEW_ID[view]}-v0"
