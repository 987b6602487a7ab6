"""experiments/study: see README.md."""
