"""Segmenter routes: a project's model versions (trained by `train-segmenter` jobs), the
active one, the training curve and the download for a robot cell (backend.services.segmenters)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response

from backend.deps import PagingDep, PrincipalDep, SessionDep, SettingsDep
from backend.schemas import IdPath, Page
from backend.schemas_segmenter import SegmenterDetail, SegmenterPublic
from backend.services import segmenters as svc

router = APIRouter(prefix="/projects/{project_id}/segmenters", tags=["segmenters"])


@router.get("", response_model=Page[SegmenterPublic])
def list_segmenters(
    project_id: IdPath, session: SessionDep, principal: PrincipalDep, paging: PagingDep
) -> dict:
    """The project's segmenter versions, newest first (`active`: the project's active one)."""
    return svc.list_segmenters(
        session, principal, project_id=project_id, offset=paging.offset, limit=paging.limit
    )


@router.get("/{segmenter_id}", response_model=SegmenterDetail)
def get_segmenter(
    project_id: IdPath, segmenter_id: IdPath, session: SessionDep, principal: PrincipalDep
) -> object:
    """One version: its manifest (data, options, metrics, sha256), metrics and curve."""
    row = svc.get_segmenter(session, principal, project_id=project_id, segmenter_id=segmenter_id)
    return SegmenterDetail.model_validate(row).model_copy(
        update={"manifest": svc.public_manifest(row)}
    )


@router.put("/{segmenter_id}/active", response_model=SegmenterPublic)
def activate_segmenter(
    project_id: IdPath, segmenter_id: IdPath, session: SessionDep, principal: PrincipalDep
) -> object:
    """Make this version the project's active segmenter (only one is)."""
    return svc.activate_segmenter(
        session, principal, project_id=project_id, segmenter_id=segmenter_id
    )


@router.get(
    "/{segmenter_id}/curve.png",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}},
)
def segmenter_curve(
    project_id: IdPath, segmenter_id: IdPath, session: SessionDep, principal: PrincipalDep
) -> Response:
    """The training curve (losses and validation IoU by epoch) as a PNG."""
    row = svc.get_segmenter(session, principal, project_id=project_id, segmenter_id=segmenter_id)
    return Response(svc.curve_png(row), media_type="image/png")


@router.get(
    "/{segmenter_id}/export",
    response_class=Response,
    responses={200: {"content": {"application/zip": {}}}},
)
def export_segmenter(
    project_id: IdPath,
    segmenter_id: IdPath,
    session: SessionDep,
    principal: PrincipalDep,
    settings: SettingsDep,
) -> Response:
    """A zip for a robot cell without dlolab: `segmenter.pt` (TorchScript), `postprocess.py`
    (numpy: its outputs -> instance masks), `manifest.json` and a README."""
    row = svc.get_segmenter(session, principal, project_id=project_id, segmenter_id=segmenter_id)
    return Response(
        svc.export_zip(settings, row),
        media_type="application/zip",
        headers={
            "Content-Disposition": f'attachment; filename="segmenter-{row.id}.zip"',
        },
    )
