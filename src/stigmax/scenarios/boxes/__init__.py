"""``boxes-v0``: modular dynamic foraging with small, big and moving boxes (seeds/001).

Importing the package registers the env (:mod:`.env`) and its scripted baselines (:mod:`.baselines`).
"""

from stigmax.scenarios.boxes import baselines
from stigmax.scenarios.boxes.env import *  # noqa: F403
from stigmax.scenarios.boxes.env import __all__ as _ENV_ALL

__all__ = ["baselines", *_ENV_ALL]
