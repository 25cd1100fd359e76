"""Benchmarks: each prints its figure beside its baseline, as a ratio from the same run."""
