"""Scripted baselines as vectorized policies with the signature of a learned one."""

from stigmax.policies.base import Policy, RandomPolicy, list_policies, make_policy, register_policy

__all__ = ["Policy", "RandomPolicy", "list_policies", "make_policy", "register_policy"]
