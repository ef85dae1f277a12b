"""Bodies of the labelling routes (CONTRACT section 3 "Labelling")."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from backend.schemas import Public

Matrix4 = list[list[float]]
Point3 = list[float]


class Strict(BaseModel):
    # NaN and infinities (JSON extensions that the parser accepts) are 422 at their field
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class CameraCreate(Strict):
    width: int = Field(gt=0, le=20000)
    height: int = Field(gt=0, le=20000)
    fx: float
    fy: float
    cx: float
    cy: float
    dist: list[float] | None = None
    name: str = ""


class CameraUpdate(Strict):
    name: str | None = None
    width: int | None = Field(default=None, gt=0, le=20000)
    height: int | None = Field(default=None, gt=0, le=20000)
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    dist: list[float] | None = None


class CameraPublic(Public):
    id: int
    project_id: int
    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: list[float]


class CalibrationSet(Strict):
    T_robot_tracker: Matrix4 | None = None
    T_flange_camera: Matrix4 | None = None
    table_z: float = 0.0


class CalibrationPublic(BaseModel):
    T_robot_tracker: Matrix4
    T_flange_camera: Matrix4
    table_z: float
    info: dict[str, Any] = {}


class TrackerCalibrationRequest(Strict):
    tracker_points: list[Point3] = Field(min_length=1)
    robot_points: list[Point3] = Field(min_length=1)


class TrackerCalibrationResult(BaseModel):
    T_robot_tracker: Matrix4
    rms_error: float


class HandEyeRequest(Strict):
    """Checkerboard views: the robot pose of each view, and either the board pose seen by the
    camera or the board's inner corners in the image (then solvePnP with the camera's intrinsics).
    """

    T_robot_flange: list[Matrix4] = Field(min_length=3)
    T_camera_board: list[Matrix4] | None = None
    corners_px: list[list[list[float]]] | None = None
    camera_id: int | None = None
    board_cols: int | None = Field(default=None, gt=1)
    board_rows: int | None = Field(default=None, gt=1)
    square_m: float | None = Field(default=None, gt=0)


class HandEyeResult(BaseModel):
    T_flange_camera: Matrix4
    rotation_error_deg: float
    translation_error_m: float
    reprojection_rms_px: float | None = None


class IntrinsicsRequest(Strict):
    """Checkerboard corner detections (one list of inner corners per view) and the board."""

    corners_px: list[list[list[float]]] = Field(min_length=3)
    board_cols: int = Field(gt=1)
    board_rows: int = Field(gt=1)
    square_m: float = Field(gt=0)
    width: int = Field(gt=0)
    height: int = Field(gt=0)


class TrajectoryRequest(Strict):
    center: list[float]
    axes: list[float]
    zenith: list[float]
    azimuth: list[float]
    count: int = Field(ge=1, le=10000)


class TrajectoryPoseOut(BaseModel):
    T_robot_camera: Matrix4
    T_robot_flange: Matrix4


class TrajectoryResult(BaseModel):
    poses: list[TrajectoryPoseOut]


class ImageMeta(Strict):
    camera_id: int | None = None
    T_robot_flange: Matrix4 | None = None
    file_name: str | None = None


class ImageUpdate(Strict):
    camera_id: int | None = None
    T_robot_flange: Matrix4 | None = None


class ImagePublic(Public):
    id: int
    project_id: int
    camera_id: int | None
    file_name: str
    width: int
    height: int
    sha256: str
    media_type: str
    T_robot_flange: Matrix4 | None
    created_at: datetime


class ImportResult(BaseModel):
    images: list[ImagePublic]


class InstanceCreate(Strict):
    category: str
    diameter: float = Field(gt=0, le=0.2, description="m")
    frame: Literal["tracker", "robot"] = "robot"
    points: list[Point3] = Field(min_length=2)


class InstanceUpdate(Strict):
    category: str | None = None
    diameter: float | None = Field(default=None, gt=0, le=0.2)
    frame: Literal["tracker", "robot"] | None = None
    points: list[Point3] | None = Field(default=None, min_length=2)


class InstancePublic(Public):
    id: int
    project_id: int
    category: str
    diameter: float
    frame: str
    points: list[Point3]


UV_POINTS = (
    "[u, v] px in the image's stored grid; a point may lie up to a tenth of the image's larger "
    "side (at least 32 px) outside it, and at least one inside it"
)


class AnnotationCreate(Strict):
    category: str
    width_px: float = Field(gt=0, le=1000)
    points: list[list[float]] = Field(min_length=2, description=UV_POINTS)


class AnnotationUpdate(Strict):
    category: str | None = None
    width_px: float | None = Field(default=None, gt=0, le=1000)
    points: list[list[float]] | None = Field(default=None, min_length=2, description=UV_POINTS)


class AnnotationPublic(Public):
    id: int
    project_id: int
    image_id: int
    category: str
    width_px: float
    points: list[list[float]]


class MaskPublic(Public):
    id: int
    image_id: int
    source: str
    instance_id: int | None
    annotation_id: int | None
    category: str
    origin: str
    rle: dict[str, Any]
    area: int
    bbox: list[float]
    score: float | None
    correction: str
    model: str | None
    weights_sha256: str | None
    job_id: int | None
    info: dict[str, Any]


class MaskEdit(Strict):
    """A person's mask for one DLO in one image: wins over the machine's in exports."""

    source: Literal["instance", "annotation"]
    source_id: int
    rle: dict[str, Any] | None = None
    polygon: list[list[float]] | None = None


class CorrectRequest(Strict):
    """Interactive correction: annotation ids of the image (default all), or ad-hoc clicks."""

    annotation_ids: list[int] | None = None
    points: list[list[float]] | None = Field(default=None, description=UV_POINTS)
    width_px: float | None = Field(default=None, gt=0, le=1000)
    correction: Literal["cnn", "none"] = "cnn"
    save: bool = False


class _CocoPart(BaseModel):
    model_config = ConfigDict(extra="allow")  # COCO files carry more than is read here


class CocoImage(_CocoPart):
    id: int
    file_name: str | None = None
    width: int
    height: int


class CocoCategory(_CocoPart):
    id: int
    name: str


class CocoAnnotation(_CocoPart):
    id: int | None = None
    image_id: int
    category_id: int | None = None
    segmentation: Any = None  # polygons or RLE: decoded (and judged) by the import


class CocoGroundTruth(_CocoPart):
    """The parts of a COCO instance-segmentation file that a ground-truth import reads."""

    images: list[CocoImage] = []
    categories: list[CocoCategory] = []
    annotations: list[CocoAnnotation]


# --- jobs ------------------------------------------------------------------------------------
class LabelJobParams(BaseModel):
    """`label`: project every instance into every image, correct, and make the masks. The
    job's options and their defaults (the route validates a request by it, the job its stored
    parameters)."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["label"]
    correction: Literal["cnn", "none"] = "cnn"
    image_ids: list[int] | None = Field(default=None, description="only these images")
    refine: bool = Field(default=True, description="multi-view refinement (with cnn)")
    refine_rounds: int = Field(
        default=2,
        ge=1,
        le=5,
        description="correct-and-refine rounds (later rounds correct the refined projections)",
    )
    refine_extra_rounds: int = Field(
        default=2,
        ge=0,
        le=5,
        description="up to this many more rounds while the last one still moved the refined "
        "projections by more than 3 px (90th percentile; large calibration or touch errors)",
    )
    refine_views: int = Field(
        default=8,
        ge=0,
        le=100000,
        description="with refinement, run the CNN on at most this many views spread over the "
        "recording (0: all); every view's masks come from the refined geometry",
    )
    polish: bool = Field(
        default=True,
        description="with refinement, correct every view once more by the CNN from the refined "
        "geometry and draw its masks from that (false: the refined 3D tube masks)",
    )
