"""``foraging-v0``: stigmergic foraging with a pheromone field (seeds/000).

Importing the package registers the env (:mod:`.env`, built from :mod:`.types`, :mod:`.spawn`,
:mod:`.dynamics`, :mod:`.observation` and :mod:`.reward`) and its scripted baselines
(:mod:`.baselines`). See ``docs/scenarios/foraging.md``.
"""

from stigmax.scenarios.foraging import baselines
from stigmax.scenarios.foraging.env import *  # noqa: F403
from stigmax.scenarios.foraging.env import __all__ as _ENV_ALL

__all__ = ["baselines", *_ENV_ALL]
