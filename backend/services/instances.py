"""3D instances of a project: a DLO labelled once with the tracker pen (points on its top)."""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from backend.auth import Principal, get_project_for
from backend.errors import field_error
from backend.orm import Instance, Project
from backend.schemas_labeling import InstanceCreate, InstanceUpdate
from backend.services.common import (
    checked_recording,
    delete_row,
    expected_version,
    get_in_project,
    list_in_project,
    recording_filter,
    update_row,
)
from workers.labeling.pipeline import (
    Instance3D,
    centreline_from_touch_points,
    touch_points_in_robot_frame,
)


def centrelines_in_robot_frame(rows: list[Instance], calib: dict[str, Any]) -> list[Instance3D]:
    """Pen points -> robot frame (`calib`'s T_robot_tracker) -> centreline, diameter/2 below
    the touched tops on `calib`'s table: the label and pre-label jobs' 3D instances."""
    T_rt = np.asarray(calib["T_robot_tracker"], dtype=np.float64)
    out = []
    for inst in rows:
        P = touch_points_in_robot_frame(inst.points, inst.frame, T_rt)
        C = centreline_from_touch_points(P, inst.diameter, table_z=calib["table_z"])
        out.append(Instance3D(id=inst.id, centreline_robot=C, diameter_m=inst.diameter))
    return out


def check_category(project: Project, category: str) -> str:
    """422 when `category` is not one of the project's."""
    if category not in (project.categories or []):
        raise field_error(
            "category", f"{category!r} is not a category of the project ({project.categories})"
        )
    return category


def checked_points(points: list[list[float]], dim: int) -> np.ndarray:
    """Points as an (N, dim) float array; 422 naming the first point of the wrong size or not
    finite, or when all lie at one place."""
    for k, p in enumerate(points):
        if len(p) != dim:
            raise field_error(f"points.{k}", f"expected {dim} coordinates, got {len(p)}")
    P = np.asarray(points, dtype=np.float64)
    bad = np.flatnonzero(~np.isfinite(P).all(1))
    if bad.size:
        raise field_error(f"points.{bad[0]}", "not finite")
    if len(P) and float(np.ptp(P, axis=0).max()) <= 1e-9:
        # a line needs two places (a double click, a pen touched once): no direction to correct
        # along and no mask to draw but a dot
        raise field_error("points", "all points lie at one place: give at least 2 distinct points")
    return P


def create_instance(
    session: Session, principal: Principal, *, project_id: int, body: InstanceCreate
) -> Instance:
    """A DLO labelled once in 3D (tracker pen points on its top)."""
    project = get_project_for(session, principal, project_id, write=True)
    check_category(project, body.category)
    checked_points(body.points, 3)
    checked_recording(session, project_id, body.recording_id, "recording_id")
    instance = Instance(project_id=project_id, **body.model_dump())
    session.add(instance)
    session.commit()
    return instance


def get_instance(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    instance_id: int,
    write: bool = False,
) -> Instance:
    """A 3D instance of the project."""
    return get_in_project(
        session, principal, Instance, instance_id, project_id=project_id, write=write
    )


def update_instance(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    instance_id: int,
    body: InstanceUpdate,
    if_match: str | None = None,
) -> Instance:
    """Change a 3D instance (the fields given); with If-Match or the body's `version`, only
    while it is at that version (409 otherwise)."""
    expected = expected_version(if_match, body.version)
    instance = get_instance(
        session, principal, project_id=project_id, instance_id=instance_id, write=True
    )
    changes = body.model_dump(exclude_unset=True, exclude={"version"})
    project = session.get_one(Project, project_id)  # get_instance found it
    if "category" in changes:
        check_category(project, changes["category"])
    if "points" in changes:
        checked_points(changes["points"], 3)
    if "recording_id" in changes:
        checked_recording(session, project_id, changes["recording_id"], "recording_id")
    return update_row(session, instance, changes, expected=expected)


def list_instances(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    offset: int,
    limit: int,
    recording_id: int | None = None,
) -> dict[str, Any]:
    """3D instances of the project (`recording_id`: of that recording only; 0: the default)."""
    return list_in_project(
        session,
        principal,
        Instance,
        project_id=project_id,
        offset=offset,
        limit=limit,
        where=recording_filter(Instance, recording_id),
    )


def delete_instance(
    session: Session, principal: Principal, *, project_id: int, instance_id: int
) -> None:
    """Delete a 3D instance and its masks."""
    delete_row(
        session,
        get_instance(
            session, principal, project_id=project_id, instance_id=instance_id, write=True
        ),
    )
