"""Policies: the interface (:mod:`ultrahit.core.decisions`, re-exported here), the registry
(:mod:`.registry`), the rule-based policies (:mod:`.rule_based`), the privileged expert
(:mod:`.expert`) and the learned runtime policies (:mod:`.learned`)."""
from ..core.decisions import STOP, Decision, Policy
from .registry import available_policies, make_policy, register_policy

__all__ = ["STOP", "Decision", "Policy", "available_policies", "make_policy", "register_policy"]
