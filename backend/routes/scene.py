"""3D scene descriptions (docs/SCENE.md): what a project or a planning session looks like in
the robot frame, as JSON, for the viser view and any other client; image thumbnails for the
frustums; the project's stored recording trajectory (the planned frustums)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Header, Path, Query
from fastapi.responses import JSONResponse, Response

from backend.auth import get_project_for
from backend.deps import PrincipalDep, SessionDep, SettingsDep
from backend.schemas import MAX_ID, IdPath
from backend.schemas_scene import StoredTrajectory, TrajectoryStore
from backend.services import scene as svc

router = APIRouter(tags=["scene"])
StepIndex = Annotated[int, Path(ge=0, le=MAX_ID, description="a step's index: 0 .. 2^63-1")]
IfNoneMatch = Annotated[
    str | None, Header(max_length=200, description="the scene's ETag: 304 while unchanged")
]
IfMatch = Annotated[str | None, Header(max_length=100, description="the project's version")]
ThumbSize = Annotated[
    int,
    Query(
        ge=svc.THUMBNAIL_SIZES[0],
        le=svc.THUMBNAIL_SIZES[1],
        description="the thumbnail's longest side, px",
    ),
]


def _tag(version: str) -> str:
    return f'"{version}"'


def _matches(if_none_match: str | None, version: str) -> bool:
    """Whether If-None-Match names this version (`"v"`, `W/"v"`, a list of them, or `*`)."""
    if not if_none_match:
        return False
    tags = [t.strip().removeprefix("W/").strip('"') for t in if_none_match.split(",")]
    return "*" in tags or version in tags


@router.get("/projects/{project_id}/scene")
def project_scene(
    project_id: IdPath,
    session: SessionDep,
    principal: PrincipalDep,
    if_none_match: IfNoneMatch = None,
) -> Response:
    """The project's 3D scene (docs/SCENE.md); ETag: its version, If-None-Match -> 304."""
    get_project_for(session, principal, project_id)
    version = svc.project_scene_version(session, project_id)
    if _matches(if_none_match, version):
        return Response(status_code=304, headers={"ETag": _tag(version)})
    body = svc.project_scene(session, principal, project_id)
    return JSONResponse(body, headers={"ETag": _tag(body["version"])})


@router.get("/planning/sessions/{session_id}/scene")
def session_scene(
    session_id: IdPath,
    session: SessionDep,
    principal: PrincipalDep,
    if_none_match: IfNoneMatch = None,
) -> Response:
    """The planning session's 3D scene (docs/SCENE.md); ETag as the project's."""
    svc.check_session(session, principal, session_id)
    version = svc.session_scene_version(session, session_id)
    if _matches(if_none_match, version):
        return Response(status_code=304, headers={"ETag": _tag(version)})
    body = svc.session_scene(session, principal, session_id)
    return JSONResponse(body, headers={"ETag": _tag(body["version"])})


@router.get("/planning/sessions/{session_id}/steps/{index}/motion")
def step_motion(
    session_id: IdPath, index: StepIndex, session: SessionDep, principal: PrincipalDep
) -> dict[str, Any]:
    """The analytical model's motion of the step's observed shape under its action: {"index",
    "frames": [[[x, y, z] x 16], ...], "dt": s} (404: no such step, or no action)."""
    return svc.step_motion(session, principal, session_id, index)


@router.get(
    "/projects/{project_id}/images/{image_id}/thumbnail",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}}},
)
def image_thumbnail(
    *,
    project_id: IdPath,
    image_id: IdPath,
    session: SessionDep,
    principal: PrincipalDep,
    settings: SettingsDep,
    size: ThumbSize = 128,
) -> Response:
    """A JPEG of the image as stored, its longest side `size` px (at most the image's)."""
    data = svc.thumbnail(
        session,
        principal,
        project_id=project_id,
        image_id=image_id,
        size=size,
        data_dir=settings.data_dir,
        images_dir=settings.images_dir,
    )
    return Response(
        data, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=3600"}
    )


@router.get("/projects/{project_id}/trajectory", response_model=StoredTrajectory)
def get_trajectory(project_id: IdPath, session: SessionDep, principal: PrincipalDep) -> Any:
    """The project's stored recording trajectory (empty poses when none is stored)."""
    return svc.get_trajectory(session, principal, project_id=project_id)


@router.put("/projects/{project_id}/trajectory", response_model=StoredTrajectory)
def put_trajectory(
    project_id: IdPath,
    body: TrajectoryStore,
    session: SessionDep,
    principal: PrincipalDep,
    if_match: IfMatch = None,
) -> Any:
    """Store the project's recording trajectory: the body of POST /trajectory (planned with
    the project's hand-eye calibration, then stored) or {"poses": [{"T_robot_flange"}, ...]}
    (as POST /trajectory returns them); the scene draws them as its planned frustums."""
    request = body.request()
    poses = None if body.poses is None else [p.T_robot_flange for p in body.poses]
    response = svc.put_trajectory(
        session,
        principal,
        project_id=project_id,
        request=request,
        flange_poses=poses,
        if_match=if_match,
    )
    return response
