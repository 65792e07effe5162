"""Benchmarks: each prints its figures (medians over repeats) and the ratio to a baseline run alongside."""
