"""skrl (the ``[skrl]`` extra): its PettingZoo wrapper and multi-agent IPPO / MAPPO for a few hundred steps."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("skrl")

from petic_env.integrations.skrl import make_parallel_env, train_ippo_mappo  # noqa: E402


def test_wrapper_reads_the_space_dicts_and_state():
    env = make_parallel_env(controller="petic-delay")
    assert set(env.observation_spaces) == set(env.possible_agents)
    obs, _ = env.reset()
    assert obs["uav_0"].shape == (1, 16)
    assert env.state()["uav_0"].shape == (1, 65)


@pytest.mark.parametrize("algorithm,mode", [("mappo", "trigger"), ("ippo", "threshold"), ("mappo", "gain")])
def test_ippo_mappo_train(algorithm, mode):
    out = train_ippo_mappo(algorithm, timesteps=300, controller="petic-delay", horizon=1.0, action_mode=mode)
    changed = [not all(np.array_equal(a.numpy(), b.detach().numpy())
                       for a, b in zip(out["initial_policy"][agent], out["models"][agent]["policy"].parameters(),
                                       strict=True))
               for agent in out["env"].possible_agents]
    assert all(changed)  # every agent's policy was updated (rollouts of 64 steps: 4 updates)
    for agent in out["env"].possible_agents:
        assert all(np.isfinite(p.detach().numpy()).all() for p in out["models"][agent]["policy"].parameters())
