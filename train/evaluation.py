"""Batched evaluation of any policy on held-out episode seeds.

A policy is anything with ``compute_action(state)`` where ``state`` is the
``(E, N*obs_dim + 1)`` centralised state of a Gymnasium view (the analytic
policies of :mod:`agents`, :class:`train.common.LearnedPolicy`, RLlib
wrappers). All ``E`` episodes run as one batched simulation; episode ``e``
uses seed ``seeds[e]``, so every policy meets the same noise.

Metrics per episode (:data:`METRICS`):

=================  ===============================================================
``final_sq``       :math:`|y(T)|^2`
``sq_integral``    :math:`\\int_0^T |y(t)|^2 dt` (sub-step rectangle rule)
``updates``        sampling instants at which at least one follower fired
``agent_updates``  impulses summed over followers
``messages``       messages sent and received, summed over followers
``energy``         :math:`\\sum_i (\\tau_i(T) - \\tau_i(0))`
``return``         sum over steps and followers of the reward
``min_interval``   smallest inter-event time of the synchronous events (``nan`` if < 2 events)
``diverged``       1 if the path diverged (its metrics are then those of the frozen state)
=================  ===============================================================
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.utils import seeding

from petic_env.envs.core import PeticCore
from petic_env.envs.gym_view import actions_to_matrix, view_config

__all__ = ["METRICS", "evaluate_policy", "summarize"]

METRICS = ("final_sq", "sq_integral", "updates", "agent_updates", "messages", "energy", "return",
           "min_interval", "diverged")


def evaluate_policy(policy: Any, view: str, env_kwargs: dict[str, Any], seeds: Sequence[int],
                    record_mean_square: bool = False, progress: bool = False) -> dict[str, np.ndarray]:
    """Run one episode per seed with ``policy`` acting in ``view``; return metric arrays ``(E,)``.

    With ``record_mean_square`` the result also holds ``times`` and ``sq`` ``(E, S)``:
    :math:`|y|^2` at every sampling instant after the step (for bound checks).
    ``progress`` shows a progress bar (tqdm, on stderr) over the sampling instants.
    """
    from tqdm.auto import tqdm

    cfg = view_config(view, env_kwargs)
    E = len(seeds)
    core = PeticCore(cfg, num_envs=E)
    core.reset(np.ones(E, dtype=bool), [seeding.np_random(int(s))[0] for s in seeds])
    ret = np.zeros(E)
    any_fire = np.zeros((E, core.n_instants), dtype=bool)
    times, sqs = [], []
    for k in tqdm(range(core.n_instants), desc=f"evaluate {E} episodes", unit="step", disable=not progress,
                  mininterval=0.5):
        state = core.global_state()
        action = np.asarray(policy.compute_action(state))
        if view == "trigger":
            action = action.reshape(E)
        matrix = actions_to_matrix(view, action, E, core.N)
        out = core.step(core.check_action(matrix))
        ret += out["reward"].sum(axis=1) if not cfg.team_reward else out["reward"][:, 0]
        any_fire[:, k] = out["fired"].any(axis=1)
        if record_mean_square:
            y = core.loop.y
            times.append(core.loop.t.copy())
            sqs.append(np.einsum("bim,bim->b", y, y))
    y = core.loop.y
    T = core.loop.t
    tau_end = core.loop.power[None, :] * T[:, None]
    if core.scenario.energy_model == "per_update":
        tau_end = tau_end + core.scenario.update_cost * core.loop.updates
    dt_inst = cfg.resolved.sampling_period
    min_int = np.full(E, np.nan)
    for e in range(E):  # once per episode, after the run
        ev = np.flatnonzero(any_fire[e])
        if ev.size >= 2:
            min_int[e] = np.diff(ev).min() * dt_inst
    out_metrics = {
        "final_sq": np.einsum("bim,bim->b", y, y),
        "sq_integral": core.square_integral.copy(),
        "updates": any_fire.sum(axis=1).astype(float),
        "agent_updates": core.total_updates.sum(axis=1).astype(float),
        "messages": core.total_messages.sum(axis=1).astype(float),
        "energy": tau_end.sum(axis=1),
        "return": ret,
        "min_interval": min_int,
        "diverged": (~core.loop.alive).astype(float),
    }
    if record_mean_square:
        out_metrics["times"] = np.stack(times, axis=1)
        out_metrics["sq"] = np.stack(sqs, axis=1)
    return out_metrics


def summarize(values: Sequence[float]) -> tuple[float, float, int]:
    """Mean, half-width of the 95 % confidence interval (Student t) and count, ignoring NaN."""
    from scipy import stats

    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    n = v.size
    if n == 0:
        return math.nan, math.nan, 0
    if n == 1:
        return float(v[0]), math.nan, 1
    half = float(stats.t.ppf(0.975, n - 1) * v.std(ddof=1) / math.sqrt(n))
    return float(v.mean()), half, n
