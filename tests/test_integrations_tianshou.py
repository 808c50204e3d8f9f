"""tianshou (the ``[tianshou]`` extra): DQN and PPO on registered ids for a few hundred steps."""

from __future__ import annotations

import pytest

pytest.importorskip("tianshou")
pytest.importorskip("rliable")

from petic_env.integrations.tianshou import train  # noqa: E402


@pytest.mark.parametrize("env_id,algorithm,kw", [
    ("petic_env/PETIC-Delay-Trigger-v0", "dqn", {"team_reward": False}),  # agent_rewards in the infos
    ("petic_env/PETIC-Delay-Threshold-v0", "ppo", {}),
    ("petic_env/PETIC-Delay-Trigger-v0", "ppo", {"infos": "lean"}),
])
def test_tianshou_trains_on_an_id(env_id, algorithm, kw):
    result = train(env_id, algorithm, steps=300, **kw).trainer_result
    assert result.train_step >= 300 and result.update_step > 0 and result.train_episode >= 5
