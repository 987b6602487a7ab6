"""experiments/world: see README.md."""
