"""The job kinds a client may submit, each with the pydantic model of its options."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from backend.errors import Unprocessable, validation_failed
from backend.schemas import SleepJobParams


class LabelJobParams(BaseModel):
    """`label`: project every instance into every image, correct, and make the masks."""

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


class EvaluateJobParams(BaseModel):
    """`evaluate`: IoU per image and instance of the current masks against imported ground truth."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["evaluate"]


PROJECT_JOB_KINDS: dict[str, type[BaseModel]] = {
    "sleep": SleepJobParams,
    "label": LabelJobParams,
    "evaluate": EvaluateJobParams,
}


def parse_job_params(body: dict[str, Any], kinds: dict[str, type[BaseModel]]) -> dict[str, Any]:
    """Validate a job request against its kind's model; 422 naming the bad field."""
    kind = body.get("kind")
    if kind not in kinds:
        raise Unprocessable(
            [
                {
                    "loc": ["body", "kind"],
                    "type": "value_error",
                    "msg": f"unknown job kind {kind!r}; one of {sorted(kinds)}",
                }
            ]
        )
    try:
        params = kinds[kind].model_validate(body)
    except ValidationError as exc:
        raise validation_failed(exc) from exc
    return params.model_dump()
