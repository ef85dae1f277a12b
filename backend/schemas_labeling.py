"""Bodies of the labelling routes (CONTRACT section 3 "Labelling").

Every bound here is in /openapi.json (docs/LIMITS.md lists them): lengths are their column's,
lists are capped, numbers finite and in physical ranges. Update bodies take the fields given;
a field that cannot be null is a 422 when sent as null (leave it out to keep it)."""

from __future__ import annotations

import math
from datetime import datetime
from typing import Annotated, Any, ClassVar, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from backend.schemas import (
    MAX_ID,
    Category,
    Id,
    Name,
    Public,
    no_null_branches,
    not_null,
)
from workers.labeling.calibration import MIN_BOARD_CORNERS

MAX_POINTS = 10_000  # points of one instance, annotation, polygon or click list
MAX_VIEWS = 1_000  # calibration views (poses, boards) in one request
MAX_CORNERS = 10_000  # board corners of one view
MAX_SIDE = 20_000  # an image's (a camera's) width or height, px
MAX_METRES = 1_000.0  # a coordinate or translation in the robot or tracker frame, m
MAX_PX = 25_000.0  # a pixel coordinate (the image plus the margin check_uv allows)
MAX_RLE_COUNTS = 4_000_000  # characters of a compressed RLE, or runs of an uncompressed one
IDENTITY = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]

Metres = Annotated[float, Field(ge=-MAX_METRES, le=MAX_METRES, allow_inf_nan=False)]
Pixel = Annotated[float, Field(ge=-MAX_PX, le=MAX_PX, allow_inf_nan=False)]
Side = Annotated[int, Field(ge=1, le=MAX_SIDE)]
# 4 rows of 4 finite numbers (rotation entries and translations in m); orthonormality and the
# last row [0, 0, 0, 1] are checked in code (CONTRACT section 1: 422)
ROW4_SCHEMA = {
    "type": "array",
    "minItems": 4,
    "maxItems": 4,
    "items": {"type": "number", "minimum": -MAX_METRES, "maximum": MAX_METRES},
}


def _shape_4x4(matrix: list[list[float]]) -> list[list[float]]:
    """ValueError naming the shape unless 4 rows of 4 (the schema says so too: minItems and
    maxItems 4 at both levels)."""
    if len(matrix) != 4 or any(len(row) != 4 for row in matrix):
        widths = sorted({len(row) for row in matrix})
        raise ValueError(f"expected shape (4, 4), got {len(matrix)} rows of {widths} numbers")
    return matrix


Matrix4 = Annotated[
    list[list[Metres]],
    AfterValidator(_shape_4x4),
    Field(
        examples=[IDENTITY],
        json_schema_extra={"minItems": 4, "maxItems": 4, "items": ROW4_SCHEMA},
    ),
]
Matrix4Out = list[list[float]]
Point3 = Annotated[list[Metres], Field(min_length=3, max_length=3)]
UV = Annotated[list[Pixel], Field(min_length=2, max_length=2)]
Corners = Annotated[list[UV], Field(min_length=1, max_length=MAX_CORNERS)]


class Strict(BaseModel):
    # NaN and infinities (JSON extensions that the parser accepts) are 422 at their field
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class StrictUpdate(Strict):
    """An update body: the fields given change; null only where the field may be null (the
    fields in NOT_NULL may be left out, but null is a 422 naming them)."""

    model_config = ConfigDict(
        extra="forbid", allow_inf_nan=False, json_schema_extra=no_null_branches
    )
    NOT_NULL: ClassVar[tuple[str, ...]] = ()


Focal = Annotated[float, Field(gt=0, le=1e6, description="px")]
Centre = Annotated[
    float,
    Field(
        ge=-MAX_SIDE / 2,
        le=1.5 * MAX_SIDE,
        description="px; within the image widened by half its size on each side",
    ),
]
Dist = Annotated[
    list[Annotated[float, Field(ge=-1e3, le=1e3)]],
    Field(min_length=5, max_length=5, description="[k1, k2, p1, p2, k3]"),
]


class CameraIntrinsics(Strict):
    """Intrinsics JSON (CONTRACT section 1); the principal point is checked against the size."""

    width: Side
    height: Side
    fx: Focal
    fy: Focal
    cx: Centre
    cy: Centre
    dist: Dist | None = None

    @model_validator(mode="after")
    def _centre_in_image(self) -> CameraIntrinsics:
        check_principal_point(self.width, self.height, self.cx, self.cy)
        return self


def check_principal_point(width: int, height: int, cx: float, cy: float) -> None:
    """ValueError ("cx: ...") unless (cx, cy) lies within the image widened by half its size."""
    for name, c, side in (("cx", cx, width), ("cy", cy, height)):
        if not -side / 2 <= c <= 1.5 * side:
            raise ValueError(
                f"{name}: {c:g} px is not within [{-side / 2:g}, {1.5 * side:g}] "
                f"for an image {side} px {'wide' if name == 'cx' else 'high'}"
            )


class CameraCreate(CameraIntrinsics):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [{"width": 640, "height": 480, "fx": 600, "fy": 600, "cx": 320, "cy": 240}]
        }
    )
    name: Name = ""


class CameraUpdate(StrictUpdate):
    """The fields given change; `dist: null` resets the distortion to zeros."""

    NOT_NULL = ("name", "width", "height", "fx", "fy", "cx", "cy")
    name: Name | None = None
    width: Side | None = None
    height: Side | None = None
    fx: Focal | None = None
    fy: Focal | None = None
    cx: Centre | None = None
    cy: Centre | None = None
    dist: Dist | None = None
    refuse_null = not_null(*NOT_NULL)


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


IF_VERSION = (
    "the version this change was made on (as If-Match): 409 when the row is at another one; "
    "left out, the change applies to the current row (docs/CONCURRENCY.md)"
)


class CalibrationSet(Strict):
    T_robot_tracker: Matrix4 | None = None
    T_flange_camera: Matrix4 | None = None
    table_z: float = Field(default=0.0, ge=-100, le=100, description="m")
    version: int | None = Field(default=None, ge=1, le=2**63 - 1, description=IF_VERSION)


class CalibrationPublic(BaseModel):
    T_robot_tracker: Matrix4Out
    T_flange_camera: Matrix4Out
    table_z: float
    info: dict[str, Any] = {}
    version: int = Field(description="the project row's version (If-Match of a PUT)")


class TrackerCalibrationRequest(Strict):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "tracker_points": [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]],
                    "robot_points": [[0.5, 0, 0], [0.6, 0, 0], [0.5, 0.1, 0], [0.5, 0, 0.1]],
                }
            ]
        }
    )
    tracker_points: list[Point3] = Field(min_length=3, max_length=MAX_POINTS)
    robot_points: list[Point3] = Field(min_length=3, max_length=MAX_POINTS)


class TrackerCalibrationResult(BaseModel):
    T_robot_tracker: Matrix4Out
    rms_error: float
    residuals: list[float] = Field(
        default=[], description="each pair's distance (m) between T @ tracker point and robot point"
    )


class HandEyeRequest(Strict):
    """Checkerboard views: the robot pose of each view, and either the board pose seen by the
    camera or the board's inner corners in the image (then solvePnP with the camera's intrinsics).
    """

    T_robot_flange: list[Matrix4] = Field(min_length=3, max_length=MAX_VIEWS)
    T_camera_board: list[Matrix4] | None = Field(default=None, max_length=MAX_VIEWS)
    corners_px: list[Corners] | None = Field(default=None, max_length=MAX_VIEWS)
    camera_id: Id | None = None
    board_cols: int | None = Field(default=None, gt=1, le=100)
    board_rows: int | None = Field(default=None, gt=1, le=100)
    square_m: float | None = Field(default=None, gt=0, le=1)


class HandEyeResult(BaseModel):
    T_flange_camera: Matrix4Out
    rotation_error_deg: float
    translation_error_m: float
    reprojection_rms_px: float | None = None


class IntrinsicsRequest(Strict):
    """Checkerboard corner detections (one list of inner corners per view) and the board."""

    corners_px: list[Corners] = Field(min_length=3, max_length=MAX_VIEWS)
    board_cols: int = Field(gt=1, le=100)
    board_rows: int = Field(gt=1, le=100)
    square_m: float = Field(gt=0, le=1)
    width: Side
    height: Side


class BoardPhotos(BaseModel):
    """The board in checkerboard photos (POST .../cameras/calibrate/photos, with the photos as
    `files`): its inner-corner grid and square size, and the new camera's name. (The form's
    other fields are ignored here: `files` is the route's own parameter.)"""

    model_config = ConfigDict(extra="ignore", allow_inf_nan=False)

    board_cols: int = Field(ge=MIN_BOARD_CORNERS, le=100, description="inner corners along a row")
    board_rows: int = Field(
        ge=MIN_BOARD_CORNERS, le=100, description="inner corners along a column"
    )
    square_m: float = Field(gt=0, le=1, description="m")
    name: Name = "calibrated"


Angle = Annotated[float, Field(ge=-10 * math.pi, le=10 * math.pi, description="rad")]


class TrajectoryRequest(Strict):
    center: Point3
    axes: Annotated[
        list[Annotated[float, Field(ge=0, le=100)]],
        Field(min_length=3, max_length=3, description="semi-axes a, b, c (m)"),
    ]
    zenith: Annotated[list[Angle], Field(min_length=2, max_length=2)]
    azimuth: Annotated[list[Angle], Field(min_length=2, max_length=2)]
    count: int = Field(ge=1, le=10000)


class TrajectoryPoseOut(BaseModel):
    T_robot_camera: Matrix4Out
    T_robot_flange: Matrix4Out


class TrajectoryResult(BaseModel):
    poses: list[TrajectoryPoseOut]


RECORDING_ID = (
    "a recording of this project (POST /projects/{pid}/recordings); left out or null: the "
    "project's default recording"
)


class ImageMeta(Strict):
    camera_id: Id | None = None
    T_robot_flange: Matrix4 | None = None
    file_name: str | None = Field(default=None, min_length=1, max_length=500)
    recording_id: Id | None = Field(default=None, description=RECORDING_ID)


class ImageUpdate(Strict):
    """The fields given change; null clears the camera or the pose (or the recording: the
    project's default one)."""

    camera_id: Id | None = None
    T_robot_flange: Matrix4 | None = None
    recording_id: Id | None = Field(default=None, description=RECORDING_ID)


class ImagePublic(Public):
    id: int
    project_id: int
    camera_id: int | None
    file_name: str
    width: int
    height: int
    sha256: str
    media_type: str
    T_robot_flange: Matrix4Out | None
    recording_id: int | None = None
    created_at: datetime


class ImportResult(BaseModel):
    images: list[ImagePublic]


class InstanceCreate(Strict):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "category": "dlo",
                    "diameter": 0.01,
                    "frame": "robot",
                    "points": [[0.4, -0.1, 0.01], [0.45, 0.0, 0.01], [0.5, 0.1, 0.01]],
                }
            ]
        }
    )
    category: Category
    diameter: float = Field(gt=0, le=0.2, description="m")
    frame: Literal["tracker", "robot"] = "robot"
    points: list[Point3] = Field(min_length=2, max_length=MAX_POINTS)
    recording_id: Id | None = Field(default=None, description=RECORDING_ID)


class InstanceUpdate(StrictUpdate):
    """The fields given change; none of them but `version` may be null (422: leave a field out
    to keep it)."""

    NOT_NULL = ("category", "diameter", "frame", "points")
    category: Category | None = None
    diameter: float | None = Field(default=None, gt=0, le=0.2)
    frame: Literal["tracker", "robot"] | None = None
    points: list[Point3] | None = Field(default=None, min_length=2, max_length=MAX_POINTS)
    recording_id: Id | None = Field(default=None, description=RECORDING_ID)
    refuse_null = not_null(*NOT_NULL)
    version: int | None = Field(default=None, ge=1, le=2**63 - 1, description=IF_VERSION)


class InstancePublic(Public):
    id: int
    project_id: int
    category: str
    diameter: float
    frame: str
    points: list[list[float]]
    recording_id: int | None = None
    version: int


UV_POINTS = (
    "[u, v] px in the image's stored grid; a point may lie up to a tenth of the image's larger "
    "side (at least 32 px) outside it, and at least one inside it"
)


class AnnotationCreate(Strict):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [{"category": "dlo", "width_px": 3, "points": [[2, 2], [12, 8], [25, 15]]}]
        }
    )
    category: Category
    width_px: float = Field(gt=0, le=1000)
    points: list[UV] = Field(min_length=2, max_length=MAX_POINTS, description=UV_POINTS)


class AnnotationUpdate(StrictUpdate):
    """The fields given change; none of them but `version` may be null (422: leave a field out
    to keep it)."""

    NOT_NULL = ("category", "width_px", "points")
    category: Category | None = None
    width_px: float | None = Field(default=None, gt=0, le=1000)
    points: list[UV] | None = Field(
        default=None, min_length=2, max_length=MAX_POINTS, description=UV_POINTS
    )
    refuse_null = not_null(*NOT_NULL)
    version: int | None = Field(default=None, ge=1, le=2**63 - 1, description=IF_VERSION)


class AnnotationPublic(Public):
    id: int
    project_id: int
    image_id: int
    category: str
    width_px: float
    points: list[list[float]]
    version: int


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
    review: str = Field(default="pending", description='"pending" | "accepted" | "rejected"')
    reviewed_by: int | None = None
    reviewed_at: datetime | None = None
    version: int


class RleIn(Strict):
    """COCO RLE of one mask: `size` [h, w] (the image's: checked before decoding) and `counts`
    (the compressed string, or the uncompressed runs)."""

    size: Annotated[list[Side], Field(min_length=2, max_length=2, description="[h, w]")]
    counts: (
        Annotated[str, Field(min_length=1, max_length=MAX_RLE_COUNTS)]
        | Annotated[
            list[Annotated[int, Field(ge=0, le=MAX_SIDE * MAX_SIDE)]],
            Field(min_length=1, max_length=MAX_RLE_COUNTS),
        ]
    )

    @model_validator(mode="after")
    def _runs_cover_the_mask(self) -> RleIn:
        if isinstance(self.counts, list) and sum(self.counts) != self.size[0] * self.size[1]:
            raise ValueError(
                f"counts: the runs add up to {sum(self.counts)} pixels, not h * w = "
                f"{self.size[0] * self.size[1]}"
            )
        return self


Polygon = Annotated[list[UV], Field(min_length=3, max_length=MAX_POINTS)]


class MaskEdit(Strict):
    """A person's mask for one DLO in one image: wins over the machine's in exports."""

    source: Literal["instance", "annotation"]
    source_id: Id
    rle: RleIn | None = None
    polygon: Polygon | None = None
    version: int | None = Field(default=None, ge=1, le=2**63 - 1, description=IF_VERSION)


class MaskUpdate(Strict):
    """A person's mask redrawn: RLE or polygon, as in MaskEdit."""

    rle: RleIn | None = None
    polygon: Polygon | None = None
    version: int | None = Field(default=None, ge=1, le=2**63 - 1, description=IF_VERSION)


class CorrectRequest(Strict):
    """Interactive correction: annotation ids of the image (default all), or ad-hoc clicks."""

    annotation_ids: list[Id] | None = Field(default=None, max_length=MAX_POINTS)
    points: list[UV] | None = Field(default=None, max_length=MAX_POINTS, description=UV_POINTS)
    width_px: float | None = Field(default=None, gt=0, le=1000)
    correction: Literal["cnn", "none"] = "cnn"
    save: bool = False


class _CocoPart(BaseModel):
    model_config = ConfigDict(extra="allow")  # COCO files carry more than is read here


MAX_COCO_ITEMS = 100_000  # images, categories or annotations of one ground-truth file
CocoId = Annotated[int, Field(ge=-MAX_ID, le=MAX_ID)]


class CocoImage(_CocoPart):
    id: CocoId
    file_name: str | None = Field(default=None, max_length=500)
    width: Side
    height: Side


class CocoCategory(_CocoPart):
    id: CocoId
    name: Category


class CocoAnnotation(_CocoPart):
    # stored as the mask's external id (a BigInteger column)
    id: Annotated[int, Field(ge=-MAX_ID - 1, le=MAX_ID)] | None = None
    image_id: CocoId
    category_id: CocoId | None = None
    segmentation: Any = None  # polygons or RLE: sized against the image, then decoded


class CocoGroundTruth(_CocoPart):
    """The parts of a COCO instance-segmentation file that a ground-truth import reads."""

    images: list[CocoImage] = Field(default=[], max_length=MAX_COCO_ITEMS)
    categories: list[CocoCategory] = Field(default=[], max_length=MAX_COCO_ITEMS)
    annotations: list[CocoAnnotation] = Field(max_length=MAX_COCO_ITEMS)


# --- jobs ------------------------------------------------------------------------------------
class LabelJobParams(BaseModel):
    """`label`: project every instance into every image, correct, and make the masks. The
    job's options and their defaults (the route validates a request by it, the job its stored
    parameters)."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["label"]
    correction: Literal["cnn", "none"] = "cnn"
    image_ids: list[Id] | None = Field(
        default=None, max_length=100_000, description="only these images"
    )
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
    segmenter: Id | Literal["active"] | None = Field(
        default=None,
        description="a segmenter of this project (its id, or 'active'): the images get its "
        "instance masks as machine masks (source 'segmenter'), instead of the instances' "
        "and annotations' (the options above do not apply)",
    )
