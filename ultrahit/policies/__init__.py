"""Policies: the interface (:mod:`.base`), the registry (:mod:`.registry`), the rule-based
policies (:mod:`.rule_based`) and the privileged expert (:mod:`.expert`)."""
from .base import STOP, Decision, Policy
from .registry import available_policies, make_policy, register_policy

__all__ = ["STOP", "Decision", "Policy", "available_policies", "make_policy", "register_policy"]
