"""Experiments: factorial designs over policies and conditions, their statistics and reports.

So far: :mod:`stigmax.experiments.stats`, the tests and effect sizes every study uses.
"""
