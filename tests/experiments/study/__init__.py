"""Tests of experiments/study/."""
