"""Experiment configs (paper, flight, smoke, signal, paper_rsl), imported as
detumble_jax.experiments (pyproject.toml's package-dir); registry finds them by name."""
