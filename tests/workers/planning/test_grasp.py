"""A step's robot plan (CONTRACT "Planning sessions": `plan`): rigid 4x4 poses, the grasp at the
table plus the DLO's radius, the gripper's x across the grasped edge, the placed pose moved by
exactly the action, the opening from the diameter, and the model named."""

from __future__ import annotations

import math

import numpy as np
import pytest

from workers.planning.grasp import GRIPPER_CLEARANCE_M, plan_poses

SHAPE = np.stack([np.linspace(0.3, 0.6, 16), 0.05 * np.sin(np.linspace(0, 3, 16))], 1)
MODEL = {"name": "dlolab-dynamics", "kind": "neural", "weights_sha256": "ab" * 32}


def _rigid(T: np.ndarray) -> bool:
    R = T[:3, :3]
    return (
        T.shape == (4, 4)
        and np.allclose(T[3], [0, 0, 0, 1])
        and np.allclose(R.T @ R, np.eye(3), atol=1e-12)
        and np.linalg.det(R) == pytest.approx(1.0)
    )


@pytest.mark.parametrize("edge,dx,dy,dtheta", [(0, 0.05, 0.0, 0.3), (9, -0.03, 0.07, -0.7)])
def test_plan_for_a_robot(edge, dx, dy, dtheta):
    action = {"edge": edge, "dx": dx, "dy": dy, "dtheta": dtheta}
    table_z, diameter, approach = 0.12, 0.014, 0.07
    plan = plan_poses(
        SHAPE,
        action,
        table_z=table_z,
        approach_m=approach,
        lift_m=approach,
        diameter_m=diameter,
        model=MODEL,
    )
    P = {k: np.asarray(plan[k]) for k in ("pre_grasp", "grasp", "place", "retreat")}
    assert all(_rigid(T) for T in P.values())
    grasp, place = P["grasp"], P["place"]
    mid = (SHAPE[edge] + SHAPE[edge + 1]) / 2
    along = np.r_[SHAPE[edge + 1] - SHAPE[edge], 0.0]
    # at the edge's midpoint, on the DLO's centreline: the table plus the radius
    assert np.allclose(grasp[:3, 3], [*mid, table_z + diameter / 2])
    assert np.allclose(grasp[:3, 2], [0, 0, -1])  # z down
    assert abs(grasp[:3, 0] @ along) < 1e-12  # x across the edge (the fingers close across)
    yaw = math.atan2(along[1], along[0])
    assert np.allclose(grasp[:3, 1], [math.cos(yaw), math.sin(yaw), 0])
    # place = grasp moved by exactly (dx, dy) and turned by dtheta about robot +z
    c, s = math.cos(dtheta), math.sin(dtheta)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    assert np.allclose(place[:3, 3] - grasp[:3, 3], [dx, dy, 0], atol=1e-15)
    assert np.allclose(place[:3, :3], Rz @ grasp[:3, :3], atol=1e-15)
    assert np.allclose(P["pre_grasp"][:3, 3], grasp[:3, 3] + [0, 0, approach])
    assert np.allclose(P["pre_grasp"][:3, :3], grasp[:3, :3])
    assert np.allclose(P["retreat"][:3, 3], place[:3, 3] + [0, 0, approach])
    assert plan["gripper_width"] == pytest.approx(diameter + GRIPPER_CLEARANCE_M)
    assert plan["frame"] == "robot" and plan["duration_s"] == 1.0
    assert plan["model"] == {"name": MODEL["name"], "weights_sha256": MODEL["weights_sha256"]}
    assert plan["table_z"] == table_z and plan["approach_height"] == approach


def test_plan_refuses_a_bad_diameter():
    with pytest.raises(ValueError, match="diameter_m"):
        plan_poses(SHAPE, {"edge": 1, "dx": 0, "dy": 0, "dtheta": 0}, diameter_m=0.0)
