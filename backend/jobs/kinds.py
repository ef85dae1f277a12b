"""The job kinds a client may submit, each with the pydantic model of its options; `sleep` only
where the settings enable the test-only kinds."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, ValidationError

from backend.errors import Unprocessable, validation_failed
from backend.schemas import SleepJobParams
from backend.schemas_labeling import LabelJobParams
from backend.schemas_segmenter import TrainSegmenterParams
from backend.settings import Settings


class EvaluateJobParams(BaseModel):
    """`evaluate`: IoU per image and instance of the current masks against imported ground truth."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["evaluate"]


# what a client may submit to POST /projects/{pid}/jobs (and the schema names)
PROJECT_JOB_KINDS: dict[str, type[BaseModel]] = {
    "label": LabelJobParams,
    "evaluate": EvaluateJobParams,
    "train-segmenter": TrainSegmenterParams,
}
# test-only kinds: accepted only where DLOLAB_TEST_JOB_KINDS=1 (the tests' stacks)
TEST_JOB_KINDS: dict[str, type[BaseModel]] = {
    "sleep": SleepJobParams,
}


def project_job_kinds(settings: Settings) -> dict[str, type[BaseModel]]:
    """The kinds POST /projects/{pid}/jobs accepts under these settings: the public ones, and
    the test-only ones where `test_job_kinds` is set."""
    if settings.test_job_kinds:
        return {**PROJECT_JOB_KINDS, **TEST_JOB_KINDS}
    return PROJECT_JOB_KINDS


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
