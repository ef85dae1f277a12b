"""Bodies of the scene routes (docs/SCENE.md): the stored recording trajectory. The scenes
themselves are plain JSON documents (their format is docs/SCENE.md's), not pydantic models."""

from __future__ import annotations

from typing import Any

from pydantic import Field

from backend.schemas_labeling import Matrix4, Matrix4Out, Strict, TrajectoryRequest

MAX_TRAJECTORY_POSES = 10_000  # as TrajectoryRequest.count


class TrajectoryPoseIn(Strict):
    """A pose of the trajectory: the flange's (stored). T_robot_camera may be sent back as POST
    /trajectory gave it; it is recomputed from the flange pose and the calibration."""

    T_robot_flange: Matrix4
    T_robot_camera: Matrix4 | None = None


class TrajectoryPoses(Strict):
    """Store these poses as the project's trajectory (what POST /trajectory returns)."""

    poses: list[TrajectoryPoseIn] = Field(max_length=MAX_TRAJECTORY_POSES)


# PUT /projects/{pid}/trajectory: the body of POST /trajectory (planned, then stored) or poses
TrajectoryStore = TrajectoryRequest | TrajectoryPoses


class TrajectoryPoseOut(Strict):
    T_robot_flange: Matrix4Out
    T_robot_camera: Matrix4Out


class StoredTrajectory(Strict):
    """The stored trajectory: the request it was planned from (None: poses given), its poses
    (none stored: empty), and the project row's version (If-Match of the next PUT)."""

    request: dict[str, Any] | None
    poses: list[TrajectoryPoseOut]
    version: int
