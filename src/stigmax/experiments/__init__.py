"""Experiments: factorial designs over policies and conditions, their statistics and reports.

* :mod:`~stigmax.experiments.spec` — the YAML experiment file, validated and expanded into cells.
* :mod:`~stigmax.experiments.run` — trainings and cells on this machine or over Ray; resumable.
* :mod:`~stigmax.experiments.stats` — the tests and effect sizes every study uses.
* :mod:`~stigmax.experiments.analysis` — a study's tests on the tidy table, with verdicts.
* :mod:`~stigmax.experiments.figures`, :mod:`~stigmax.experiments.report` — PNGs and ``report.md``.
"""

from stigmax.experiments.run import run_experiment
from stigmax.experiments.spec import Experiment, load, parse

__all__ = ["Experiment", "load", "parse", "run_experiment"]
