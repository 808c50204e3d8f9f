"""Reference policies acting through ``compute_action(obs)`` (filled by the RL-environment issue)."""
