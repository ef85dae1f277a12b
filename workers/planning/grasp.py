"""The gripper poses of a planned action (CONTRACT "Planning sessions": a step's `plan`).

The gripper holds both nodes of the grasped edge (CONTRACT section 2): it comes down onto the
edge's midpoint, drags it over the table by (dx, dy) while turning it by dtheta about robot +z
for the 1.0 s motion phase, lets go and rises. Its frame: z axis pointing down (into the
table), x axis across the grasped edge (the direction the fingers close), y = z x x along the
edge from node e to node e + 1.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from models.simulator import MOTION_TIME
from workers.planning.actions import grasp_poses, validate_action

APPROACH_M = 0.05  # pre-grasp: this far above the grasp, m
LIFT_M = 0.05  # retreat: this far above the place, m
GRIPPER_WIDTH_M = 0.02  # the fingers' opening before they close on the DLO, m
GRIPPER_CLEARANCE_M = 0.01  # the opening beyond the DLO's diameter (5 mm each side), m


def gripper_pose(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """The gripper's (4, 4) pose in the robot frame at (x, y, z) m holding an edge whose
    direction (node e -> e + 1) has angle `yaw` rad from robot +x: z down, x across the edge."""
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, 0] = (-s, c, 0.0)  # across the edge
    T[:3, 1] = (c, s, 0.0)  # along it (z x x)
    T[:3, 2] = (0.0, 0.0, -1.0)  # down
    T[:3, 3] = (x, y, z)
    return T


def plan_poses(
    shape: Any,
    action: dict[str, Any],
    *,
    table_z: float = 0.0,
    approach_m: float = APPROACH_M,
    lift_m: float = LIFT_M,
    grasp_height_m: float = 0.0,
    gripper_width_m: float = GRIPPER_WIDTH_M,
    diameter_m: float | None = None,
    model: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """(N >= 2, 2) m shape on the table and a valid action -> the contract's plan:
    {"frame": "robot", "pre_grasp", "grasp", "place", "retreat": 4x4 lists, "gripper_width":
    m, "duration_s": s}. grasp: at the edge's midpoint, grasp_height_m above the table plane
    z = table_z; pre_grasp approach_m above it; place: grasp moved by (dx, dy) and turned by
    dtheta about robot +z; retreat: lift_m above place. duration_s is the motion phase (grasp
    to place). With `diameter_m` (the DLO's, m) the grasp is at table_z + diameter_m / 2 (the
    centreline) and the opening diameter_m + GRIPPER_CLEARANCE_M, overriding grasp_height_m and
    gripper_width_m; `model` ({"name", "weights_sha256", ...}): the model that planned it,
    named in the plan. ValueError naming the bad input."""
    if diameter_m is not None:
        if not (math.isfinite(diameter_m) and diameter_m > 0):
            raise ValueError("diameter_m: must be finite and > 0")
        grasp_height_m = diameter_m / 2
        gripper_width_m = diameter_m + GRIPPER_CLEARANCE_M
    S = np.asarray(shape, dtype=np.float64)
    if S.ndim != 2 or S.shape[1] != 2 or len(S) < 2 or not np.isfinite(S).all():
        raise ValueError(f"shape: expected finite (N>=2, 2) m, got {S.shape}")
    a = validate_action(action)
    if a["edge"] + 1 >= len(S):
        raise ValueError(
            f"action.edge: {a['edge']} needs {a['edge'] + 2} nodes, shape has {len(S)}"
        )
    for name, value in (("approach_m", approach_m), ("lift_m", lift_m)):
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name}: must be finite and >= 0")
    if not (math.isfinite(gripper_width_m) and gripper_width_m > 0):
        raise ValueError("gripper_width_m: must be finite and > 0")
    if not (math.isfinite(table_z) and math.isfinite(grasp_height_m)):
        raise ValueError("table_z, grasp_height_m: must be finite")
    (x0, y0, yaw0), (x1, y1, _) = grasp_poses(S, a)
    z = float(table_z) + float(grasp_height_m)
    grasp = gripper_pose(x0, y0, z, yaw0)
    # turned about robot +z by dtheta (exactly: not through the wrapped yaw)
    c, s = math.cos(a["dtheta"]), math.sin(a["dtheta"])
    place = np.eye(4)
    place[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ grasp[:3, :3]
    place[:3, 3] = (x1, y1, z)
    pre_grasp, retreat = grasp.copy(), place.copy()
    pre_grasp[2, 3] += approach_m
    retreat[2, 3] += lift_m
    out: dict[str, Any] = {
        "frame": "robot",
        "pre_grasp": pre_grasp.tolist(),
        "grasp": grasp.tolist(),
        "place": place.tolist(),
        "retreat": retreat.tolist(),
        "gripper_width": float(gripper_width_m),
        "duration_s": float(MOTION_TIME),
        "table_z": float(table_z),
        "approach_height": float(approach_m),
    }
    if model is not None:
        out["model"] = {"name": model.get("name"), "weights_sha256": model.get("weights_sha256")}
    return out
