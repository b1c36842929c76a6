"""``line-v0``, the example scenario of the stigmax docs, and its baseline ``line_greedy``.

Importing the package registers both; the ``stigmax.scenarios`` entry point in ``pyproject.toml``
makes stigmax import it, so once the package is installed ``stigmax list`` shows them.
"""

from stigmax_line import baselines
from stigmax_line.env import LEFT, RIGHT, STAY, LineConfig, LineEnv, LineParams, LineState

__all__ = [
    "LEFT",
    "RIGHT",
    "STAY",
    "LineConfig",
    "LineEnv",
    "LineParams",
    "LineState",
    "baselines",
]
