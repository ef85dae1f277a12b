"""Bodies of the scene routes (docs/SCENE.md): the stored recording trajectory. The scenes
themselves are plain JSON documents (their format is docs/SCENE.md's), not pydantic models."""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import ConfigDict, Field, JsonValue, model_validator

from backend.schemas_labeling import (
    Angle,
    Matrix4,
    Matrix4Out,
    Point3,
    Strict,
    TrajectoryRequest,
)

MAX_TRAJECTORY_POSES = 10_000  # as TrajectoryRequest.count
REQUEST_FIELDS = tuple(TrajectoryRequest.model_fields)  # center, axes, zenith, azimuth, count
Axes = Annotated[
    list[Annotated[float, Field(ge=0, le=100)]],
    Field(min_length=3, max_length=3, description="semi-axes a, b, c (m)"),
]
AngleRange = Annotated[list[Angle], Field(min_length=2, max_length=2)]
EYE: JsonValue = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
]


class TrajectoryPoseIn(Strict):
    """A pose of the trajectory: the flange's (stored). T_robot_camera may be sent back as POST
    /trajectory gave it; it is recomputed from the flange pose and the calibration."""

    T_robot_flange: Matrix4
    T_robot_camera: Matrix4 | None = None


class TrajectoryStore(Strict):
    """PUT /projects/{pid}/trajectory: either the body of POST /trajectory (center, axes,
    zenith, azimuth, count: planned with the project's hand-eye calibration, then stored) or
    `poses` (as POST /trajectory returns them, or a robot cell's own), not both."""

    model_config = ConfigDict(
        extra="forbid",
        allow_inf_nan=False,
        json_schema_extra={
            "examples": [
                {
                    "center": [0.5, 0.0, 0.0],
                    "axes": [0.3, 0.3, 0.3],
                    "zenith": [0.3, 0.6],
                    "azimuth": [0.0, 1.0],
                    "count": 3,
                },
                {"poses": [{"T_robot_flange": EYE}]},
            ]
        },
    )
    center: Point3 | None = None
    axes: Axes | None = None
    zenith: AngleRange | None = None
    azimuth: AngleRange | None = None
    count: int | None = Field(default=None, ge=1, le=MAX_TRAJECTORY_POSES)
    poses: list[TrajectoryPoseIn] | None = Field(default=None, max_length=MAX_TRAJECTORY_POSES)

    @model_validator(mode="after")
    def _one_form(self) -> TrajectoryStore:
        given = [f for f in REQUEST_FIELDS if getattr(self, f) is not None]
        if self.poses is not None and given:
            raise ValueError(f"poses: give poses or the request's fields, not both ({given})")
        if self.poses is None and len(given) < len(REQUEST_FIELDS):
            missing = [f for f in REQUEST_FIELDS if f not in given]
            raise ValueError(f"{missing[0]}: required (the request's fields, or poses)")
        return self

    def request(self) -> dict[str, Any] | None:
        """The POST /trajectory body given (None where poses are)."""
        return None if self.poses is not None else self.model_dump(include=set(REQUEST_FIELDS))


class TrajectoryPoseOut(Strict):
    T_robot_flange: Matrix4Out
    T_robot_camera: Matrix4Out


class StoredTrajectory(Strict):
    """The stored trajectory: the request it was planned from (None: poses given), its poses
    (none stored: empty), and the project row's version (If-Match of the next PUT)."""

    request: dict[str, Any] | None
    poses: list[TrajectoryPoseOut]
    version: int
