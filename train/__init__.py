"""Training scripts (filled by the learning-baselines issue)."""
