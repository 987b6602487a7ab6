"""experiments/camera: see README.md."""
