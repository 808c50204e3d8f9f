"""Optional array backends of :func:`petic_env.kernels.simulate_batched` (``backend="torch"``)."""
