"""Policies above the scenarios: the learned policy (a trained actor behind the
:class:`~stigmax.core.policy.Policy` interface). The interface, :class:`RandomPolicy` and the
registry of scripted policies live in :mod:`stigmax.core.policy` (re-exported here); each scenario's
scripted baselines live in its package, ``stigmax.scenarios.<name>.baselines``."""

from stigmax.core.policy import Policy, RandomPolicy, list_policies, make_policy, register_policy
from stigmax.policies.learned import LearnedPolicy, observation_width_for

__all__ = [
    "LearnedPolicy",
    "Policy",
    "RandomPolicy",
    "list_policies",
    "make_policy",
    "observation_width_for",
    "register_policy",
]
