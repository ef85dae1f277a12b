"""What the view reads, for one signed-in principal, with the API's own access checks: the
projects and sessions it may see, their scenes and versions (backend.services.scene),
thumbnails, and a clicked image with its masks."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from sqlalchemy import or_, select
from sqlalchemy.orm import Session

from backend.auth import Principal, get_project_for
from backend.errors import ServiceError
from backend.orm import Mask, Membership, PlanningSession, Project, User
from backend.settings import Settings

log = logging.getLogger("dlolab.viewer")

THUMBNAIL_PX = 160
PANEL_PX = 512  # (the service's thumbnail sizes are 16 .. 512)
# what a picker lists at most (the newest first beyond it would need paging: not in a dropdown)
MAX_CHOICES = 500


@dataclass(frozen=True)
class Choice:
    """A project or planning session a principal may open."""

    kind: str  # "project" | "session"
    id: int
    name: str

    @property
    def label(self) -> str:
        """What the picker shows."""
        return f"{self.name} (#{self.id})"


def visible_projects(session: Session, principal: Principal) -> list[Choice]:
    """The projects the principal may see (owner, member, admin), as GET /projects lists them."""
    stmt = select(Project.id, Project.name).order_by(Project.id)
    if not principal.is_admin:
        member_of = select(Membership.project_id).where(Membership.user_id == principal.user_id)
        stmt = stmt.where(or_(Project.owner_id == principal.user_id, Project.id.in_(member_of)))
    return [Choice("project", i, n) for i, n in session.execute(stmt.limit(MAX_CHOICES))]


def visible_sessions(session: Session, principal: Principal) -> list[Choice]:
    """The planning sessions the principal may see (its own without a project, its projects';
    admins all), as the API lists them (backend.auth.owned_or_project_clause)."""
    from backend.auth import owned_or_project_clause

    stmt = select(PlanningSession.id, PlanningSession.name).order_by(PlanningSession.id)
    if not principal.is_admin:
        stmt = stmt.where(
            owned_or_project_clause(principal, PlanningSession.owner_id, PlanningSession.project_id)
        )
    return [
        Choice("session", i, n or f"session {i}")
        for i, n in session.execute(stmt.limit(MAX_CHOICES))
    ]


def still_valid(session: Session, principal: Principal) -> bool:
    """Whether a signed-in user still exists (a deleted user is signed out)."""
    if principal.user_id is None:
        return True
    return session.get(User, principal.user_id) is not None


def scene_version(session: Session, kind: str, object_id: int) -> str:
    """The scene's version tag (one query): it changes whenever the scene would."""
    from backend.services import scene as svc

    if kind == "project":
        return svc.project_scene_version(session, object_id)
    return svc.session_scene_version(session, object_id)


def load_scene(session: Session, principal: Principal, kind: str, object_id: int) -> dict[str, Any]:
    """The scene (docs/SCENE.md) if the principal may see it; NotFound otherwise."""
    from backend.services import scene as svc

    if kind == "project":
        return svc.project_scene(session, principal, object_id)
    return svc.session_scene(session, principal, object_id)


def load_motion(
    session: Session, principal: Principal, session_id: int, index: int
) -> dict[str, Any] | None:
    """A step's motion frames for "play", or None when the step has no action."""
    from backend.services import scene as svc

    try:
        return svc.step_motion(session, principal, session_id, index)
    except ServiceError:
        return None


def _decode_jpeg(data: bytes) -> np.ndarray | None:
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return None if arr is None else cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)


def thumbnails(
    session: Session,
    principal: Principal,
    settings: Settings,
    *,
    project_id: int,
    image_ids: list[int],
    size: int = THUMBNAIL_PX,
) -> dict[int, np.ndarray]:
    """RGB thumbnails of those images (the service's, cached on disk by sha256); an image
    whose file is gone is left out."""
    from backend.services import scene as svc

    out: dict[int, np.ndarray] = {}
    for image_id in image_ids:
        try:
            data = svc.thumbnail(
                session,
                principal,
                project_id=project_id,
                image_id=image_id,
                size=size,
                data_dir=settings.data_dir,
                images_dir=settings.images_dir,
            )
        except ServiceError:
            continue
        rgb = _decode_jpeg(data)
        if rgb is not None:
            out[image_id] = rgb
    return out


def image_panel(
    session: Session,
    principal: Principal,
    settings: Settings,
    *,
    project_id: int,
    image_id: int,
    colors: dict[int, tuple[int, int, int]] | None = None,
) -> tuple[np.ndarray, int]:
    """A clicked image at PANEL_PX with its current masks over it (a person's edit wins over
    the machine's for the same DLO; an instance's mask in the instance's colour, `colors`),
    and how many masks; NotFound as the API."""
    from workers.labeling.coco import decode_rle

    get_project_for(session, principal, project_id)
    from backend.services import scene as svc

    data = svc.thumbnail(
        session,
        principal,
        project_id=project_id,
        image_id=image_id,
        size=PANEL_PX,
        data_dir=settings.data_dir,
        images_dir=settings.images_dir,
    )
    rgb = _decode_jpeg(data)
    if rgb is None:
        raise ValueError(f"image {image_id}: thumbnail does not decode")
    masks = list(
        session.execute(
            select(Mask).where(Mask.project_id == project_id, Mask.image_id == image_id)
        ).scalars()
    )
    chosen: dict[tuple[str, int | None], Mask] = {}
    for m in masks:
        key = (m.source, m.instance_id if m.source == "instance" else m.annotation_id)
        if key not in chosen or m.origin == "human":
            chosen[key] = m
    out = rgb.astype(np.float32)
    h, w = rgb.shape[:2]
    for k, m in enumerate(chosen.values()):
        try:
            full = decode_rle(m.rle)
        except Exception:  # noqa: BLE001 - a damaged RLE: show the image without it
            continue
        small = cv2.resize(full.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
        rgb_of = (colors or {}).get(m.instance_id or -1) or _PALETTE[k % len(_PALETTE)]
        color = np.array(rgb_of, dtype=np.float32)
        out[small] = out[small] * 0.45 + color * 0.55
    return out.clip(0, 255).astype(np.uint8), len(chosen)


_PALETTE = [(230, 60, 60), (60, 140, 230), (60, 200, 90), (230, 180, 40), (180, 80, 220)]
