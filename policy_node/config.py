"""The policy node's parameters."""

from __future__ import annotations

from abf_ros.params import Param

POLICY_NODE = "policy_node"
"""The node's ROS name (params files address it)."""

POLICY_PARAMS: tuple[Param, ...] = (
    Param("policy", "vracer", "Policy: a registered name (passive, greedy, geodesic, optimal-control, "
          "max-success, vracer = the learned policy shipped for the world) or a learned-policy file (*.pt)"),
    Param("geometry", "retina", "Capillary world the policy navigates: a name or a .npz file (must match the "
          "simulator's)"),
)
