"""experiments/attention: see README.md."""
