"""Env configurations shared by the compiled-step tests (test_envs_kernel.py)."""

from __future__ import annotations

import dataclasses

from petic_env.nonlinearity import Nonlinearity
from petic_env.scenarios import load_scenario
from petic_env.scenarios.generated import generated_scenario


def _variant_scenario():
    """uav_ugv with tanh terms on two followers, independent noise and per-update energy."""
    sc = load_scenario("uav_ugv")
    tanh = Nonlinearity("tanh", amplitude=(0.3, 0.2), frequency=(1.5, 0.7), inputs=(0, 1), outputs=(2, 3))
    fol = tuple(dataclasses.replace(f, nonlinearity=tanh) if i % 2 else f for i, f in enumerate(sc.followers))
    return dataclasses.replace(sc, followers=fol, noise="independent", energy_model="per_update", update_cost=0.05)


CONFIGS = {
    "certified-trigger": {},
    "printed-petic-diverges": {"controller": "petic"},
    "delay-reset-form": {"controller": "certified-delay"},
    "threshold": {"action_mode": "threshold"},
    "gain-sync-team": {"action_mode": "gain", "coordination": "synchronous", "team_reward": True,
                       "effort_weight": 0.1},
    "milstein-physical": {"scheme": "milstein", "model": "physical"},
    "tanh-independent-per-update": {"scenario": _variant_scenario, "controller": "certified-delay"},
    "generated-csr": {"scenario": lambda: generated_scenario(8, "random", seed=3), "action_mode": "threshold"},
}
