"""Fitting hitch models to runs: PSO, oracle, polish, metrics, reports. Uses :mod:`model` only."""
