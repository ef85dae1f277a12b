"""Planning use cases: simulate, predict, estimate, best action, perceive, and sessions."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend.auth import Principal
from backend.errors import Conflict, NotFound, field_error
from backend.orm import PlanningSession, PlanningStep
from backend.runtime_core import Runtime
from backend.services.common import lock_row, paginate
from models.polylines import arc_length, resample_by_count
from models.shapes import MAX_DISPLACEMENT, MAX_ROTATION, N_NODES, shape_error
from workers.labeling.geometry import Intrinsics, as_transform

LENGTH_TOLERANCE = 0.10
SIMULATOR_INFO = {
    "name": "mass-spring simulator (models.simulator)",
    "kind": "simulator",
    "weights_sha256": None,
}


def planning_model(runtime: Runtime) -> tuple[Any, dict[str, Any]]:
    """The process's planning model (neural when its weights load), loaded once."""
    if "planning_model" not in runtime.cache:
        from workers.planning.model import load_planning_model

        model, info = load_planning_model("auto", dtype=runtime.settings.dynamics_dtype)
        manifest = info.get("manifest") or {}
        runtime.cache["planning_model"] = (
            model,
            {
                "name": manifest.get("model_name", "dlolab-dynamics")
                if info["kind"] == "neural"
                else SIMULATOR_INFO["name"],
                "kind": info["kind"],
                "weights_sha256": manifest.get("weights_sha256"),
            },
        )
    return runtime.cache["planning_model"]


def neural_model(runtime: Runtime) -> tuple[Any, dict[str, Any]]:
    """The neural model; 503-like error when no weights ship."""
    model, info = planning_model(runtime)
    if info["kind"] != "neural":
        from backend.errors import ServiceError

        class Unavailable(ServiceError):
            status_code = 503

        raise Unavailable("the neural DLO model has no shipped weights")
    return model, info


def checked_shape(
    points: list[list[float]], field: str, *, length: float | None = None
) -> np.ndarray:
    """A polyline (N >= 2, 2) m -> 16 nodes by equal arc length; 422 naming the field."""
    for k, p in enumerate(points):
        if len(p) != 2:
            raise field_error(f"{field}.{k}", f"expected [x, y], got {len(p)} numbers")
    P = np.asarray(points, dtype=np.float64)
    if not np.isfinite(P).all():
        raise field_error(field, "contains non-finite numbers")
    L = float(arc_length(P))
    if L <= 1e-6:
        raise field_error(field, "has zero length")
    if length is not None and abs(L - length) > LENGTH_TOLERANCE * length:
        raise field_error(
            field,
            f"arc length {L:.4f} m differs from params.length {length:.4f} m by more than 10 %",
        )
    return resample_by_count(P, N_NODES)


def checked_action(action: dict[str, Any], field: str = "action") -> dict[str, Any]:
    """Contract bounds on an action: |(dx, dy)| <= 0.10 m, |dtheta| <= pi/4."""
    dx, dy, dth = (float(action[k]) for k in ("dx", "dy", "dtheta"))
    if not all(math.isfinite(v) for v in (dx, dy, dth)):
        raise field_error(field, "dx, dy, dtheta must be finite")
    if math.hypot(dx, dy) > MAX_DISPLACEMENT + 1e-12:
        raise field_error(f"{field}.dx", f"displacement {math.hypot(dx, dy):.4g} m exceeds 0.10 m")
    if abs(dth) > MAX_ROTATION + 1e-12:
        raise field_error(f"{field}.dtheta", f"|dtheta| = {abs(dth):.4f} rad exceeds pi/4")
    return {"edge": int(action["edge"]), "dx": dx, "dy": dy, "dtheta": dth}


def _params_vec(p: dict[str, Any]) -> np.ndarray:
    return np.array([p["kd"], p["kb"], p["length"], p["mass"]], dtype=np.float64)


def _one(
    model: Any, shape: np.ndarray, action: dict[str, Any], params: np.ndarray, dtype: torch.dtype
) -> np.ndarray:
    with torch.no_grad():
        out = model(
            torch.as_tensor(shape, dtype=dtype)[None],
            torch.tensor([action["edge"]]),
            torch.tensor([[action["dx"], action["dy"], action["dtheta"]]], dtype=dtype),
            torch.as_tensor(params, dtype=dtype)[None],
        )
    return out[0].detach().to(torch.float64).numpy()


def simulate(body: dict[str, Any]) -> dict[str, Any]:
    """The analytical model's result of one action."""
    from models.simulator import simulate as sim

    shape = checked_shape(body["shape"], "shape", length=body["params"]["length"])
    action = checked_action(body["action"])
    params = _params_vec(body["params"])
    out = sim(
        torch.as_tensor(shape)[None],
        torch.tensor([action["edge"]]),
        torch.tensor([[action["dx"], action["dy"], action["dtheta"]]], dtype=torch.float64),
        torch.as_tensor(params)[None],
    )
    return {"shape": out[0].numpy().tolist(), "model": SIMULATOR_INFO}


def predict(runtime: Runtime, body: dict[str, Any]) -> dict[str, Any]:
    """The neural model's prediction of one action."""
    shape = checked_shape(body["shape"], "shape", length=body["params"]["length"])
    action = checked_action(body["action"])
    model, info = neural_model(runtime)
    out = _one(model, shape, action, _params_vec(body["params"]), torch.float32)
    return {"shape": out.tolist(), "model": info}


def _observations(body_obs: list[dict[str, Any]], length: float) -> list[tuple]:
    obs = []
    for k, o in enumerate(body_obs):
        initial = checked_shape(o["initial"], f"observations.{k}.initial", length=length)
        final = checked_shape(o["final"], f"observations.{k}.final", length=length)
        a = checked_action(o["action"], f"observations.{k}.action")
        obs.append((initial, a["edge"], np.array([a["dx"], a["dy"], a["dtheta"]]), final))
    return obs


def estimate(runtime: Runtime, body: dict[str, Any]) -> dict[str, Any]:
    """kd, kb (kb/kd and its uncertainty) that explain the observations best."""
    from workers.planning.estimation import estimate_params

    obs = _observations(body["observations"], body["length"])
    model, info = planning_model(runtime)
    est = estimate_params(
        obs,
        length=body["length"],
        mass=body["mass"],
        model=model,
        method=body.get("method", "gradient"),
    )
    return {
        "kd": est.kd,
        "kb": est.kb,
        "ratio": est.ratio,
        "ratio_uncertainty": est.ratio_uncertainty,
        "ratio_interval": list(est.ratio_interval),
        "loss": est.loss,
        "loss_curve": est.loss_curve,
        "method": est.method,
        "split_rule": est.split_rule,
        "seconds": est.seconds,
        "model": info,
    }


def best_action(runtime: Runtime, body: dict[str, Any]) -> dict[str, Any]:
    """The valid action whose predicted result is closest to the target."""
    from workers.planning.actions import best_action as search

    t0 = time.perf_counter()
    length = body["params"]["length"]
    shape = checked_shape(body["shape"], "shape", length=length)
    target = checked_shape(body["target"], "target", length=length)
    model, info = planning_model(runtime)
    ba = search(
        shape,
        target,
        _params_vec(body["params"]),
        model=model,
        restarts=body.get("restarts", 4),
        steps=body.get("steps", 50),
        horizon=body.get("horizon", 1),
        seed=body.get("seed", 0),
    )
    out = ba.as_dict()
    out["grasp_before"] = dict(zip(("x", "y", "yaw"), ba.grasp_before, strict=True))
    out["grasp_after"] = dict(zip(("x", "y", "yaw"), ba.grasp_after, strict=True))
    out["sequence_error"] = None if math.isnan(ba.sequence_error) else ba.sequence_error
    out["model"] = info
    out["seconds"] = time.perf_counter() - t0
    return out


# --- perception ----------------------------------------------------------------------------------
def _perceive_meta(
    meta: dict[str, Any],
) -> tuple[Intrinsics, np.ndarray, float, np.ndarray | None]:
    try:
        intr = Intrinsics.from_dict(meta["intrinsics"])
    except ValueError as exc:
        raise field_error("meta." + str(exc).split(": ")[0], str(exc).partition(": ")[2]) from exc
    try:
        T = as_transform(meta["T_robot_camera"], name="T_robot_camera")
    except ValueError as exc:
        raise field_error("meta.T_robot_camera", str(exc).partition(": ")[2]) from exc
    prev = meta.get("previous")
    previous = checked_shape(prev, "meta.previous") if prev is not None else None
    return intr, T, float(meta.get("table_z", 0.0)), previous


def perceive(
    mask: np.ndarray,
    meta: dict[str, Any],
    *,
    all_dlos: bool,
    image: np.ndarray | None = None,
) -> dict[str, Any]:
    """Mask -> line graph(s) on the table: 16 nodes and measured length. Every DLO (all_dlos)
    also comes with its visible pixels as a COCO RLE `mask`: with the (H, W, 3) RGB photo
    `image`, a crossing's pixels go to the DLO on top (workers.planning.instances)."""
    from workers.labeling.coco import encode_rle
    from workers.planning.instances import perceive_instances
    from workers.planning.perception import perceive_mask

    intr, T, table_z, previous = _perceive_meta(meta)
    if mask.shape != (intr.height, intr.width):
        raise field_error(
            "file",
            f"mask is {mask.shape[1]}x{mask.shape[0]} but the intrinsics "
            f"say {intr.width}x{intr.height}",
        )
    if image is not None and image.shape[:2] != mask.shape:
        raise field_error(
            "image",
            f"photo is {image.shape[1]}x{image.shape[0]} but the mask is "
            f"{mask.shape[1]}x{mask.shape[0]}",
        )
    kw: dict[str, Any] = dict(intrinsics=intr, T_robot_camera=T, table_z=table_z, previous=previous)
    try:
        if all_dlos:
            found, labels = perceive_instances(mask, image=image, **kw)
            return {
                "dlos": [
                    {**_perceived(p), "mask": encode_rle(labels == j + 1)}
                    for j, p in enumerate(found)
                ],
                "crossings": "on top" if image is not None else "shared",
            }
        return _perceived(perceive_mask(mask, **kw))
    except ValueError as exc:
        raise field_error("file", str(exc)) from exc


def perceive_points(points: np.ndarray, meta: dict[str, Any], *, all_dlos: bool) -> dict[str, Any]:
    """Point cloud (robot frame) -> table plane removed -> the same perception path."""
    from workers.planning.pointcloud import perceive_cloud

    intr, T, _, previous = _perceive_meta(meta)
    try:
        found = perceive_cloud(
            points, intrinsics=intr, T_robot_camera=T, previous=previous, all_dlos=all_dlos
        )
    except ValueError as exc:
        raise field_error("file", str(exc)) from exc
    if isinstance(found, list):  # all_dlos: every DLO
        return {"dlos": [_perceived(p) for p in found]}
    return _perceived(found)


def _perceived(p: Any) -> dict[str, Any]:
    return {
        "shape": np.asarray(p.shape).tolist(),
        "length": float(p.length),
        "width_px": float(p.width_px),
        "dense_px": np.asarray(p.dense_px)[:: max(1, len(p.dense_px) // 400)].round(2).tolist(),
    }


# --- sessions ------------------------------------------------------------------------------------
SESSION_SETTINGS = {  # what a session keeps in its options beside the horizon, with defaults
    "learn": True,
    "explore": 0,
    "hold_margin": 0.0005,  # m
    "tolerance": 0.005,  # m
    "table_z": None,  # m (None: the plane z = 0)
    "approach_height": 0.05,  # m
    "diameter": 0.01,  # m
    "colour_key": None,  # {"dlo": [r, g, b], "table": [r, g, b]}: for RGB observations
}


def _settings(body: dict[str, Any]) -> dict[str, Any]:
    return {
        k: body.get(k, v) if body.get(k) is not None else v for k, v in SESSION_SETTINGS.items()
    }


def _setting(row: PlanningSession, key: str) -> Any:
    """A session setting (sessions from before a setting existed: its default)."""
    return (row.options or {}).get(key, SESSION_SETTINGS[key])


def _check_colour_key(key: dict[str, Any], field: str) -> None:
    """422 naming the field for a colour key whose two colours are too alike to segment by."""
    from workers.planning.observe import MIN_KEY_SEPARATION, key_separation

    if key_separation(key["dlo"], key["table"]) < MIN_KEY_SEPARATION:
        raise field_error(
            field,
            f"the DLO's colour {key['dlo']} and the table's {key['table']} are too alike to "
            "tell apart",
        )


def create_session(
    session: Session, principal: Principal, runtime: Runtime, *, body: dict[str, Any]
) -> PlanningSession:
    """A planning session: the DLO, its parameters (given, estimated or mid) and a target."""
    from backend.auth import get_project_for
    from workers.planning.targets import target_shape

    length, mass = body["length"], body["mass"]
    if body.get("project_id") is not None:
        get_project_for(session, principal, body["project_id"], write=True)
    if body.get("colour_key") is not None:
        _check_colour_key(body["colour_key"], "colour_key")
    if body.get("segmenter_id") is not None:
        from backend.services.segmenters import segmenter_for_session

        segmenter_for_session(session, principal, body["segmenter_id"])
    estimation: dict[str, Any] = {}
    if body.get("observations"):
        est = estimate(
            runtime,
            {
                "observations": body["observations"],
                "length": length,
                "mass": mass,
                "method": "gradient",
            },
        )
        kd, kb, source = est["kd"], est["kb"], "estimated"
        estimation = {
            k: est[k]
            for k in ("ratio", "ratio_uncertainty", "loss", "method", "split_rule", "loss_curve")
        }
    elif body.get("kd") is not None and body.get("kb") is not None:
        kd, kb, source = body["kd"], body["kb"], "given"
    else:
        kd, kb, source = 15.0, 0.75, "mid"
    target = body["target"]
    if isinstance(target, str):
        centre = body.get("target_centre") or [0.45, 0.0]
        nodes = target_shape(
            target, length, centre=tuple(centre), angle=body.get("target_angle", 0.0)
        )
        kind = target
    else:
        nodes = checked_shape(target, "target", length=length)
        kind = "custom"
    row = PlanningSession(
        owner_id=principal.user_id,
        project_id=body.get("project_id"),
        name=body.get("name", ""),
        length=length,
        mass=mass,
        kd=kd,
        kb=kb,
        params_source=source,
        estimation=estimation,
        target_kind=kind,
        target=np.asarray(nodes).tolist(),
        options={"horizon": body.get("horizon", 1), **_settings(body)},
        prior_observations=body.get("observations") or None,
        segmenter_id=body.get("segmenter_id"),
    )
    session.add(row)
    session.commit()
    return row


def get_session(
    session: Session, principal: Principal, *, session_id: int, write: bool = False
) -> PlanningSession:
    """A planning session the caller may see (404 otherwise) and, for `write`, change (403):
    a session in a project is its members' (viewers read only, as with images), one without a
    project its creator's; admins see all (backend.auth.owned_or_project_role). The scene and
    the viewer's tickets check sessions through this."""
    from backend.auth import WRITE_ROLES, owned_or_project_role

    row = session.get(PlanningSession, session_id)
    role = (
        None
        if row is None
        else owned_or_project_role(
            session, principal, owner_id=row.owner_id, project_id=row.project_id
        )
    )
    if row is None or role is None:
        raise NotFound(f"planning session {session_id} not found")
    if write and role not in WRITE_ROLES:
        from backend.errors import Forbidden

        raise Forbidden(f"role {role!r} cannot change planning session {session_id}")
    return row


def list_sessions(
    session: Session, principal: Principal, *, offset: int, limit: int
) -> dict[str, Any]:
    """The planning sessions the caller may see: its own without a project, its projects'."""
    from backend.auth import owned_or_project_clause

    stmt = select(PlanningSession).order_by(PlanningSession.id)
    if not principal.is_admin:
        stmt = stmt.where(
            owned_or_project_clause(principal, PlanningSession.owner_id, PlanningSession.project_id)
        )
    return paginate(session, stmt, offset=offset, limit=limit)


def _next_index(session: Session, session_id: int) -> int:
    """The index the session's next step takes (its steps are 0, 1, ...)."""
    last = session.execute(
        select(func.max(PlanningStep.index)).where(PlanningStep.session_id == session_id)
    ).scalar()
    return 0 if last is None else int(last) + 1


def _taken(session_id: int, index: int) -> Conflict:
    return Conflict(
        f"planning session {session_id} recorded step {index} from another observation while "
        "this one was planned: post the observation again (it was not recorded)"
    )


def _initial_estimate(row: PlanningSession) -> Any:
    """The session's estimate before its own observations (from its creation)."""
    from workers.planning.learning import SessionEstimate

    sigma = (row.estimation or {}).get("ratio_uncertainty")
    return SessionEstimate.initial(
        row.kd, row.kb, row.params_source, sigma if isinstance(sigma, (int, float)) else None
    )


def _current_estimate(row: PlanningSession, steps: list[PlanningStep]) -> Any:
    """The estimate the session's last step planned with (the initial one before any)."""
    from workers.planning.learning import SessionEstimate

    for s in reversed(steps):
        if s.estimate:
            return SessionEstimate.from_dict(s.estimate)
    return _initial_estimate(row)


def _learn(
    runtime: Runtime,
    row: PlanningSession,
    *,
    steps: list[PlanningStep],
    observed: np.ndarray,
    executed: dict[str, Any] | None,
    seed: int,
) -> Any:
    """Re-estimate kd, kb from every executed step (and the creation's observations), warm
    from the last estimate -> SessionEstimate."""
    from workers.planning.learning import step_observations

    previous = _current_estimate(row, steps)
    if not _setting(row, "learn"):
        return previous
    pairs = [(s.observed, s.executed_action) for s in steps] + [(observed, executed)]
    obs = step_observations(pairs)
    if not obs:
        return previous
    prior = _observations(row.prior_observations or [], row.length)
    from workers.planning.learning import learn

    model, _ = planning_model(runtime)
    return learn(
        prior + obs, length=row.length, mass=row.mass, model=model, previous=previous, seed=seed
    )


def _plan_step(runtime: Runtime, row: PlanningSession, step: PlanningStep, est: Any) -> str:
    """Plan the step's action with the estimate `est` (`workers.planning.learning.plan_next`:
    exploring, toward the target, or none with step.hold_reason) -> the session's status."""
    from workers.planning.actions import grasp_poses
    from workers.planning.grasp import plan_poses
    from workers.planning.learning import plan_next

    model, info = planning_model(runtime)
    observed = np.asarray(step.observed)
    nxt = plan_next(
        observed,
        row.target,
        est,
        index=step.index,
        length=row.length,
        mass=row.mass,
        model=model,
        explore=int(_setting(row, "explore")),
        tolerance=float(_setting(row, "tolerance")),
        margin=float(_setting(row, "hold_margin")),
        horizon=int(row.options.get("horizon", 1)),
    )
    step.estimate = est.as_dict()
    step.action, step.hold_reason = nxt.action, nxt.hold_reason
    step.predicted = None if nxt.predicted is None else nxt.predicted.tolist()
    step.predicted_error = nxt.predicted_error
    if nxt.action is None:
        step.info = {"mode": nxt.mode, "hold_reason": nxt.hold_reason, "model": info}
        return nxt.status
    before, after = grasp_poses(observed, nxt.action)
    extra = {} if nxt.disagreement is None else {"disagreement": nxt.disagreement}
    step.info = {
        "mode": nxt.mode,
        **extra,
        "grasp_before": dict(zip(("x", "y", "yaw"), before, strict=True)),
        "grasp_after": dict(zip(("x", "y", "yaw"), after, strict=True)),
        "model": info,
        "plan": plan_poses(
            observed,
            nxt.action,
            table_z=float(_setting(row, "table_z") or 0.0),
            approach_m=float(_setting(row, "approach_height")),
            lift_m=float(_setting(row, "approach_height")),
            diameter_m=float(_setting(row, "diameter")),
            model=info,
        ),
    }
    return nxt.status


def _table_plane(session: Session, row: PlanningSession) -> float:
    """The session's table plane z: its `table_z` setting, else its project's, else 0."""
    z = _setting(row, "table_z")
    if z is None and row.project_id is not None:
        from backend.orm import Project

        z = session.execute(select(Project.table_z).where(Project.id == row.project_id)).scalar()
    return float(z or 0.0)


def _see(
    session: Session,
    row: PlanningSession,
    steps: list[PlanningStep],
    body: dict[str, Any],
    runtime: Runtime | None = None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """A multipart observation (`body["meta"]` with its `kind`, `body["data"]`: the decoded
    mask, photo or cloud) -> (the 16 nodes the session saw, what it stores with the step).
    422 naming `file` for no DLO, several DLOs or a length more than 25 % off the session's;
    `meta.colour_key` for a photo without a colour key. Node 0 follows `meta.previous`, else
    the last step's, else it is the end with the smaller robot x (as /planning/perceive).
    A photo of a session with a segmenter (and no `meta.colour_key`) is segmented by it."""
    from workers.labeling.coco import encode_rle
    from workers.planning.observe import BadObservation, colour_mask, see_mask
    from workers.planning.pointcloud import cloud_to_mask

    meta, data = body["meta"], body["data"]
    kind = meta.get("kind", "mask")
    intr, T, _, previous = _perceive_meta({**meta, "table_z": 0.0})
    if previous is None and steps:
        previous = np.asarray(steps[-1].observed, dtype=np.float64)
    table_z = meta.get("table_z")
    if table_z is None:
        table_z = _table_plane(session, row)
    extra: dict[str, Any] = {}
    try:
        if kind == "cloud":
            mask, table_z = cloud_to_mask(data, intrinsics=intr, T_robot_camera=T)
        else:
            size = data.shape[:2]
            if size != (intr.height, intr.width):
                raise field_error(
                    "file",
                    f"the {kind} is {size[1]}x{size[0]} but the intrinsics say "
                    f"{intr.width}x{intr.height}",
                )
            if kind == "image" and row.segmenter_id and not meta.get("colour_key") and runtime:
                from backend.services.segmenters import segment_photo

                mask, extra["segmenter"] = segment_photo(
                    session, runtime.settings, row.segmenter_id, data
                )
            elif kind == "image":
                key = meta.get("colour_key") or _setting(row, "colour_key")
                if meta.get("colour_key"):
                    _check_colour_key(key, "meta.colour_key")
                if not key:
                    raise field_error(
                        "meta.colour_key",
                        "an RGB observation needs the DLO's and table's colours: the "
                        "session's colour_key or meta.colour_key",
                    )
                mask = colour_mask(data, key["dlo"], key["table"])
                extra["colour_key"] = {"dlo": list(key["dlo"]), "table": list(key["table"])}
            else:
                mask = np.asarray(data, dtype=bool)
        seen = see_mask(
            mask,
            intrinsics=intr,
            T_robot_camera=T,
            table_z=float(table_z),
            previous=previous,
            length=row.length,
        )
    except BadObservation as exc:
        raise field_error("file", f"{exc.problem}: {exc}") from exc
    except ValueError as exc:
        raise field_error("file", str(exc)) from exc
    dense = seen.dense_px[:: max(1, len(seen.dense_px) // 400)]
    record = {
        "kind": kind,
        "size": [int(mask.shape[1]), int(mask.shape[0])],
        "mask": encode_rle(seen.mask),
        "dense_px": np.asarray(dense).round(2).tolist(),
        "length": seen.length,
        "width_px": seen.width_px,
        "table_z": seen.table_z,
        "n_dlos": seen.n_dlos,
        "intrinsics": meta["intrinsics"],
        "T_robot_camera": np.asarray(T).tolist(),
        **extra,
    }
    return seen.shape, record


def step_mask(session: Session, principal: Principal, *, session_id: int, index: int) -> np.ndarray:
    """The (H, W) bool mask a step's observation was perceived from (404 for a shape)."""
    from workers.labeling.coco import decode_rle

    get_session(session, principal, session_id=session_id)
    step = session.execute(
        select(PlanningStep).where(
            PlanningStep.session_id == session_id, PlanningStep.index == index
        )
    ).scalar_one_or_none()
    if step is None or not step.observation:
        raise NotFound(f"planning session {session_id} has no observed mask at step {index}")
    return decode_rle(step.observation["mask"])


def post_observation(
    session: Session,
    principal: Principal,
    runtime: Runtime,
    *,
    session_id: int,
    body: dict[str, Any],
) -> PlanningStep:
    """Record an observed shape, and plan the next action toward the target.

    Concurrent observations of one session are serialised: on PostgreSQL the session's row is
    locked (SELECT ... FOR UPDATE) from reading the next index to the commit, so they take
    consecutive indices in turn. SQLite has no row locks and holding its database write lock
    through the search would stall every writer: the step is planned first, then the write
    lock taken and the index checked again; one that another observation took meanwhile is a
    409 (not recorded), never a 500 or two steps with one index."""
    row = get_session(session, principal, session_id=session_id, write=True)
    if principal.role == "viewer":
        from backend.errors import Forbidden

        raise Forbidden("viewers cannot change planning sessions")
    if body.get("shape") is not None:
        observed = checked_shape(body["shape"], "shape", length=row.length)
    row_locks = session.get_bind().dialect.name != "sqlite"
    if row_locks:
        lock_row(session, PlanningSession, row.id)
    index = _next_index(session, row.id)
    steps = list(
        session.execute(
            select(PlanningStep)
            .where(PlanningStep.session_id == row.id)
            .order_by(PlanningStep.index)
        ).scalars()
    )
    seen = None
    if body.get("shape") is None:  # a mask, photo or cloud: the session perceives it
        observed, seen = _see(session, row, steps, body, runtime)
    if body.get("executed_action_given"):
        executed = body.get("executed_action")  # what the cell says ran (null: nothing)
    else:
        executed = steps[-1].action if steps else None  # the last step's planned action
    if executed is not None:
        executed = checked_action(executed, "executed_action")
    if not steps:
        executed = None  # nothing ran before the first step
    err = float(shape_error(observed, np.asarray(row.target)))
    step = PlanningStep(
        session_id=row.id,
        index=index,
        observed=observed.tolist(),
        error=err,
        executed_action=executed,
        observation=seen,
    )
    est = _learn(runtime, row, steps=steps, observed=observed, executed=executed, seed=index)
    status = row.status
    if body.get("plan", True):
        status = _plan_step(runtime, row, step, est)
    else:
        step.estimate = est.as_dict()
    if not row_locks:
        lock_row(session, PlanningSession, row.id)
        if _next_index(session, row.id) != index:
            session.rollback()
            raise _taken(row.id, index)
    if est.source == "learned":
        row.kd, row.kb, row.params_source = est.kd, est.kb, "learned"
        row.estimation = {
            **{k: v for k, v in (row.estimation or {}).items() if k != "learned"},
            "learned": est.as_dict(),
        }
    row.status = status
    session.add(step)
    try:
        session.commit()
    except IntegrityError as exc:  # (the locks above make this the last line of defence)
        session.rollback()
        raise _taken(row.id, index) from exc
    return step


def delete_session(session: Session, principal: Principal, *, session_id: int) -> None:
    """Delete a session with its steps."""
    row = get_session(session, principal, session_id=session_id, write=True)
    session.delete(row)
    session.commit()
