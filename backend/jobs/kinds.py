"""The job kinds a client may submit, each with the pydantic model of its options."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, ValidationError

from backend.errors import Unprocessable, validation_failed
from backend.schemas import SleepJobParams
from backend.schemas_labeling import LabelJobParams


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
