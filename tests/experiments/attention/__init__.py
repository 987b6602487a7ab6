"""Tests of experiments/attention/."""
