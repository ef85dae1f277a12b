"""Bodies of the planning routes (CONTRACT sections 2 and 3 "Planning").

Every bound here is in /openapi.json (docs/LIMITS.md): the model's parameter ranges and valid
actions (CONTRACT section 2), shapes of at most MAX_SHAPE_POINTS finite [x, y] points on the
table, seeds 0 .. 2^63-1."""

from __future__ import annotations

import math
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, JsonValue, computed_field

from backend.schemas import Name, Public, Seed
from backend.schemas_labeling import CameraIntrinsics, Matrix4

MAX_SHAPE_POINTS = 1_000  # points of one polyline (it is resampled to 16 nodes)
MAX_TABLE = 10.0  # |x|, |y| of a shape's point on the table, m
TableXY = Annotated[float, Field(ge=-MAX_TABLE, le=MAX_TABLE, allow_inf_nan=False)]
XY = Annotated[list[TableXY], Field(min_length=2, max_length=2)]
Shape = Annotated[
    list[XY],
    Field(min_length=2, max_length=MAX_SHAPE_POINTS, description="[[x, y], ...] m, >= 2 points"),
]
ShapeOut = list[list[float]]


class Strict(BaseModel):
    # NaN and infinities (JSON extensions that the parser accepts) are 422 at their field
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Params(Strict):
    kd: float = Field(ge=1.0, le=30.0, description="N*s/m")
    kb: float = Field(ge=0.05, le=1.5, description="N*m/rad")
    length: float = Field(ge=0.15, le=0.50, description="m")
    mass: float = Field(ge=0.01, le=0.10, description="kg")


class Action(Strict):
    edge: int = Field(ge=0, le=14)
    dx: float = Field(ge=-0.1, le=0.1, description="m; sqrt(dx^2 + dy^2) <= 0.10")
    dy: float = Field(ge=-0.1, le=0.1, description="m; sqrt(dx^2 + dy^2) <= 0.10")
    dtheta: float = Field(ge=-math.pi / 4, le=math.pi / 4, description="rad")


# the schema's examples: valid requests whose limits the schema cannot state (arc lengths)
STRAIGHT_30CM: JsonValue = [[0.3 + 0.02 * k, 0.0] for k in range(16)]  # 0.30 m along x
BENT_30CM: JsonValue = [[0.3 + 0.02 * k, 0.001 * k] for k in range(16)]
PARAMS_EXAMPLE: JsonValue = {"kd": 5.0, "kb": 0.5, "length": 0.3, "mass": 0.05}
ACTION_EXAMPLE: JsonValue = {"edge": 7, "dx": 0.02, "dy": 0.03, "dtheta": 0.2}


class SimulateRequest(Strict):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {"shape": STRAIGHT_30CM, "action": ACTION_EXAMPLE, "params": PARAMS_EXAMPLE}
            ]
        }
    )
    shape: Shape
    action: Action
    params: Params


class ModelInfo(BaseModel):
    name: str
    kind: str
    weights_sha256: str | None = None


class ShapeResult(BaseModel):
    shape: ShapeOut
    model: ModelInfo


class Observation(Strict):
    initial: Shape
    action: Action
    final: Shape


class EstimateRequest(Strict):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "observations": [
                        {"initial": STRAIGHT_30CM, "action": ACTION_EXAMPLE, "final": STRAIGHT_30CM}
                    ],
                    "length": 0.3,
                    "mass": 0.05,
                    "method": "grid",
                }
            ]
        }
    )
    observations: list[Observation] = Field(min_length=1, max_length=200)
    length: float = Field(ge=0.15, le=0.50)
    mass: float = Field(ge=0.01, le=0.10)
    method: Literal["gradient", "grid"] = "gradient"


class BestActionRequest(Strict):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "shape": STRAIGHT_30CM,
                    "target": BENT_30CM,
                    "params": PARAMS_EXAMPLE,
                    "restarts": 1,
                    "steps": 5,
                }
            ]
        }
    )
    shape: Shape
    target: Shape
    params: Params
    horizon: int = Field(default=1, ge=1, le=3)
    restarts: int = Field(default=4, ge=1, le=32)
    steps: int = Field(default=50, ge=0, le=500)
    seed: Seed = 0


class Pose2D(BaseModel):
    x: float
    y: float
    yaw: float


class BestActionResult(BaseModel):
    action: dict[str, Any]
    predicted: ShapeOut
    predicted_error: float
    grasp_before: Pose2D
    grasp_after: Pose2D
    horizon: int
    sequence_error: float | None
    candidates: list[dict[str, Any]]
    model: ModelInfo
    seconds: float


class PerceiveMeta(Strict):
    intrinsics: CameraIntrinsics
    T_robot_camera: Matrix4
    table_z: float = Field(default=0.0, ge=-100, le=100, description="m")
    previous: Shape | None = None


RGB = Annotated[list[Annotated[int, Field(ge=0, le=255)]], Field(min_length=3, max_length=3)]


class ColourKey(Strict):
    """The colours of an RGB observation: the DLO's against the table's (docs/CONTRACT.md 5.5)."""

    dlo: RGB = Field(description="[r, g, b] 0-255: the DLO's colour")
    table: RGB = Field(description="[r, g, b] 0-255: the table's colour")


class SessionCreate(Strict):
    name: Name = ""
    project_id: int | None = Field(
        default=None, ge=1, le=2**63 - 1, description="the project whose members see it"
    )
    length: float = Field(ge=0.15, le=0.50)
    mass: float = Field(ge=0.01, le=0.10)
    kd: float | None = Field(default=None, ge=1.0, le=30.0)
    kb: float | None = Field(default=None, ge=0.05, le=1.5)
    observations: list[Observation] | None = Field(
        default=None, max_length=200, description="estimate kd, kb"
    )
    target: Literal["I", "L", "S", "U"] | Shape = "U"
    target_centre: XY | None = None
    target_angle: float = Field(default=0.0, ge=-2 * math.pi, le=2 * math.pi, description="rad")
    horizon: int = Field(default=1, ge=1, le=3)
    # sessions that learn (docs/CONTRACT.md 5.5)
    learn: bool = Field(default=True, description="re-estimate kd, kb after every executed step")
    explore: int = Field(
        default=0, ge=0, le=10, description="informative actions first (to tell kb/kd apart)"
    )
    hold_margin: float = Field(
        default=0.0005, ge=0.0, le=0.05, description="m: hold unless predicted to gain this much"
    )
    tolerance: float = Field(
        default=0.005, ge=0.0, le=0.1, description="m: reached when the error is under it"
    )
    table_z: float | None = Field(
        default=None, ge=-10.0, le=10.0, description="m: the table plane (null: 0)"
    )
    approach_height: float = Field(
        default=0.05, ge=0.0, le=0.5, description="m: pre-grasp and retreat above the grasp"
    )
    diameter: float = Field(default=0.01, ge=0.001, le=0.05, description="m: the DLO's")
    colour_key: ColourKey | None = Field(
        default=None, description="the DLO's and table's colours, for RGB observations"
    )
    segmenter_id: int | None = Field(
        default=None,
        ge=1,
        le=2**63 - 1,
        description="a segmenter (of a project the caller may read) that segments the RGB "
        "observations (kind image) instead of the colour key",
    )


class SessionPublic(Public):
    id: int
    name: str
    project_id: int | None = None
    length: float
    mass: float
    kd: float
    kb: float
    params_source: str
    estimation: dict[str, Any]
    target_kind: str
    target: ShapeOut
    options: dict[str, Any]
    status: str = "active"
    segmenter_id: int | None = None
    created_at: datetime


class ObservationPost(Strict):
    model_config = ConfigDict(
        json_schema_extra={"examples": [{"shape": STRAIGHT_30CM, "plan": False}]}
    )
    shape: Shape
    plan: bool = True
    executed_action: Action | None = Field(
        default=None,
        description="the action that ran since the last step (default: the last step's; "
        "null: none ran)",
    )


class ObservationMeta(Strict):
    """`meta` of a multipart observation: what `file` is and how to map its pixels."""

    kind: Literal["mask", "image", "cloud"] = Field(
        default="mask",
        description="file: a binary mask PNG, an RGB photo (PNG/JPEG, segmented by the colour "
        "key) or a point cloud (PLY, JSON or XYZ, robot frame)",
    )
    intrinsics: CameraIntrinsics
    T_robot_camera: Matrix4
    table_z: float | None = Field(
        default=None, ge=-100, le=100, description="m (null: the session's; a cloud's is fitted)"
    )
    previous: Shape | None = Field(
        default=None, description="orients node 0 (default: the last step's, else smaller x)"
    )
    colour_key: ColourKey | None = Field(
        default=None, description="for kind image (default: the session's)"
    )
    plan: bool = True
    executed_action: Action | None = Field(
        default=None,
        description="the action that ran since the last step (default: the last step's; "
        "null: none ran)",
    )


class StepEstimate(BaseModel):
    kd: float
    kb: float
    ratio: float
    ratio_uncertainty: float | None = Field(description="1-sigma of log(kb/kd); null: unknown")
    n_observations: int
    loss: float | None = Field(description="m: mean node distance at the estimate")
    source: str


class StepPublic(Public):
    id: int
    index: int
    observed: ShapeOut
    error: float
    action: dict[str, Any] | None
    predicted: ShapeOut | None
    predicted_error: float | None
    info: dict[str, Any]
    estimate: StepEstimate | None = None
    executed_action: dict[str, Any] | None = None
    hold_reason: str | None = None
    observation: dict[str, Any] | None = Field(
        default=None,
        description="what the session saw in a mask, photo or cloud: kind, size [w, h], the "
        "mask (COCO RLE), the line graph's dense_px, length m, table_z; null for a shape",
    )

    @computed_field  # type: ignore[prop-decorator]
    @property
    def plan(self) -> dict[str, Any] | None:
        """The gripper's poses for the action (CONTRACT "Planning sessions": `plan`; null
        without an action): as planned with the session's table, approach and diameter, or
        (a step planned before those settings) on the table plane z = 0."""
        if self.action is None:
            return None
        if self.info.get("plan"):
            return self.info["plan"]
        from workers.planning.grasp import plan_poses

        return plan_poses(self.observed, self.action)


class DatasetCreate(Strict):
    name: Name = ""
    n: int = Field(default=200_000, ge=1, le=5_000_000)
    seed: Seed = 0
    shard_size: int = Field(default=10_000, ge=100, le=1_000_000)
    chunks: int = Field(default=1, ge=1, le=256, description="queue tasks to fan out over")


class DatasetPublic(Public):
    id: int
    name: str
    n_samples: int
    seed: int
    shard_size: int
    path: str
    status: str
    job_id: int | None
    manifest: dict[str, Any]


class ExperimentCreate(Strict):
    lengths: list[Annotated[float, Field(ge=0.15, le=0.50)]] = Field(
        default_factory=lambda: [0.30, 0.44], min_length=1, max_length=4, description="m"
    )
    shapes: str = Field(default="ILSU", pattern="^[ILSU]{1,4}$")
    steps: int = Field(default=10, ge=1, le=50)
    seed: Seed = 0
    horizon: int = Field(default=1, ge=1, le=3)
