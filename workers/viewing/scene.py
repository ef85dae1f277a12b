"""The 3D scene descriptions (docs/SCENE.md) as pure builders: plain values in (numpy arrays,
dicts, the dataclasses below; no ORM), a JSON-ready dict out. Everything is in the robot frame,
metres; poses are 4x4 row-major lists mapping their local frame into the robot frame.

`project_scene`: what a labelling project looks like (camera frustums, the pen's instances and
their centrelines, what the last refinement changed, the planned trajectory). `session_scene`:
a planning session's steps on the table plane (observed, predicted, the action as an arrow and
an arc, the gripper's poses). `motion_frames`: the analytical model's motion under a step's
action, for the view's "play". `refinement_record`: what a label job stores of its multi-view
refinement (a Refinement row), which `project_scene` then shows.
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from workers.labeling.geometry import Intrinsics
from workers.labeling.multiview import RefineResult, dense_centreline
from workers.labeling.pipeline import centreline_from_touch_points, touch_points_in_robot_frame
from workers.labeling.refine_options import RefineOptions
from workers.planning.actions import grasp_poses, validate_action
from workers.planning.grasp import plan_poses

# the spacing of the drawn centrelines: the label job's dense samples (RefineOptions)
CENTRELINE_SPACING_M = RefineOptions().sample_spacing_m
MAX_CENTRELINE_SAMPLES = 2000  # a drawn centreline's samples at most (wider spacing beyond)
TABLE_MARGIN_M = 0.15  # the table drawn this far around what is on it, m
TABLE_MIN_SIZE_M = 0.6  # and at least this wide, m
API = "/api/v1"


@dataclass(frozen=True)
class ImageInfo:
    """What the scene reads of an image: T_robot_flange (4, 4) or None (not posed)."""

    id: int
    file_name: str
    camera_id: int | None
    width: int
    height: int
    T_robot_flange: Any = None
    n_masks: int = 0
    recording_id: int | None = None


@dataclass(frozen=True)
class InstanceInfo:
    """What the scene reads of an instance: the pen's (N, 3) points in `frame` ("tracker" or
    "robot"), m; diameter m."""

    id: int
    category: str
    diameter: float
    frame: str
    points: Any
    recording_id: int | None = None


@dataclass(frozen=True)
class RefinementInfo:
    """A Refinement row's values: instances [{"id", "centreline_robot"}], views [{"image_id",
    "T_robot_camera", "correction_mm", "correction_deg"}] (`refinement_record`)."""

    id: int
    job_id: int | None
    created_at: str
    instances: list[Any] = field(default_factory=list)
    views: list[Any] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)


def _m4(T: Any) -> list[list[float]]:
    """A 4x4 pose as a JSON list of float64 rows."""
    return np.asarray(T, dtype=np.float64).reshape(4, 4).tolist()


def _pts(P: Any) -> list[list[float]]:
    return np.asarray(P, dtype=np.float64).reshape(-1, 3).tolist()


def color_of(instance_id: int) -> list[int]:
    """A fixed [r, g, b] 0..255 colour per id (golden-ratio hues: neighbours differ)."""
    h = (0.07 + 0.618033988749895 * int(instance_id)) % 1.0
    r, g, b = colorsys.hsv_to_rgb(h, 0.7, 0.95)
    return [int(round(255 * r)), int(round(255 * g)), int(round(255 * b))]


def pose_correction(T_before: Any, T_after: Any) -> tuple[float, float]:
    """Two (4, 4) poses -> (how far the origin moved, mm; the rotation between them, deg)."""
    A, B = np.asarray(T_before, np.float64), np.asarray(T_after, np.float64)
    mm = 1000.0 * float(np.linalg.norm(B[:3, 3] - A[:3, 3]))
    cos = (float(np.trace(A[:3, :3].T @ B[:3, :3])) - 1.0) / 2.0
    return mm, math.degrees(math.acos(min(1.0, max(-1.0, cos))))


def distance_to_polyline(P: Any, C: Any) -> np.ndarray:
    """(M, 3) points, (K, 3) polyline -> (M,) distance of each point to the polyline, m."""
    P = np.asarray(P, np.float64).reshape(-1, 3)
    C = np.asarray(C, np.float64).reshape(-1, 3)
    if len(C) == 1:
        return np.linalg.norm(P - C[0], axis=1)
    if len(P) > 1000:  # (in blocks: the (M, K-1) temporaries stay small)
        return np.concatenate(
            [distance_to_polyline(P[k : k + 1000], C) for k in range(0, len(P), 1000)]
        )
    a, d = C[:-1], np.diff(C, axis=0)  # (K-1, 3) segment starts and directions
    dd = np.maximum((d * d).sum(1), 1e-24)
    # (M, K-1) by matrix products (no (M, K-1, 3) temporaries): pa = (p - a).d, |p - a|^2
    pa = P @ d.T - (a * d).sum(1)
    pa2 = (P * P).sum(1)[:, None] - 2 * P @ a.T + (a * a).sum(1)
    t = np.clip(pa / dd, 0.0, 1.0)
    return np.sqrt(np.maximum(pa2 - 2 * t * pa + t * t * dd, 0.0).min(1))


def labelled_centreline(
    inst: InstanceInfo, T_robot_tracker: Any, table_z: float
) -> tuple[np.ndarray, np.ndarray]:
    """An instance -> ((N, 3) pen points, (S, 3) dense centreline) in the robot frame, m: the
    centreline the label job projects (`centreline_from_touch_points`, then `dense_centreline`
    every CENTRELINE_SPACING_M; wider on a line too long for MAX_CENTRELINE_SAMPLES)."""
    P = touch_points_in_robot_frame(
        np.asarray(inst.points, np.float64), inst.frame, T_robot_tracker
    )
    C = centreline_from_touch_points(P, inst.diameter, table_z=table_z)
    length = float(np.linalg.norm(np.diff(C, axis=0), axis=1).sum())
    spacing = max(CENTRELINE_SPACING_M, length / MAX_CENTRELINE_SAMPLES)
    return P, dense_centreline(C, spacing)


def _table(xy: np.ndarray, z: float, default_center: Sequence[float]) -> dict[str, Any]:
    """The table rectangle around (K, 2) m points (TABLE_MARGIN_M around, TABLE_MIN_SIZE_M at
    least), on the plane z."""
    if len(xy) == 0:
        c = np.asarray(default_center, np.float64)
        size = np.array([TABLE_MIN_SIZE_M, TABLE_MIN_SIZE_M])
    else:
        lo, hi = xy.min(0), xy.max(0)
        c = (lo + hi) / 2
        size = np.maximum(hi - lo + 2 * TABLE_MARGIN_M, TABLE_MIN_SIZE_M)
    return {"z": float(z), "center": [float(c[0]), float(c[1]), float(z)], "size": size.tolist()}


def _lens(intr: Intrinsics | None) -> dict[str, Any]:
    """A camera's vertical field of view (rad) and aspect (w / h); nulls without one."""
    if intr is None:
        return {"fov_y": None, "aspect": None}
    return {
        "fov_y": 2.0 * math.atan2(intr.height / 2.0, intr.fy),
        "aspect": intr.width / intr.height,
    }


def project_scene(
    *,
    project: Mapping[str, Any],
    calibration: Mapping[str, Any],
    cameras: Mapping[int, Intrinsics],
    images: Sequence[ImageInfo],
    instances: Sequence[InstanceInfo],
    refinement: RefinementInfo | None = None,
    trajectory: Mapping[str, Any] | None = None,
    version: str = "",
    recordings: Mapping[int, Mapping[str, Any]] | None = None,
) -> dict[str, Any]:
    """A project's scene (docs/SCENE.md "GET /projects/{pid}/scene").

    project: {"id", "name"}; calibration: {"T_robot_tracker", "T_flange_camera": 4x4, "table_z":
    m} (defaults filled in); cameras: intrinsics by camera id; images in id order; trajectory:
    {"poses": [T_robot_flange 4x4, ...], ...} as stored (or None); recordings: the calibration
    of each recording by id, in `calibration`'s shape (an image or instance of a recording not
    given uses `calibration`). One frustum per image with a pose and a known camera, at
    T_robot_flange @ T_flange_camera of its recording (float64)."""
    pid = int(project["id"])
    T_rt = np.asarray(calibration["T_robot_tracker"], np.float64)
    T_fc = np.asarray(calibration["T_flange_camera"], np.float64)
    table_z = float(calibration["table_z"])
    own = dict(recordings or {})

    def of(rid: int | None) -> Mapping[str, Any]:  # the calibration of a recording's rows
        return own.get(rid, calibration) if rid is not None else calibration

    refined_views = {int(v["image_id"]): v for v in (refinement.views if refinement else [])}
    posed = [
        (im, cameras[im.camera_id])
        for im in images
        if im.T_robot_flange is not None and im.camera_id is not None and im.camera_id in cameras
    ]
    # every pose product at once: (V, 4, 4) flange poses @ (4, 4) hand-eye, float64
    flange = np.asarray([im.T_robot_flange for im, _ in posed], np.float64).reshape(-1, 4, 4)
    hand_eye = np.asarray(
        [of(im.recording_id)["T_flange_camera"] for im, _ in posed], np.float64
    ).reshape(-1, 4, 4)
    T_rc_all = (flange @ hand_eye).tolist()
    frustums = []
    for (im, intr), T_rc in zip(posed, T_rc_all, strict=True):
        rv = refined_views.get(im.id)
        frustums.append(
            {
                "image_id": im.id,
                "file_name": im.file_name,
                "camera_id": im.camera_id,
                "recording_id": im.recording_id,
                "T_robot_camera": T_rc,
                **_lens(intr),
                "width": im.width,
                "height": im.height,
                "thumbnail_url": f"{API}/projects/{pid}/images/{im.id}/thumbnail",
                "app_url": f"/#/p/{pid}/i/{im.id}",
                "n_masks": int(im.n_masks),
                "refined": None
                if rv is None
                else {
                    # (as the label job stored it: refinement_record's 4x4 list of floats)
                    "T_robot_camera": [[float(x) for x in row] for row in rv["T_robot_camera"]],
                    "correction_mm": float(rv["correction_mm"]),
                    "correction_deg": float(rv["correction_deg"]),
                },
            }
        )
    refined_lines = {
        int(r["id"]): np.asarray(r["centreline_robot"], np.float64)
        for r in (refinement.instances if refinement else [])
    }
    out_instances = []
    all_xy = []
    for inst in instances:
        rc = of(inst.recording_id)
        P, C = labelled_centreline(
            inst, np.asarray(rc["T_robot_tracker"], np.float64), float(rc["table_z"])
        )
        all_xy.append(P[:, :2])
        refined = None
        R = refined_lines.get(inst.id)
        if R is not None and len(R):
            d = distance_to_polyline(R, C) * 1000.0
            refined = {
                "centreline_robot": _pts(R),
                "job_id": refinement.job_id if refinement else None,
                "distance_mm": {"mean": float(d.mean()), "max": float(d.max())},
            }
        out_instances.append(
            {
                "id": inst.id,
                "category": inst.category,
                "recording_id": inst.recording_id,
                "diameter": float(inst.diameter),
                "color": color_of(inst.id),
                "points_robot": _pts(P),
                "centreline_robot": _pts(C),
                "refined": refined,
            }
        )
    lens = _lens(cameras[min(cameras)] if cameras else None)
    planned = [
        {"index": k, "T_robot_camera": (np.asarray(T, np.float64) @ T_fc).tolist(), **lens}
        for k, T in enumerate((trajectory or {}).get("poses") or [])
    ]
    xy = np.concatenate(all_xy) if all_xy else np.zeros((0, 2))
    return {
        "kind": "project",
        "project": {"id": pid, "name": str(project["name"])},
        "frame": "robot",
        "units": "m",
        "version": version,
        "robot": {"T_robot_base": np.eye(4).tolist()},
        "table": _table(xy, table_z, (0.45, 0.0)),
        "tracker": {"T_robot_tracker": T_rt.tolist()},
        "frustums": frustums,
        "planned": planned,
        "instances": out_instances,
        "refinement": None
        if refinement is None
        else {
            "id": refinement.id,
            "job_id": refinement.job_id,
            "created_at": refinement.created_at,
            "info": dict(refinement.info),
        },
    }


def refinement_record(
    res: RefineResult, image_ids: Sequence[int], T_believed: Sequence[Any]
) -> dict[str, Any]:
    """A label job's RefineResult over views `image_ids` (their poses as believed, (4, 4)) ->
    the Refinement row's {"instances", "views", "info"}: each refined instance's dense (S, 3) m
    centreline, each view's refined T_robot_camera with how far it moved (mm, deg). A
    refinement that fell back refined nothing: no instances or views, info.fallback says why."""
    info: dict[str, Any] = {
        "fallback": res.fallback,
        "inlier_fraction": float(res.inlier_fraction),
        "views": len(image_ids),
    }
    if res.fallback is not None:
        return {"instances": [], "views": [], "info": info}
    views = []
    for k, (iid, T0) in enumerate(zip(image_ids, T_believed, strict=True)):
        T1 = np.asarray(res.T_robot_camera[k], np.float64)
        mm, deg = pose_correction(T0, T1)
        views.append(
            {
                "image_id": int(iid),
                "T_robot_camera": _m4(T1),
                "correction_mm": mm,
                "correction_deg": deg,
            }
        )
    instances = [
        {"id": int(i.id), "centreline_robot": _pts(i.centreline_robot)} for i in res.instances
    ]
    return {"instances": instances, "views": views, "info": info}


# --- planning sessions ---------------------------------------------------------------------------
def _on_table(shape: Any, z: float) -> list[list[float]]:
    """(N, 2) m nodes -> [[x, y, z], ...] on the table plane z."""
    S = np.asarray(shape, np.float64).reshape(-1, 2)
    return np.column_stack([S, np.full(len(S), float(z))]).tolist()


def _step(step: Mapping[str, Any], z: float) -> dict[str, Any]:
    """One step's drawing: nodes on the table, the action's arrow and arc, the plan."""
    observed = np.asarray(step["observed"], np.float64)
    action = step.get("action")
    info = step.get("info") or {}
    out: dict[str, Any] = {
        "index": int(step["index"]),
        "error": float(step["error"]),
        "observed": _on_table(observed, z),
        "predicted": None if step.get("predicted") is None else _on_table(step["predicted"], z),
        "action": action,
        "grasped_edge": None,
        "arrow": None,
        "arc": None,
        "plan": None,
        "hold_reason": info.get("hold_reason")
        or (None if action is not None else "no action planned for this step"),
    }
    if action is None:
        return out
    a = validate_action(action)
    e = a["edge"]
    (x0, y0, yaw0), _ = grasp_poses(observed, a)
    out["grasped_edge"] = [e, e + 1]
    out["arrow"] = {"from": [x0, y0, z], "to": [x0 + a["dx"], y0 + a["dy"], z]}
    half = float(np.linalg.norm(observed[e + 1] - observed[e])) / 2
    out["arc"] = {
        "center": [x0 + a["dx"], y0 + a["dy"], z],
        "radius": max(half, 0.01),
        "start": yaw0,
        "dtheta": a["dtheta"],
    }
    # as the session planned it (its table, approach and diameter), else on the table plane
    out["plan"] = info.get("plan") or plan_poses(observed, a, table_z=z)
    return out


def session_scene(
    *,
    session: Mapping[str, Any],
    target: Any,
    steps: Sequence[Mapping[str, Any]],
    table_z: float = 0.0,
    version: str = "",
) -> dict[str, Any]:
    """A planning session's scene (docs/SCENE.md "GET /planning/sessions/{sid}/scene").

    session: {"id", "name", "project_id", "length", "mass"}; target (16, 2) m; steps in index
    order, each {"index", "error", "observed": (16, 2), "predicted": (16, 2) | None, "action":
    {...} | None, "info": {...}}; table_z: the table plane (the project's, 0 without one)."""
    z = float(table_z)
    tgt = np.asarray(target, np.float64).reshape(-1, 2)
    xy = [tgt] + [np.asarray(s["observed"], np.float64).reshape(-1, 2) for s in steps]
    return {
        "kind": "session",
        "session": {
            "id": int(session["id"]),
            "name": str(session.get("name") or ""),
            "project_id": session.get("project_id"),
            "length": float(session["length"]),
            "mass": float(session["mass"]),
        },
        "frame": "robot",
        "units": "m",
        "version": version,
        "table": _table(np.concatenate(xy), z, (0.45, 0.0)),
        "target": _on_table(tgt, z),
        "steps": [_step(s, z) for s in steps],
    }


def motion_frames(
    shape: Any,
    action: Mapping[str, Any],
    params: Sequence[float],
    *,
    table_z: float = 0.0,
    dt: float = 0.02,
) -> dict[str, Any]:
    """The analytical model's motion (models.simulator) of a (16, 2) m shape under an action,
    params (kd, kb, length, mass) -> {"frames": [[[x, y, z], ...] (16 nodes), ...] from the
    start through the 1.0 s motion and 0.5 s settle, one every dt s, "dt": s}. ValueError
    naming the bad input."""
    import torch

    from models.shapes import N_NODES
    from models.simulator import simulate

    S = np.asarray(shape, np.float64)
    if S.shape != (N_NODES, 2) or not np.isfinite(S).all():
        raise ValueError(f"shape: expected finite ({N_NODES}, 2) m, got {S.shape}")
    a = validate_action(dict(action))
    p = np.asarray(params, np.float64)
    if p.shape != (4,) or not np.isfinite(p).all() or (p <= 0).any():
        raise ValueError("params: expected 4 positive numbers (kd, kb, length, mass)")
    _, traj = simulate(
        torch.as_tensor(S[None]),
        torch.tensor([a["edge"]]),
        torch.tensor([[a["dx"], a["dy"], a["dtheta"]]], dtype=torch.float64),
        torch.as_tensor(p[None]),
        dt=dt,
        return_trajectory=True,
    )
    z = float(table_z)
    return {"frames": [_on_table(f, z) for f in traj[0].numpy()], "dt": float(dt)}
