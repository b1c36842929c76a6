"""The built-in scenarios, one package each (env, scripted baselines, and where the step is long,
observation and reward modules). :mod:`stigmax.core.registry` finds every sub-package here, and
scenarios of other installed packages through the ``stigmax.scenarios`` entry-point group."""
