"""The pluggable policy interface: positions in, swimming directions out, for one or many walkers at once.

A policy is a callable ``policy(x) -> p`` on arrays of shape (N, 3) in simulation length units. The returned
directions need not be normalised (the paper normalises p = p_hat / |p_hat|); a zero row means "do not swim",
which the field node turns into a field switched off. Policies are found by name through a table of
``module:factory`` strings, so a module is imported only when its policy is asked for, or loaded from a file.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from abf_ros.errors import ConfigError
from abf_ros.geometry.world import CapillaryFlow


@runtime_checkable
class Policy(Protocol):
    name: str

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Directions (N, 3) for positions (N, 3)."""
        ...


#: name -> "module:factory"; a factory takes (flow, **options) and returns a Policy.
_FACTORIES: dict[str, str] = {
    "passive": "policy_node.policies.simple:PassivePolicy",
    "greedy": "policy_node.policies.simple:GreedyPolicy",
    "geodesic": "policy_node.policies.simple:GeodesicPolicy",
    "optimal-control": "policy_node.policies.optimal:make_policy",
    "max-success": "policy_node.policies.reliable:make_policy",
    "vracer": "policy_node.rl.policy:shipped_policy",
}
#: file suffix -> "module:loader"; a loader takes (path, flow) and returns a Policy.
_LOADERS: dict[str, str] = {
    ".pt": "policy_node.rl.policy:load_policy",
}
POLICY_NAMES = tuple(_FACTORIES)


def _resolve(ref: str):
    module, attr = ref.split(":")
    return getattr(importlib.import_module(module), attr)


def load_policy(spec: str, flow: CapillaryFlow, **options) -> Policy:
    """A policy by registered name (see POLICY_NAMES) or from a file (``*.pt``: a learned policy)."""
    if spec in _FACTORIES:
        return _resolve(_FACTORIES[spec])(flow, **options)
    path = Path(spec)
    if path.suffix in _LOADERS:
        if not path.is_file():
            raise ConfigError("policy", spec, f"an existing policy file or one of {', '.join(POLICY_NAMES)}")
        return _resolve(_LOADERS[path.suffix])(path, flow, **options)
    raise ConfigError("policy", spec, f"one of {', '.join(POLICY_NAMES)} or a file ending in "
                      f"{', '.join(_LOADERS)}")
