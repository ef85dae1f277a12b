"""Labelling routes (CONTRACT section 3): thin wrappers over one backend.services module per
resource (cameras, calibration, recordings, images, instances, annotations, masks)."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from typing import Annotated

from fastapi import APIRouter, File, Form, Header, Query, UploadFile, status
from fastapi.responses import JSONResponse, Response, StreamingResponse

from backend.auth import get_project_for
from backend.deps import (
    CpuWorkDep,
    PagingDep,
    PrincipalDep,
    RuntimeDep,
    SessionDep,
    SettingsDep,
)
from backend.errors import field_error, validation_failed
from backend.schemas import MAX_ID, IdPath, Page
from backend.schemas_labeling import (
    AnnotationCreate,
    AnnotationPublic,
    AnnotationUpdate,
    BoardPhotos,
    CalibrationPublic,
    CalibrationSet,
    CameraCreate,
    CameraPublic,
    CameraUpdate,
    CorrectRequest,
    HandEyeRequest,
    HandEyeResult,
    ImageMeta,
    ImagePublic,
    ImageUpdate,
    ImportResult,
    InstanceCreate,
    InstancePublic,
    InstanceUpdate,
    IntrinsicsRequest,
    MaskEdit,
    MaskPublic,
    MaskUpdate,
    TrackerCalibrationRequest,
    TrackerCalibrationResult,
    TrajectoryRequest,
    TrajectoryResult,
)
from backend.services import annotations as annotations_svc
from backend.services import calibration as calibration_svc
from backend.services import cameras as cameras_svc
from backend.services import correction as correction_svc
from backend.services import evaluation as evaluation_svc
from backend.services import export as export_svc
from backend.services import images as images_svc
from backend.services import instances as instances_svc
from backend.services import masks as masks_svc
from backend.services import recordings as recordings_svc
from backend.services.common import etag

router = APIRouter(prefix="/projects/{project_id}", tags=["labelling"])
# If-Match: the row version a write was made on (409 when stale; docs/CONCURRENCY.md)
IfMatch = Annotated[str | None, Header(max_length=100, description="a row version (its ETag)")]
# ?recording_id= of the image and instance lists: a recording's rows (0: the default recording's)
RecordingQuery = Annotated[
    int | None,
    Query(ge=0, le=MAX_ID, description="only this recording's (0: the project's default one)"),
]


def _tagged(response: Response, row: object) -> object:
    """`row` with its version as the response's ETag (what If-Match sends back)."""
    response.headers["ETag"] = etag(row["version"] if isinstance(row, dict) else row.version)  # type: ignore[attr-defined]
    return row


# cameras
@router.post("/cameras", status_code=status.HTTP_201_CREATED, response_model=CameraPublic)
def create_camera(
    project_id: IdPath, body: CameraCreate, session: SessionDep, principal: PrincipalDep
) -> object:
    """Add a camera (intrinsics JSON)."""
    return cameras_svc.create_camera(session, principal, project_id=project_id, body=body)


@router.get("/cameras", response_model=Page[CameraPublic])
def list_cameras(
    project_id: IdPath, session: SessionDep, principal: PrincipalDep, paging: PagingDep
) -> dict:
    """Cameras of the project."""
    return cameras_svc.list_cameras(
        session, principal, project_id=project_id, offset=paging.offset, limit=paging.limit
    )


@router.get("/cameras/{camera_id}", response_model=CameraPublic)
def get_camera(
    project_id: IdPath, camera_id: IdPath, session: SessionDep, principal: PrincipalDep
) -> object:
    """One camera."""
    return cameras_svc.get_camera(session, principal, project_id=project_id, camera_id=camera_id)


@router.patch("/cameras/{camera_id}", response_model=CameraPublic)
def update_camera(
    project_id: IdPath,
    camera_id: IdPath,
    body: CameraUpdate,
    session: SessionDep,
    principal: PrincipalDep,
) -> object:
    """Change a camera."""
    return cameras_svc.update_camera(
        session, principal, project_id=project_id, camera_id=camera_id, body=body
    )


@router.delete("/cameras/{camera_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_camera(
    project_id: IdPath, camera_id: IdPath, session: SessionDep, principal: PrincipalDep
) -> None:
    """Delete a camera."""
    cameras_svc.delete_camera(session, principal, project_id=project_id, camera_id=camera_id)


@router.post("/cameras/calibrate", status_code=status.HTTP_201_CREATED)
def calibrate_camera(
    project_id: IdPath, body: IntrinsicsRequest, session: SessionDep, principal: PrincipalDep
) -> dict:
    """Intrinsics from checkerboard corners (cv2.calibrateCamera), stored as a new camera."""
    return cameras_svc.calibrate_camera(session, principal, project_id=project_id, body=body)


@router.post("/cameras/calibrate/photos", status_code=status.HTTP_201_CREATED)
def calibrate_camera_from_photos(
    project_id: IdPath,
    body: Annotated[BoardPhotos, Form()],
    *,
    session: SessionDep,
    principal: CpuWorkDep,
    settings: SettingsDep,
    files: Annotated[list[UploadFile], File(description="3 or more photos of the board")],
) -> dict:
    """Intrinsics from checkerboard photos: the server finds the corners (OpenCV), refuses
    photos without a board naming each, and stores a new camera (CPU-heavy: rate-limited)."""
    photos = [(f.filename or f"photo {k + 1}", f.file.read()) for k, f in enumerate(files)]
    return cameras_svc.calibrate_camera_from_photos(
        session,
        principal,
        project_id=project_id,
        photos=photos,
        body=body,
        max_pixels=settings.max_image_pixels,
    )


# calibration
@router.put("/calibration", response_model=CalibrationPublic)
def put_calibration(
    project_id: IdPath,
    body: CalibrationSet,
    *,
    session: SessionDep,
    principal: PrincipalDep,
    response: Response,
    if_match: IfMatch = None,
) -> object:
    """Replace the whole calibration (If-Match: only at that version, 409 otherwise)."""
    return _tagged(
        response,
        calibration_svc.set_calibration(
            session, principal, project_id=project_id, body=body, if_match=if_match
        ),
    )


@router.get("/calibration", response_model=CalibrationPublic)
def get_calibration(
    project_id: IdPath, session: SessionDep, principal: PrincipalDep, response: Response
) -> object:
    """The calibration (identity / 0 where never set), its version as the ETag."""
    project = get_project_for(session, principal, project_id)
    return _tagged(response, calibration_svc.calibration_of(project))


@router.post("/calibration/tracker", response_model=TrackerCalibrationResult)
def calibrate_tracker(
    project_id: IdPath,
    body: TrackerCalibrationRequest,
    session: SessionDep,
    principal: PrincipalDep,
) -> dict:
    """Estimate T_robot_tracker from point pairs and store it."""
    return calibration_svc.estimate_tracker_calibration(
        session, principal, project_id=project_id, body=body
    )


@router.post("/calibration/hand-eye", response_model=HandEyeResult)
def calibrate_hand_eye(
    project_id: IdPath, body: HandEyeRequest, session: SessionDep, principal: PrincipalDep
) -> dict:
    """Estimate T_flange_camera from board views and store it."""
    return calibration_svc.estimate_hand_eye(session, principal, project_id=project_id, body=body)


@router.post("/trajectory", response_model=TrajectoryResult)
def trajectory(
    project_id: IdPath, body: TrajectoryRequest, session: SessionDep, principal: PrincipalDep
) -> dict:
    """Poses of the ellipsoidal recording trajectory."""
    return recordings_svc.trajectory(session, principal, project_id=project_id, body=body)


# images
def _parse_meta(meta: str | None) -> ImageMeta:
    """The upload's `meta` form field (a JSON string, optional) as ImageMeta; 422 naming it."""
    if meta is None or not meta.strip():
        return ImageMeta()
    try:
        raw = json.loads(meta)
    except (ValueError, RecursionError) as exc:  # (RecursionError: nested too deeply)
        raise field_error("meta", f"not valid JSON: {exc}") from exc
    if not isinstance(raw, dict):
        raise field_error("meta", "expected a JSON object")
    from pydantic import ValidationError

    try:
        return ImageMeta.model_validate(raw)
    except ValidationError as exc:
        raise validation_failed(exc, "meta") from exc


@router.post("/images", status_code=status.HTTP_201_CREATED, response_model=ImagePublic)
def upload_image(
    project_id: IdPath,
    *,
    session: SessionDep,
    principal: PrincipalDep,
    settings: SettingsDep,
    file: Annotated[UploadFile, File()],
    meta: Annotated[str | None, Form()] = None,
) -> object:
    """Upload a PNG/JPEG with optional camera and pose (a plain def: the decoding and the
    database wait run in the thread pool, never on the event loop)."""
    data = file.file.read()
    return images_svc.add_image(
        session,
        principal,
        project_id=project_id,
        data=data,
        file_name=file.filename or "image",
        meta=_parse_meta(meta),
        images_dir=settings.images_dir,
        max_pixels=settings.max_image_pixels,
    )


@router.post("/images/import", status_code=status.HTTP_201_CREATED, response_model=ImportResult)
def import_images(
    project_id: IdPath,
    *,
    session: SessionDep,
    principal: PrincipalDep,
    settings: SettingsDep,
    file: Annotated[UploadFile, File()],
    recording_id: Annotated[int | None, Form(ge=1, le=MAX_ID)] = None,
) -> dict:
    """Bulk import of a recording: a zip of images with poses.json (into `recording_id`, or
    the recording poses.json names; neither: the project's default recording)."""
    data = file.file.read()
    images = recordings_svc.import_recording(
        session,
        principal,
        project_id=project_id,
        data=data,
        images_dir=settings.images_dir,
        max_pixels=settings.max_image_pixels,
        max_bytes=settings.max_upload_bytes,
        recording_id=recording_id,
    )
    return {"images": images}


@router.get("/images", response_model=Page[ImagePublic])
def list_images(
    project_id: IdPath,
    session: SessionDep,
    principal: PrincipalDep,
    paging: PagingDep,
    recording_id: RecordingQuery = None,
) -> dict:
    """Images of the project (or of one recording)."""
    return images_svc.list_images(
        session,
        principal,
        project_id=project_id,
        offset=paging.offset,
        limit=paging.limit,
        recording_id=recording_id,
    )


@router.get("/images/{image_id}", response_model=ImagePublic)
def get_image(
    project_id: IdPath, image_id: IdPath, session: SessionDep, principal: PrincipalDep
) -> object:
    """One image's metadata."""
    return images_svc.get_image(session, principal, project_id=project_id, image_id=image_id)


@router.get("/images/{image_id}/file")
def get_image_file(
    project_id: IdPath,
    image_id: IdPath,
    session: SessionDep,
    principal: PrincipalDep,
    settings: SettingsDep,
) -> Response:
    """The image bytes as uploaded."""
    image = images_svc.get_image(session, principal, project_id=project_id, image_id=image_id)
    return Response(
        images_svc.stored_bytes(settings.images_dir, image), media_type=image.media_type
    )


@router.patch("/images/{image_id}", response_model=ImagePublic)
def update_image(
    project_id: IdPath,
    image_id: IdPath,
    body: ImageUpdate,
    session: SessionDep,
    principal: PrincipalDep,
) -> object:
    """Set an image's camera or pose."""
    return images_svc.update_image(
        session, principal, project_id=project_id, image_id=image_id, body=body
    )


@router.delete("/images/{image_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_image(
    project_id: IdPath,
    image_id: IdPath,
    session: SessionDep,
    principal: PrincipalDep,
    settings: SettingsDep,
) -> None:
    """Delete an image with its annotations and masks."""
    images_svc.delete_image(
        session, principal, project_id=project_id, image_id=image_id, images_dir=settings.images_dir
    )


# 3D instances
@router.post("/instances", status_code=status.HTTP_201_CREATED, response_model=InstancePublic)
def create_instance(
    project_id: IdPath, body: InstanceCreate, session: SessionDep, principal: PrincipalDep
) -> object:
    """A DLO labelled once in 3D with the tracker pen."""
    return instances_svc.create_instance(session, principal, project_id=project_id, body=body)


@router.get("/instances", response_model=Page[InstancePublic])
def list_instances(
    project_id: IdPath,
    session: SessionDep,
    principal: PrincipalDep,
    paging: PagingDep,
    recording_id: RecordingQuery = None,
) -> dict:
    """3D instances of the project (or of one recording)."""
    return instances_svc.list_instances(
        session,
        principal,
        project_id=project_id,
        offset=paging.offset,
        limit=paging.limit,
        recording_id=recording_id,
    )


@router.get("/instances/{instance_id}", response_model=InstancePublic)
def get_instance(
    project_id: IdPath,
    instance_id: IdPath,
    session: SessionDep,
    principal: PrincipalDep,
    response: Response,
) -> object:
    """One 3D instance, its version as the ETag."""
    return _tagged(
        response,
        instances_svc.get_instance(
            session, principal, project_id=project_id, instance_id=instance_id
        ),
    )


@router.patch("/instances/{instance_id}", response_model=InstancePublic)
def update_instance(
    project_id: IdPath,
    instance_id: IdPath,
    body: InstanceUpdate,
    *,
    session: SessionDep,
    principal: PrincipalDep,
    response: Response,
    if_match: IfMatch = None,
) -> object:
    """Change a 3D instance (If-Match: only at that version, 409 otherwise)."""
    return _tagged(
        response,
        instances_svc.update_instance(
            session,
            principal,
            project_id=project_id,
            instance_id=instance_id,
            body=body,
            if_match=if_match,
        ),
    )


@router.delete("/instances/{instance_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_instance(
    project_id: IdPath, instance_id: IdPath, session: SessionDep, principal: PrincipalDep
) -> None:
    """Delete a 3D instance and its masks."""
    instances_svc.delete_instance(
        session, principal, project_id=project_id, instance_id=instance_id
    )


# 2D annotations
@router.post(
    "/images/{image_id}/annotations",
    status_code=status.HTTP_201_CREATED,
    response_model=AnnotationPublic,
)
def create_annotation(
    project_id: IdPath,
    image_id: IdPath,
    body: AnnotationCreate,
    session: SessionDep,
    principal: PrincipalDep,
) -> object:
    """A DLO clicked in one image."""
    return annotations_svc.create_annotation(
        session, principal, project_id=project_id, image_id=image_id, body=body
    )


@router.get("/images/{image_id}/annotations", response_model=Page[AnnotationPublic])
def list_image_annotations(
    project_id: IdPath,
    image_id: IdPath,
    session: SessionDep,
    principal: PrincipalDep,
    paging: PagingDep,
) -> dict:
    """2D annotations of one image."""
    images_svc.get_image(session, principal, project_id=project_id, image_id=image_id)
    return annotations_svc.list_annotations(
        session,
        principal,
        project_id=project_id,
        image_id=image_id,
        offset=paging.offset,
        limit=paging.limit,
    )


@router.get("/annotations", response_model=Page[AnnotationPublic])
def list_annotations(
    project_id: IdPath, session: SessionDep, principal: PrincipalDep, paging: PagingDep
) -> dict:
    """2D annotations of the project."""
    return annotations_svc.list_annotations(
        session,
        principal,
        project_id=project_id,
        image_id=None,
        offset=paging.offset,
        limit=paging.limit,
    )


@router.get("/annotations/{annotation_id}", response_model=AnnotationPublic)
def get_annotation(
    project_id: IdPath,
    annotation_id: IdPath,
    session: SessionDep,
    principal: PrincipalDep,
    response: Response,
) -> object:
    """One 2D annotation, its version as the ETag."""
    return _tagged(
        response,
        annotations_svc.get_annotation(
            session, principal, project_id=project_id, annotation_id=annotation_id
        ),
    )


@router.patch("/annotations/{annotation_id}", response_model=AnnotationPublic)
def update_annotation(
    project_id: IdPath,
    annotation_id: IdPath,
    body: AnnotationUpdate,
    *,
    session: SessionDep,
    principal: PrincipalDep,
    response: Response,
    if_match: IfMatch = None,
) -> object:
    """Change a 2D annotation (If-Match: only at that version, 409 otherwise)."""
    return _tagged(
        response,
        annotations_svc.update_annotation(
            session,
            principal,
            project_id=project_id,
            annotation_id=annotation_id,
            body=body,
            if_match=if_match,
        ),
    )


@router.delete("/annotations/{annotation_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_annotation(
    project_id: IdPath, annotation_id: IdPath, session: SessionDep, principal: PrincipalDep
) -> None:
    """Delete a 2D annotation and its masks."""
    annotations_svc.delete_annotation(
        session, principal, project_id=project_id, annotation_id=annotation_id
    )


# masks
@router.get("/images/{image_id}/masks", response_model=list[MaskPublic])
def list_masks(
    project_id: IdPath, image_id: IdPath, session: SessionDep, principal: PrincipalDep
) -> object:
    """Masks of an image (machine and human)."""
    return masks_svc.list_masks(session, principal, project_id=project_id, image_id=image_id)


@router.post(
    "/images/{image_id}/masks", status_code=status.HTTP_201_CREATED, response_model=MaskPublic
)
def save_mask(
    project_id: IdPath,
    image_id: IdPath,
    body: MaskEdit,
    *,
    session: SessionDep,
    principal: PrincipalDep,
    response: Response,
    if_match: IfMatch = None,
) -> object:
    """A person's mask for one DLO (RLE or polygon); it wins over the machine's. It replaces
    their earlier edit of the DLO in place (If-Match: only at that version, 409 otherwise)."""
    return _tagged(
        response,
        masks_svc.save_human_mask(
            session,
            principal,
            project_id=project_id,
            image_id=image_id,
            body=body,
            if_match=if_match,
        ),
    )


@router.patch("/masks/{mask_id}", response_model=MaskPublic)
def update_mask(
    project_id: IdPath,
    mask_id: IdPath,
    body: MaskUpdate,
    *,
    session: SessionDep,
    principal: PrincipalDep,
    response: Response,
    if_match: IfMatch = None,
) -> object:
    """Redraw a person's mask (If-Match: only at that version, 409 otherwise)."""
    return _tagged(
        response,
        masks_svc.update_mask(
            session,
            principal,
            project_id=project_id,
            mask_id=mask_id,
            body=body,
            if_match=if_match,
        ),
    )


@router.delete("/masks/{mask_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_mask(
    project_id: IdPath, mask_id: IdPath, session: SessionDep, principal: PrincipalDep
) -> None:
    """Delete a mask."""
    masks_svc.delete_mask(session, principal, project_id=project_id, mask_id=mask_id)


# export
@router.get("/export/coco")
def export_coco(project_id: IdPath, session: SessionDep, principal: PrincipalDep) -> JSONResponse:
    """COCO instance segmentation of the current masks."""
    return JSONResponse(export_svc.build_coco(session, principal, project_id=project_id))


@router.get("/export/zip")
def export_zip(
    project_id: IdPath, session: SessionDep, principal: PrincipalDep, settings: SettingsDep
) -> Response:
    """Images plus annotations.json in one zip, sent from a temporary file in chunks."""
    zipped = export_svc.write_zip(
        session, principal, project_id=project_id, images_dir=settings.images_dir
    )
    size = os.fstat(zipped.fileno()).st_size

    def chunks() -> Iterator[bytes]:
        with zipped:
            while block := zipped.read(1 << 20):
                yield block

    return StreamingResponse(
        chunks(),
        media_type="application/zip",
        headers={
            "Content-Disposition": f'attachment; filename="project_{project_id}.zip"',
            "Content-Length": str(size),
        },
    )


# interactive correction and evaluation
@router.post("/images/{image_id}/correct")
def correct(
    project_id: IdPath,
    image_id: IdPath,
    body: CorrectRequest,
    *,
    session: SessionDep,
    principal: CpuWorkDep,
    runtime: RuntimeDep,
) -> dict:
    """Correct this image's 2D annotations (or given clicks) now and return their masks
    (CPU-heavy: project writers only, rate-limited)."""
    return correction_svc.correct_image(
        session,
        principal,
        runtime,
        project_id=project_id,
        image_id=image_id,
        body=body,
    )


@router.get("/ground-truth")
def ground_truth_summary(project_id: IdPath, session: SessionDep, principal: PrincipalDep) -> dict:
    """How much ground truth the project holds (images and DLOs; 0 where none was imported)."""
    return evaluation_svc.ground_truth_summary(session, principal, project_id=project_id)


@router.put("/ground-truth")
def import_ground_truth(
    project_id: IdPath,
    session: SessionDep,
    principal: PrincipalDep,
    file: Annotated[UploadFile, File()],
) -> dict:
    """Replace the project's ground truth with a COCO file (for the evaluate job)."""
    try:
        coco = json.loads(file.file.read())
    except (ValueError, RecursionError) as exc:  # (RecursionError: nested too deeply)
        raise field_error("file", f"not valid JSON: {exc}") from exc
    return evaluation_svc.import_ground_truth(session, principal, project_id=project_id, coco=coco)
