"""Bodies of the recordings routes (several scenes in one project, CONTRACT section 3
"Recordings") and of the review queue (a person's decision on each mask)."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, Field

from backend.schemas import Public, not_null
from backend.schemas_labeling import (
    IF_VERSION,
    CalibrationPublic,
    Matrix4,
    Strict,
    StrictUpdate,
)


class RecordingCreate(Strict):
    name: str = Field(min_length=1, max_length=200)


class RecordingUpdate(StrictUpdate):
    """The fields given change (the name may not be null: leave it out to keep it)."""

    NOT_NULL = ("name",)
    name: str | None = Field(default=None, min_length=1, max_length=200)
    refuse_null = not_null(*NOT_NULL)
    version: int | None = Field(default=None, ge=1, le=2**63 - 1, description=IF_VERSION)


class RecordingPublic(Public):
    id: int
    project_id: int
    name: str
    images: int = Field(description="images in the recording")
    instances: int = Field(description="3D instances in the recording")
    own_calibration: bool = Field(
        description="whether the recording sets any calibration field of its own (the others "
        "are the project's)"
    )
    version: int
    created_at: datetime


class RecordingCalibrationSet(Strict):
    """A recording's own calibration: the fields given are its own; those left out (or null)
    are the project's, whatever the project's become later."""

    T_robot_tracker: Matrix4 | None = Field(default=None, description="null: the project's")
    T_flange_camera: Matrix4 | None = Field(default=None, description="null: the project's")
    table_z: float | None = Field(
        default=None, ge=-100, le=100, description="m; null: the project's"
    )
    version: int | None = Field(default=None, ge=1, le=2**63 - 1, description=IF_VERSION)


class RecordingCalibrationPublic(CalibrationPublic):
    own: list[str] = Field(
        description="the fields the recording sets itself; the others are the project's"
    )
    version: int = Field(description="the recording row's version (If-Match of a PUT)")


Decision = Literal["pending", "accepted", "rejected"]


class ReviewDecision(Strict):
    decision: Decision
    version: int | None = Field(default=None, ge=1, le=2**63 - 1, description=IF_VERSION)


class ReviewItem(BaseModel):
    """One mask of the queue, with what the review page draws: its RLE on the image, its bbox
    and the DLO's centreline in the image (px; null where it is not known)."""

    id: int
    image_id: int
    recording_id: int | None
    source: str
    instance_id: int | None
    annotation_id: int | None
    category: str
    origin: str
    score: float | None
    bbox: list[float]
    area: int
    rle: dict[str, Any]
    job_id: int | None
    review: str
    reviewed_by: int | None
    reviewed_at: datetime | None
    version: int
    centreline_px: list[list[float]] | None


class ReviewCounts(BaseModel):
    images: int = Field(description="images of the project")
    images_with_masks: int
    images_done: int = Field(
        description="images with at least one mask where every mask is decided (a person's "
        "mask counts as accepted)"
    )
    masks: dict[str, int] = Field(description="machine masks by decision")


class ReviewPage(BaseModel):
    items: list[ReviewItem]
    total: int
    offset: int
    limit: int
    counts: ReviewCounts
