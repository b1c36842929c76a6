"""``flocking-v0``: learned flocking around a waypoint-flying leader (seeds/003).

Importing the package registers the env (:mod:`.env`, built from :mod:`.types`, :mod:`.geometry`,
:mod:`.spawn`, :mod:`.dynamics`, :mod:`.observation`, :mod:`.reward` and :mod:`.metrics`) and its
scripted baselines (:mod:`.baselines`). See ``docs/scenarios/flocking.md``.
"""

from stigmax.scenarios.flocking import baselines
from stigmax.scenarios.flocking.env import *  # noqa: F403
from stigmax.scenarios.flocking.env import __all__ as _ENV_ALL

__all__ = ["baselines", *_ENV_ALL]
