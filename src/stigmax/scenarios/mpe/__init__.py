"""``mpe-simple-spread-v0``: the multi-agent particle environment's ``simple_spread`` (cooperative
navigation), with JaxMARL's ``MPE_simple_spread_v3`` dynamics, observations and rewards.

Importing the package registers the env (:mod:`.env`, built from :mod:`.types`, :mod:`.physics`
and :mod:`.observation`) and its scripted baseline (:mod:`.baselines`). See
``docs/scenarios/mpe.md``.
"""

from stigmax.scenarios.mpe import baselines
from stigmax.scenarios.mpe.env import *  # noqa: F403
from stigmax.scenarios.mpe.env import __all__ as _ENV_ALL

__all__ = ["baselines", *_ENV_ALL]
