"""Recordings (several scenes in one project, CONTRACT section 3) and the review queue (a
person's decision on each mask): thin wrappers over backend.services.recordings and
backend.services.reviews."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Header, Query, Response, status

from backend.deps import PagingDep, PrincipalDep, SessionDep
from backend.schemas import MAX_ID, IdPath, Page
from backend.schemas_labeling import MaskPublic
from backend.schemas_recordings import (
    Decision,
    RecordingCalibrationPublic,
    RecordingCalibrationSet,
    RecordingCreate,
    RecordingPublic,
    RecordingUpdate,
    ReviewDecision,
    ReviewPage,
)
from backend.services import recordings as recordings_svc
from backend.services import reviews as reviews_svc
from backend.services.common import etag

router = APIRouter(prefix="/projects/{project_id}", tags=["recordings", "review"])
IfMatch = Annotated[str | None, Header(max_length=100, description="a row version (its ETag)")]
IdQuery = Annotated[int | None, Query(ge=1, le=MAX_ID)]


def _tagged(response: Response, row: dict) -> dict:
    """`row` with its version as the response's ETag (what If-Match sends back)."""
    response.headers["ETag"] = etag(row["version"])
    return row


class RecordingPage(Page[RecordingPublic]):
    default: dict[str, int] = {}


@router.post("/recordings", status_code=status.HTTP_201_CREATED, response_model=RecordingPublic)
def create_recording(
    project_id: IdPath, body: RecordingCreate, session: SessionDep, principal: PrincipalDep
) -> dict:
    """A new, empty recording (its images and instances say `recording_id`)."""
    return recordings_svc.create_recording(session, principal, project_id=project_id, body=body)


@router.get("/recordings", response_model=RecordingPage)
def list_recordings(
    project_id: IdPath, session: SessionDep, principal: PrincipalDep, paging: PagingDep
) -> dict:
    """The project's recordings with their counts (`default`: the default recording's)."""
    return recordings_svc.list_recordings(
        session, principal, project_id=project_id, offset=paging.offset, limit=paging.limit
    )


@router.get("/recordings/{recording_id}", response_model=RecordingPublic)
def get_recording(
    project_id: IdPath,
    recording_id: IdPath,
    session: SessionDep,
    principal: PrincipalDep,
    response: Response,
) -> dict:
    """One recording, its version as the ETag."""
    return _tagged(
        response,
        recordings_svc.get_recording(
            session, principal, project_id=project_id, recording_id=recording_id
        ),
    )


@router.patch("/recordings/{recording_id}", response_model=RecordingPublic)
def update_recording(
    project_id: IdPath,
    recording_id: IdPath,
    body: RecordingUpdate,
    *,
    session: SessionDep,
    principal: PrincipalDep,
    response: Response,
    if_match: IfMatch = None,
) -> dict:
    """Rename a recording (If-Match: only at that version, 409 otherwise)."""
    return _tagged(
        response,
        recordings_svc.update_recording(
            session,
            principal,
            project_id=project_id,
            recording_id=recording_id,
            body=body,
            if_match=if_match,
        ),
    )


@router.delete("/recordings/{recording_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_recording(
    project_id: IdPath, recording_id: IdPath, session: SessionDep, principal: PrincipalDep
) -> None:
    """Delete an empty recording (409 naming what it still holds)."""
    recordings_svc.delete_recording(
        session, principal, project_id=project_id, recording_id=recording_id
    )


@router.put("/recordings/{recording_id}/calibration", response_model=RecordingCalibrationPublic)
def put_recording_calibration(
    project_id: IdPath,
    recording_id: IdPath,
    body: RecordingCalibrationSet,
    *,
    session: SessionDep,
    principal: PrincipalDep,
    response: Response,
    if_match: IfMatch = None,
) -> dict:
    """The recording's own calibration (fields left out: the project's)."""
    return _tagged(
        response,
        recordings_svc.set_recording_calibration(
            session,
            principal,
            project_id=project_id,
            recording_id=recording_id,
            body=body,
            if_match=if_match,
        ),
    )


@router.get("/recordings/{recording_id}/calibration", response_model=RecordingCalibrationPublic)
def get_recording_calibration(
    project_id: IdPath,
    recording_id: IdPath,
    session: SessionDep,
    principal: PrincipalDep,
    response: Response,
) -> dict:
    """The calibration the recording's images and instances use, and which fields are its
    own."""
    return _tagged(
        response,
        recordings_svc.get_recording_calibration(
            session, principal, project_id=project_id, recording_id=recording_id
        ),
    )


# the review queue
@router.put("/masks/{mask_id}/review", response_model=MaskPublic)
def review_mask(
    project_id: IdPath,
    mask_id: IdPath,
    body: ReviewDecision,
    *,
    session: SessionDep,
    principal: PrincipalDep,
    response: Response,
    if_match: IfMatch = None,
) -> object:
    """Accept or reject a mask (or set it back to pending): who and when are stored."""
    mask = reviews_svc.set_review(
        session, principal, project_id=project_id, mask_id=mask_id, body=body, if_match=if_match
    )
    response.headers["ETag"] = etag(mask.version)
    return mask


@router.get("/review", response_model=ReviewPage)
def review_queue(
    project_id: IdPath,
    *,
    session: SessionDep,
    principal: PrincipalDep,
    paging: PagingDep,
    image_id: IdQuery = None,
    instance_id: IdQuery = None,
    annotation_id: IdQuery = None,
    job_id: IdQuery = None,
    recording_id: Annotated[
        int | None, Query(ge=0, le=MAX_ID, description="0: the default recording")
    ] = None,
    review: Decision | None = None,
    origin: Literal["machine", "human", "all"] = "machine",
) -> dict:
    """The masks to review, lowest score first, with the project's counts (images done)."""
    return reviews_svc.review_queue(
        session,
        principal,
        project_id=project_id,
        offset=paging.offset,
        limit=paging.limit,
        image_id=image_id,
        instance_id=instance_id,
        annotation_id=annotation_id,
        job_id=job_id,
        recording_id=recording_id,
        review=review,
        origin=origin,
    )
