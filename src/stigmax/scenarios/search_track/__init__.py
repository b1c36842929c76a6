"""``search-track-v0``: drones search, track and relay moving targets (seeds/002).

Importing the package registers the env (:mod:`.env`) and its scripted baselines (:mod:`.baselines`).
"""

from stigmax.scenarios.search_track import baselines
from stigmax.scenarios.search_track.env import *  # noqa: F403
from stigmax.scenarios.search_track.env import __all__ as _ENV_ALL

__all__ = ["baselines", *_ENV_ALL]
