"""``urban-v0``: a delivery swarm in a city block with traffic and lossy radio (seeds/004).

Importing the package registers the env (:mod:`.env`) and its scripted baselines (:mod:`.baselines`).
"""

from stigmax.scenarios.urban import baselines
from stigmax.scenarios.urban.env import *  # noqa: F403
from stigmax.scenarios.urban.env import __all__ as _ENV_ALL

__all__ = ["baselines", *_ENV_ALL]
