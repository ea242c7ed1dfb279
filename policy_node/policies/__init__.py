"""Policies by name or file. ``load_policy`` is the one door the node, the evaluation and the tests use."""

from policy_node.policies.base import POLICY_NAMES, Policy, load_policy

__all__ = ["POLICY_NAMES", "Policy", "load_policy"]
