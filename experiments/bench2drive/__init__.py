"""experiments/bench2drive: see README.md."""
