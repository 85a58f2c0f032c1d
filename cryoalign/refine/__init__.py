"""Single-particle refinement: configuration, E-step search, the gold-standard loop, the run driver."""
