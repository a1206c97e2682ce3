"""Policies: the interface, the registry and the built-in rule-based policies."""
from .base import STOP, Decision, Policy, available_policies, make_policy, register_policy

__all__ = ["STOP", "Decision", "Policy", "available_policies", "make_policy", "register_policy"]
