"""Bodies and answers of the segmenter: the `train-segmenter` job's options and the model
versions it makes (docs/SEGMENTER.md "In the service")."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from backend.schemas import Id, Name, Public, Seed


class TrainSegmenterParams(BaseModel):
    """`train-segmenter`: train a DLO instance segmentation model on the project's current
    masks (a person's masks and accepted ones; machine masks scored at least `min_score`;
    rejected masks never). The route validates a request by it, the job its stored
    parameters."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    kind: Literal["train-segmenter"]
    name: Name = Field(default="", description="the model version's name (default: its id)")
    epochs: int = Field(default=40, ge=1, le=1000, description="passes over the training images")
    input_size: int = Field(
        default=320,
        ge=64,
        le=2048,
        description="px: the longer side of the images as the network sees them",
    )
    crop_px: int = Field(
        default=128, ge=32, le=1024, description="px: the square training crops' side"
    )
    crops_per_image: int = Field(
        default=3,
        ge=1,
        le=64,
        description="training crops taken from each image per epoch (more: more steps per "
        "epoch on a few images)",
    )
    min_score: float = Field(
        default=0.5,
        ge=0.0,
        le=1.0,
        description="machine masks train only where their score is at least this (a machine "
        "mask without a score: never); a person's masks and accepted ones always",
    )
    val_fraction: float = Field(
        default=0.2,
        ge=0.0,
        le=0.5,
        description="the share of the images held out for validation (at least one where "
        "there are two or more images)",
    )
    seed: Seed = 0
    max_minutes: float = Field(
        default=30.0,
        gt=0.0,
        le=24 * 60.0,
        description="stop training after this long, keeping the best checkpoint so far",
    )
    image_ids: list[Id] | None = Field(
        default=None, max_length=100_000, description="train on these images only"
    )


class SegmenterPublic(Public):
    """A segmenter model version as listed."""

    id: int
    project_id: int
    job_id: int | None
    name: str
    sha256: str
    active: bool
    metrics: dict[str, Any]
    created_at: datetime


class SegmenterDetail(SegmenterPublic):
    """One version whole: its manifest (data, options, metrics, hash) and training curve."""

    manifest: dict[str, Any]
    curve: list[Any]
