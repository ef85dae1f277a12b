"""Planning routes (CONTRACT section 3 "Planning"): thin wrappers over backend.services.planning."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, cast

import cv2
import numpy as np
from fastapi import APIRouter, Depends, File, Form, Request, UploadFile, status
from fastapi.responses import Response
from pydantic import ValidationError

from backend.deps import CpuWorkDep, PagingDep, PrincipalDep, RuntimeDep, SessionDep
from backend.errors import NotFound, Unprocessable, field_error, validation_failed
from backend.routes.scene import StepIndex
from backend.schemas import IdPath, JobPublic, Page
from backend.schemas_planning import (
    BestActionRequest,
    BestActionResult,
    DatasetCreate,
    DatasetPublic,
    EstimateRequest,
    ExperimentCreate,
    ObservationMeta,
    ObservationPost,
    PerceiveMeta,
    SessionCreate,
    SessionPublic,
    ShapeResult,
    SimulateRequest,
    StepPublic,
)
from backend.services import datasets as datasets_svc
from backend.services import jobs as jobs_svc
from backend.services import planning as svc

router = APIRouter(tags=["planning"])


@router.post("/planning/simulate", response_model=ShapeResult)
def simulate(body: SimulateRequest, _: PrincipalDep) -> dict:
    """The analytical mass-spring model's result of one action."""
    return svc.simulate(body.model_dump())


@router.post("/planning/predict", response_model=ShapeResult)
def predict(body: SimulateRequest, _: PrincipalDep, runtime: RuntimeDep) -> dict:
    """The neural DLO model's prediction of one action."""
    return svc.predict(runtime, body.model_dump())


@router.post("/planning/estimate")
def estimate(body: EstimateRequest, _: CpuWorkDep, runtime: RuntimeDep) -> dict:
    """kd and kb that explain the observations (their ratio is what they determine)."""
    return svc.estimate(runtime, body.model_dump())


@router.post("/planning/best-action", response_model=BestActionResult)
def best_action(body: BestActionRequest, _: CpuWorkDep, runtime: RuntimeDep) -> dict:
    """The valid action whose predicted result is closest to the target, with grasp poses."""
    return svc.best_action(runtime, body.model_dump())


def _meta(meta: str) -> dict[str, Any]:
    try:
        raw = json.loads(meta)
    except (ValueError, RecursionError) as exc:  # (RecursionError: nested too deeply)
        raise field_error("meta", f"not valid JSON: {exc}") from exc
    try:
        return PerceiveMeta.model_validate(raw).model_dump()
    except ValidationError as exc:
        raise validation_failed(exc, "meta") from exc


def _mask(data: bytes) -> np.ndarray:
    """A mask PNG / JPEG, decoded once as stored (8 or 16 bits, no EXIF rotation, as for every
    image) -> (H, W) bool: any colour channel non-zero (an alpha channel is not read; a 16-bit
    mask of 1s was all 0 read as 8-bit grey); 422 naming `file`."""
    from backend.imaging import ImageRejected, decode_checked

    try:
        img = decode_checked(data, max_pixels=40_000_000)
    except ImageRejected as exc:
        raise field_error("file", str(exc).removeprefix("file: ")) from exc
    if img.ndim == 3:
        img = img[..., :3].max(axis=2)
    return img > 0


@router.post("/planning/perceive")
def perceive(
    _: PrincipalDep, file: Annotated[UploadFile, File()], meta: Annotated[str, Form()]
) -> dict:
    """Binary mask PNG -> the largest DLO's 16 nodes on the table and its length."""
    return svc.perceive(_mask(file.file.read()), _meta(meta), all_dlos=False)


def _photo(data: bytes, field: str = "image") -> np.ndarray:
    """An RGB photo (PNG / JPEG, as stored: no EXIF rotation) -> (H, W, 3) uint8 RGB; 422
    naming `field`."""
    from backend.imaging import ImageRejected, check_image, decode_rgb

    try:
        check_image(data, max_pixels=40_000_000)
        return decode_rgb(data)
    except ImageRejected as exc:
        raise field_error(field, str(exc).removeprefix("file: ")) from exc


@router.post("/planning/perceive-all")
def perceive_all(
    _: PrincipalDep,
    file: Annotated[UploadFile, File()],
    meta: Annotated[str, Form()],
    image: Annotated[UploadFile | None, File()] = None,
) -> dict:
    """Binary mask PNG -> every DLO (longest first), each with its measured length and its
    visible pixels (`mask`, COCO RLE). With the photo the mask was made from (`image`, same
    size), a crossing's pixels go to the DLO on top (`crossings: "on top"`); without it they
    are split between the two (`"shared"`)."""
    photo = _photo(image.file.read()) if image is not None else None
    return svc.perceive(_mask(file.file.read()), _meta(meta), all_dlos=True, image=photo)


@router.post("/planning/perceive-cloud")
def perceive_cloud(
    _: PrincipalDep,
    file: Annotated[UploadFile, File()],
    meta: Annotated[str, Form()],
    all: Annotated[bool, Form()] = False,
) -> dict:
    """Point cloud (PLY or JSON, robot frame) -> table removed -> the same perception path."""
    from workers.planning.pointcloud import read_points

    try:
        points = read_points(file.file.read())
    except (ValueError, RecursionError) as exc:
        raise field_error("file", str(exc)) from exc
    return svc.perceive_points(points, _meta(meta), all_dlos=all)


# sessions
@router.post(
    "/planning/sessions", status_code=status.HTTP_201_CREATED, response_model=SessionPublic
)
def create_session(
    body: SessionCreate, session: SessionDep, principal: CpuWorkDep, runtime: RuntimeDep
) -> object:
    """A planning session: DLO, parameters (given, estimated from observations, or mid), target."""
    return svc.create_session(session, principal, runtime, body=body.model_dump())


@router.get("/planning/sessions", response_model=Page[SessionPublic])
def list_sessions(session: SessionDep, principal: PrincipalDep, paging: PagingDep) -> dict:
    """The caller's planning sessions."""
    return svc.list_sessions(session, principal, offset=paging.offset, limit=paging.limit)


@router.get("/planning/sessions/{session_id}", response_model=SessionPublic)
def get_session(session_id: IdPath, session: SessionDep, principal: PrincipalDep) -> object:
    """One planning session."""
    return svc.get_session(session, principal, session_id=session_id)


@router.delete("/planning/sessions/{session_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_session(session_id: IdPath, session: SessionDep, principal: PrincipalDep) -> None:
    """Delete a session and its steps."""
    svc.delete_session(session, principal, session_id=session_id)


def _schema(model: type[Any]) -> dict[str, Any]:
    """A model's JSON schema for openapi_extra (its nested models in components/schemas)."""
    out = model.model_json_schema(ref_template="#/components/schemas/{model}")
    out.pop("$defs", None)
    return cast(dict[str, Any], out)


_OBSERVATION_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": _schema(ObservationPost)},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file", "meta"],
                    "properties": {
                        "file": {
                            "type": "string",
                            "format": "binary",
                            "description": "meta.kind mask: a binary mask PNG (DLO pixels "
                            "non-zero); image: an RGB photo (PNG/JPEG); cloud: PLY, JSON "
                            "[[x, y, z], ...] or XYZ text, robot frame",
                        },
                        "meta": {
                            "type": "string",
                            "description": "JSON: ObservationMeta",
                            "contentMediaType": "application/json",
                        },
                    },
                }
            },
        },
    }
}


async def _observation_body(request: Request, _: CpuWorkDep) -> dict[str, Any]:
    """The observation route's body, JSON (`ObservationPost`) or multipart (`file` + `meta`,
    an `ObservationMeta`); 422 naming the field. Read here, in the event loop; the route's
    work runs in the thread pool. The caller is checked and rate-limited first (CpuWorkDep,
    shared with the route): a refused request is not read."""
    ctype = request.headers.get("content-type", "").lower()
    if ctype.startswith(("multipart/form-data", "application/x-www-form-urlencoded")):
        form = await request.form()
        file, meta = form.get("file"), form.get("meta")
        if file is None or isinstance(file, str):
            raise field_error("file", "Field required: the observed mask, photo or cloud")
        if meta is not None and not isinstance(meta, str):  # (sent as a file part)
            meta = (await meta.read()).decode("utf-8", "replace")
        if meta is None:
            raise field_error("meta", "Field required: JSON with kind, intrinsics, ...")
        data = await file.read()
        try:
            raw = json.loads(meta)
        except (ValueError, RecursionError) as exc:
            raise field_error("meta", f"not valid JSON: {exc}") from exc
        try:
            m = ObservationMeta.model_validate(raw)
        except ValidationError as exc:
            raise validation_failed(exc, "meta") from exc
        fields = m.model_dump()
        return {
            "meta": fields,
            "raw": data,
            "plan": m.plan,
            "executed_action": fields.pop("executed_action"),
            "executed_action_given": "executed_action" in m.model_fields_set,
        }
    body = await request.body()
    if not body:
        raise Unprocessable([{"loc": ["body"], "msg": "Field required", "type": "missing"}])
    try:
        raw = json.loads(body)
    except (ValueError, RecursionError) as exc:
        raise Unprocessable(
            [{"loc": ["body"], "msg": f"JSON decode error: {exc}", "type": "json_invalid"}]
        ) from exc
    try:
        obs = ObservationPost.model_validate(raw)
    except ValidationError as exc:
        raise validation_failed(exc) from exc
    out = obs.model_dump()
    out["executed_action_given"] = "executed_action" in obs.model_fields_set
    return out


def _observed_file(kind: str, data: bytes) -> Any:
    """The multipart observation's file, decoded as meta.kind says; 422 naming `file`."""
    if kind == "mask":
        return _mask(data)
    if kind == "image":
        return _photo(data, "file")
    from workers.planning.pointcloud import read_points

    try:
        return read_points(data)
    except (ValueError, RecursionError) as exc:
        raise field_error("file", str(exc)) from exc


@router.post(
    "/planning/sessions/{session_id}/observations",
    status_code=status.HTTP_201_CREATED,
    response_model=StepPublic,
    openapi_extra=_OBSERVATION_BODY,
)
def post_observation(
    session_id: IdPath,
    body: Annotated[dict[str, Any], Depends(_observation_body)],
    session: SessionDep,
    principal: CpuWorkDep,
    runtime: RuntimeDep,
) -> object:
    """Record the observation, learn kd and kb from the executed steps, and get the next
    action (in the step's `action`; null, with `hold_reason`, when none is predicted to help).

    JSON `{"shape": ...}` (`ObservationPost`), or multipart: `file` and `meta` (JSON,
    `ObservationMeta`: `kind` mask | image | cloud, the camera, `table_z`, ...); the session
    then perceives the DLO itself and the step's `observation` holds what it saw. An
    observation with no DLO, several, or one more than 25 % off the session's length is a 422
    naming `file`, and the session stays as it was."""
    if "raw" in body:
        body = {**body, "data": _observed_file(body["meta"]["kind"], body.pop("raw"))}
    return svc.post_observation(session, principal, runtime, session_id=session_id, body=body)


@router.get(
    "/planning/sessions/{session_id}/steps/{index}/mask.png",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}},
)
def step_mask(
    session_id: IdPath,
    index: StepIndex,
    session: SessionDep,
    principal: PrincipalDep,
) -> Response:
    """The binary mask (PNG, 0 / 255) a step's mask, photo or cloud observation was perceived
    from; 404 for a step observed as a shape."""
    m = svc.step_mask(session, principal, session_id=session_id, index=index)
    ok, png = cv2.imencode(".png", m.astype(np.uint8) * 255)
    return Response(png.tobytes(), media_type="image/png")


@router.get("/planning/sessions/{session_id}/steps", response_model=list[StepPublic])
def list_steps(session_id: IdPath, session: SessionDep, principal: PrincipalDep) -> object:
    """Steps of a session in order."""
    return svc.get_session(session, principal, session_id=session_id).steps


# the deliverable's experiment as a job
@router.post(
    "/planning/experiments", status_code=status.HTTP_202_ACCEPTED, response_model=JobPublic
)
def run_experiment(
    body: ExperimentCreate, session: SessionDep, principal: CpuWorkDep, runtime: RuntimeDep
) -> object:
    """Ropes from straight, parameters from 5 random actions, targets I/L/S/U: estimated vs mid."""
    return jobs_svc.submit_job(
        session,
        runtime,
        kind="experiment",
        params={"kind": "experiment", **body.model_dump()},
        project_id=None,
        created_by=principal.user_id,
    )


@router.get("/planning/experiments/{job_id}/plot.png")
def experiment_plot(job_id: IdPath, session: SessionDep, principal: PrincipalDep) -> Response:
    """The error-per-step plot of a finished experiment job."""
    job = jobs_svc.get_job_for(session, principal, job_id=job_id)
    path = Path(job.result.get("plot", "")) if job.kind == "experiment" else None
    if path is None or not path.is_file():
        raise NotFound(f"no plot for job {job_id}")
    return Response(path.read_bytes(), media_type="image/png")


# simulated datasets
@router.post("/datasets", status_code=status.HTTP_202_ACCEPTED, response_model=DatasetPublic)
def create_dataset(
    body: DatasetCreate, session: SessionDep, principal: CpuWorkDep, runtime: RuntimeDep
) -> object:
    """Generate N simulated samples in shards, fanned out over `chunks` queue tasks."""
    return datasets_svc.create_dataset(session, principal, runtime, body=body.model_dump())


@router.get("/datasets", response_model=Page[DatasetPublic])
def list_datasets(session: SessionDep, principal: PrincipalDep, paging: PagingDep) -> dict:
    """Datasets of the caller."""
    return datasets_svc.list_datasets(session, principal, offset=paging.offset, limit=paging.limit)


@router.get("/datasets/{dataset_id}")
def get_dataset(dataset_id: IdPath, session: SessionDep, principal: PrincipalDep) -> dict:
    """A dataset with the progress of its jobs."""
    return datasets_svc.dataset_status(session, principal, dataset_id=dataset_id)
