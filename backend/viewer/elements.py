"""What the 3D view draws, as data: a scene description (docs/SCENE.md) in, named elements out.

Pure functions, no viser and no database: `build_elements` turns a scene dict, the layers a
visitor turned on and the picked planning step into `{name: Element}`, and `diff` compares two
such maps by name and content digest, so that a redraw sends only what changed. The painter
(`backend.viewer.painter`) turns elements into viser calls. Tests feed hand-made dicts.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

# layer key -> what the visitor's checkbox says
# the layers a session scene has (the others are a project's)
SESSION_LAYERS = frozenset({"table", "planning"})
LAYERS: dict[str, str] = {
    "frustums": "Camera frustums",
    "thumbnails": "Thumbnails",
    "pen": "Pen points",
    "centrelines": "Centrelines",
    "refined": "Refined",
    "planned": "Planned trajectory",
    "table": "Table and frames",
    "planning": "Planning step",
}
DEFAULT_LAYERS = frozenset(LAYERS)

# colours (0..255): what the legend shows
COLORS: dict[str, tuple[int, int, int]] = {
    "frustum": (90, 90, 110),
    "refined_frustum": (40, 170, 90),
    "planned": (230, 140, 30),
    "table": (200, 200, 190),
    "observed": (220, 60, 60),
    "target": (40, 180, 60),
    "predicted": (240, 170, 40),
    "grasp": (40, 90, 240),
    "arrow": (40, 90, 240),
}

# frustums go in batches of this many (by image id): a changed image re-sends one batch
FRUSTUM_CHUNK = 100
# at most this many textured frustums and this many refined-frustum labels (individual nodes;
# more cost ~0.7 ms each on every first draw): spread evenly over the images
MAX_THUMBNAILS = 100
MAX_FRUSTUM_LABELS = 100
FRUSTUM_SCALE_M = 0.03


@dataclass(frozen=True)
class Element:
    """One scene node to draw: its viser `kind` (the painter's method), its arguments, and
    `meta` for the painter (click targets, thumbnails) that viser never sees."""

    kind: str
    args: dict[str, Any]
    meta: dict[str, Any] = field(default_factory=dict)

    @cached_property
    def digest(self) -> str:
        """A content hash over kind, args and meta: equal digests draw the same."""
        h = hashlib.sha1(self.kind.encode())
        _feed(h, self.args)
        _feed(h, self.meta)
        return h.hexdigest()


def _feed(h: Any, value: Any) -> None:
    """Hash nested dicts / lists / arrays / scalars deterministically."""
    if isinstance(value, np.ndarray):
        h.update(str(value.dtype).encode() + str(value.shape).encode())
        h.update(np.ascontiguousarray(value).tobytes())
    elif isinstance(value, Mapping):
        for key in sorted(value):
            h.update(b"k" + str(key).encode())
            _feed(h, value[key])
    elif isinstance(value, list | tuple):
        h.update(b"[%d" % len(value))
        for item in value:
            _feed(h, item)
    else:
        h.update(b"v" + repr(value).encode())


@dataclass(frozen=True)
class Diff:
    """Names to add, to update (drawn again) and to remove."""

    added: tuple[str, ...]
    updated: tuple[str, ...]
    removed: tuple[str, ...]

    @property
    def empty(self) -> bool:
        """Nothing to send."""
        return not (self.added or self.updated or self.removed)


def diff(old: Mapping[str, str], new: Mapping[str, Element]) -> Diff:
    """Compare the digests drawn (`old`: name -> digest) with the elements wanted."""
    added = tuple(n for n in new if n not in old)
    updated = tuple(n for n in new if n in old and old[n] != new[n].digest)
    removed = tuple(n for n in old if n not in new)
    return Diff(added=added, updated=updated, removed=removed)


# --- geometry helpers -------------------------------------------------------------------------


def matrices_to_wxyz(T: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses -> (N, 4) unit quaternions (w, x, y, z), w >= 0 (Shepperd's method)."""
    R = np.asarray(T, dtype=float)[:, :3, :3]
    n = len(R)
    q = np.empty((n, 4))
    tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    diag = np.stack([R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=1)
    best = np.argmax(np.concatenate([tr[:, None], diag], axis=1), axis=1)
    for i in range(n):
        r = R[i]
        if best[i] == 0:
            s = math.sqrt(max(tr[i] + 1.0, 1e-12)) * 2
            q[i] = [
                0.25 * s,
                (r[2, 1] - r[1, 2]) / s,
                (r[0, 2] - r[2, 0]) / s,
                (r[1, 0] - r[0, 1]) / s,
            ]
        elif best[i] == 1:
            s = math.sqrt(max(1.0 + r[0, 0] - r[1, 1] - r[2, 2], 1e-12)) * 2
            q[i] = [
                (r[2, 1] - r[1, 2]) / s,
                0.25 * s,
                (r[0, 1] + r[1, 0]) / s,
                (r[0, 2] + r[2, 0]) / s,
            ]
        elif best[i] == 2:
            s = math.sqrt(max(1.0 + r[1, 1] - r[0, 0] - r[2, 2], 1e-12)) * 2
            q[i] = [
                (r[0, 2] - r[2, 0]) / s,
                (r[0, 1] + r[1, 0]) / s,
                0.25 * s,
                (r[1, 2] + r[2, 1]) / s,
            ]
        else:
            s = math.sqrt(max(1.0 + r[2, 2] - r[0, 0] - r[1, 1], 1e-12)) * 2
            q[i] = [
                (r[1, 0] - r[0, 1]) / s,
                (r[0, 2] + r[2, 0]) / s,
                (r[1, 2] + r[2, 1]) / s,
                0.25 * s,
            ]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q


def tube_mesh(
    points: np.ndarray, radius: float, *, sides: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) m centreline -> (N * sides, 3) vertices, (F, 3) faces of a tube of `radius`."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(p) < 2:
        raise ValueError(f"a tube needs at least 2 points, got shape {p.shape}")
    t = np.gradient(p, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    ref = np.where(np.abs(t[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    u = np.cross(t, ref)
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    v = np.cross(t, u)
    ang = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = np.cos(ang)[None, :, None] * u[:, None, :] + np.sin(ang)[None, :, None] * v[:, None, :]
    verts = (p[:, None, :] + radius * ring).reshape(-1, 3)
    faces = []
    for i in range(len(p) - 1):
        for k in range(sides):
            a, b = i * sides + k, i * sides + (k + 1) % sides
            c, d = a + sides, b + sides
            faces += [(a, c, b), (b, c, d)]
    return verts.astype(np.float32), np.asarray(faces, dtype=np.uint32)


# a unit pyramid: apex at the camera centre, base at z = 1 spanning x, y in [-1, 1]
PYRAMID_VERTS = np.array(
    [[0, 0, 0], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], dtype=np.float32
)
PYRAMID_FACES = np.array([[0, 2, 1], [0, 3, 2], [0, 4, 3], [0, 1, 4]], dtype=np.uint32)
_PYRAMID_EDGES = ((0, 1), (0, 2), (0, 3), (0, 4), (1, 2), (2, 3), (3, 4), (4, 1))


def frustum_scales(fov_y: np.ndarray, aspect: np.ndarray, scale: float) -> np.ndarray:
    """Per-axis scales of the unit pyramid for a vertical fov (rad) and aspect (w / h)."""
    half_h = np.tan(np.asarray(fov_y, dtype=float) / 2) * scale
    return np.stack(
        [half_h * np.asarray(aspect, dtype=float), half_h, np.full_like(half_h, scale)], 1
    )


def frustum_edges(T: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses and (N, 3) scales -> (N * 8, 2, 3) wireframe segments in the robot frame."""
    local = PYRAMID_VERTS[None, :, :] * scales[:, None, :]  # (N, 5, 3)
    world = np.einsum("nij,nkj->nki", T[:, :3, :3], local) + T[:, None, :3, 3]
    idx = np.array(_PYRAMID_EDGES)
    return world[:, idx, :].reshape(-1, 2, 3).astype(np.float32)


def arc_points(
    center: Any, radius: float, start: float, dtheta: float, *, n: int = 24
) -> np.ndarray:
    """An arc on the plane z = center[2] from angle `start` through `dtheta` (rad), (n, 3)."""
    c = np.asarray(center, dtype=float)
    a = start + np.linspace(0.0, dtheta, n)
    return np.stack([c[0] + radius * np.cos(a), c[1] + radius * np.sin(a), np.full(n, c[2])], 1)


def _spread(n: int, k: int) -> list[int]:
    """At most k indices of range(n), evenly spread."""
    if n <= k:
        return list(range(n))
    return sorted({int(round(i * (n - 1) / (k - 1))) for i in range(k)})


def _pts(value: Any) -> np.ndarray:
    return np.asarray(value, dtype=np.float32).reshape(-1, 3)


def _rgb(value: Any) -> tuple[int, int, int]:
    r, g, b = (int(c) for c in value)
    return (r, g, b)


# --- the scenes -------------------------------------------------------------------------------


def build_elements(
    scene: Mapping[str, Any] | None,
    layers: Iterable[str] = DEFAULT_LAYERS,
    *,
    step: int | None = None,
) -> dict[str, Element]:
    """The elements of a project or session scene (docs/SCENE.md) with these layers on; for a
    session, `step` picks the step by index (None: the last)."""
    if not scene:
        return {}
    on = frozenset(layers)
    if scene.get("kind") == "session":
        return _session_elements(scene, on, step)
    return _project_elements(scene, on)


def _table_elements(scene: Mapping[str, Any], out: dict[str, Element]) -> None:
    table = scene.get("table") or {}
    z = float(table.get("z", 0.0))
    cx, cy, _ = (list(table.get("center") or [0.0, 0.0, z]) + [0.0, 0.0, 0.0])[:3]
    sx, sy = (list(table.get("size") or [1.0, 1.0]) + [1.0, 1.0])[:2]
    out["/table/plane"] = Element(
        "box",
        {
            "dimensions": (float(sx), float(sy), 0.002),
            "position": (float(cx), float(cy), z - 0.001),
            "color": COLORS["table"],
            "opacity": 0.55,
        },
    )
    out["/table/grid"] = Element(
        "grid",
        {
            "width": float(sx),
            "height": float(sy),
            "cell_size": 0.05,
            "position": (float(cx), float(cy), z + 0.0005),
        },
    )


def _frame_element(T: Any, *, length: float, label: str | None = None) -> Element:
    M = np.asarray(T, dtype=float).reshape(4, 4)
    return Element(
        "frame",
        {
            "wxyz": tuple(float(x) for x in matrices_to_wxyz(M[None])[0]),
            "position": tuple(float(x) for x in M[:3, 3]),
            "axes_length": length,
            "axes_radius": length / 30,
        },
        {"label": label} if label else {},
    )


def _frustum_batches(
    prefix: str,
    rows: list[Mapping[str, Any]],
    color: tuple[int, int, int],
    *,
    ids: list[Any],
    opacity: float,
    out: dict[str, Element],
) -> None:
    """Chunked frustums: a batched pyramid mesh (clickable) plus its wireframe edges."""
    for c0 in range(0, len(rows), FRUSTUM_CHUNK):
        chunk = rows[c0 : c0 + FRUSTUM_CHUNK]
        T = np.asarray([r["T_robot_camera"] for r in chunk], dtype=float).reshape(-1, 4, 4)
        fov = np.asarray([float(r.get("fov_y") or 0.8) for r in chunk])
        aspect = np.asarray([float(r.get("aspect") or 4 / 3) for r in chunk])
        scales = frustum_scales(fov, aspect, FRUSTUM_SCALE_M)
        name = f"{prefix}/c{c0 // FRUSTUM_CHUNK}"
        chunk_ids = ids[c0 : c0 + FRUSTUM_CHUNK]
        out[name + "/mesh"] = Element(
            "batched_mesh",
            {
                "vertices": PYRAMID_VERTS,
                "faces": PYRAMID_FACES,
                "batched_wxyzs": matrices_to_wxyz(T).astype(np.float32),
                "batched_positions": T[:, :3, 3].astype(np.float32),
                "batched_scales": scales.astype(np.float32),
                "color": color,
                "opacity": opacity,
            },
            {"click_ids": chunk_ids},
        )
        out[name + "/edges"] = Element(
            "segments", {"points": frustum_edges(T, scales), "color": color, "thickness": 1.5}
        )


def _project_elements(scene: Mapping[str, Any], on: frozenset[str]) -> dict[str, Element]:
    out: dict[str, Element] = {}
    if "table" in on:
        _table_elements(scene, out)
        robot = scene.get("robot") or {}
        out["/frames/robot"] = _frame_element(
            robot.get("T_robot_base", np.eye(4)), length=0.12, label="robot base"
        )
        tracker = scene.get("tracker")
        if tracker and tracker.get("T_robot_tracker") is not None:
            out["/frames/tracker"] = _frame_element(
                tracker["T_robot_tracker"], length=0.08, label="tracker"
            )
    frustums = sorted(scene.get("frustums") or [], key=lambda f: int(f["image_id"]))
    if "frustums" in on and frustums:
        _frustum_batches(
            "/frustums",
            frustums,
            COLORS["frustum"],
            ids=[int(f["image_id"]) for f in frustums],
            opacity=0.25,
            out=out,
        )
    if "thumbnails" in on and frustums:
        for i in _spread(len(frustums), MAX_THUMBNAILS):
            f = frustums[i]
            T = np.asarray(f["T_robot_camera"], dtype=float).reshape(4, 4)
            out[f"/thumbnails/img{int(f['image_id'])}"] = Element(
                "frustum",
                {
                    "fov": float(f.get("fov_y") or 0.8),
                    "aspect": float(f.get("aspect") or 4 / 3),
                    "scale": FRUSTUM_SCALE_M,
                    "color": COLORS["frustum"],
                    "wxyz": tuple(float(x) for x in matrices_to_wxyz(T[None])[0]),
                    "position": tuple(float(x) for x in T[:3, 3]),
                },
                {"thumbnail": int(f["image_id"]), "click_ids": [int(f["image_id"])]},
            )
    refined = [f for f in frustums if f.get("refined")]
    if "refined" in on and refined:
        _frustum_batches(
            "/refined_frustums",
            [f["refined"] for f in refined],
            COLORS["refined_frustum"],
            ids=[int(f["image_id"]) for f in refined],
            opacity=0.15,
            out=out,
        )
        for i in _spread(len(refined), MAX_FRUSTUM_LABELS):
            f = refined[i]
            r = f["refined"]
            T = np.asarray(r["T_robot_camera"], dtype=float).reshape(4, 4)
            out[f"/refined_frustums/labels/img{int(f['image_id'])}"] = Element(
                "label",
                {
                    "text": f"{float(r.get('correction_mm', 0)):.1f} mm "
                    f"{float(r.get('correction_deg', 0)):.2f} deg",
                    "position": tuple(float(x) for x in T[:3, 3]),
                },
            )
    planned = scene.get("planned") or []
    if "planned" in on and planned:
        _frustum_batches(
            "/planned",
            list(planned),
            COLORS["planned"],
            ids=[f"planned {int(p.get('index', k))}" for k, p in enumerate(planned)],
            opacity=0.2,
            out=out,
        )
    for inst in scene.get("instances") or []:
        _instance_elements(inst, on, out)
    return out


def _instance_elements(
    inst: Mapping[str, Any], on: frozenset[str], out: dict[str, Element]
) -> None:
    iid = int(inst["id"])
    color = _rgb(inst.get("color") or (200, 60, 60))
    root = f"/instances/i{iid}"
    points = _pts(inst.get("points_robot") or [])
    if "pen" in on and len(points):
        out[root + "/pen"] = Element(
            "points", {"points": points, "color": color, "point_size": 0.006}
        )
    centre = _pts(inst.get("centreline_robot") or [])
    diameter = float(inst.get("diameter") or 0.005)
    if "centrelines" in on and len(centre) >= 2:
        verts, faces = tube_mesh(centre, diameter / 2)
        out[root + "/tube"] = Element(
            "mesh", {"vertices": verts, "faces": faces, "color": color, "opacity": 1.0}
        )
        out[root + "/label"] = Element(
            "label",
            {
                "text": f"{inst.get('category', '')} #{iid} ({diameter * 1000:.1f} mm)",
                # at node 0's end: instances often cross near their middles
                "position": tuple(float(x) for x in centre[0] + [0, 0, 0.015]),
            },
        )
    refined = inst.get("refined") or None
    if "refined" in on and refined and len(refined.get("centreline_robot") or []) >= 2:
        rc = _pts(refined["centreline_robot"])
        pale = tuple(int(c + (255 - c) * 0.5) for c in color)
        out[root + "/refined"] = Element("line", {"points": rc, "color": pale, "thickness": 3.0})
        dist = refined.get("distance_mm") or {}
        out[root + "/refined_label"] = Element(
            "label",
            {
                "text": f"refined #{iid}: {float(dist.get('mean', 0)):.1f} mm mean, "
                f"{float(dist.get('max', 0)):.1f} mm max",
                "position": tuple(float(x) for x in rc[-1] + [0, 0, 0.015]),
            },
        )


def pick_step(scene: Mapping[str, Any], step: int | None) -> Mapping[str, Any] | None:
    """The step of that index (None, or one not there: the last), or None without steps."""
    steps = list(scene.get("steps") or [])
    if not steps:
        return None
    if step is not None:
        for s in steps:
            if int(s["index"]) == step:
                return s
    return steps[-1]


def shape_elements(
    prefix: str, shape: Any, color: tuple[int, int, int], *, size: float
) -> dict[str, Element]:
    """A line graph: its nodes (spheres as points) and its links (segments)."""
    p = _pts(shape)
    if len(p) == 0:
        return {}
    out = {prefix + "/nodes": Element("points", {"points": p, "color": color, "point_size": size})}
    if len(p) >= 2:
        out[prefix + "/links"] = Element(
            "segments",
            {"points": np.stack([p[:-1], p[1:]], 1), "color": color, "thickness": 3.0},
        )
    return out


def _session_elements(
    scene: Mapping[str, Any], on: frozenset[str], step: int | None
) -> dict[str, Element]:
    out: dict[str, Element] = {}
    if "table" in on:
        _table_elements(scene, out)
        out["/frames/robot"] = _frame_element(np.eye(4), length=0.12, label="robot base")
    if "planning" not in on:
        return out
    out.update(
        shape_elements("/planning/target", scene.get("target") or [], COLORS["target"], size=0.006)
    )
    st = pick_step(scene, step)
    if st is None:
        return out
    out.update(
        shape_elements(
            "/planning/observed", st.get("observed") or [], COLORS["observed"], size=0.007
        )
    )
    if st.get("predicted"):
        out.update(
            shape_elements("/planning/predicted", st["predicted"], COLORS["predicted"], size=0.005)
        )
    observed = _pts(st.get("observed") or [])
    edge = st.get("grasped_edge")
    if edge and len(observed) > max(edge):
        seg = observed[[int(edge[0]), int(edge[1])]]
        out["/planning/grasped_edge"] = Element(
            "segments",
            {"points": seg[None] + [0, 0, 0.002], "color": COLORS["grasp"], "thickness": 9.0},
        )
    arrow = st.get("arrow")
    if arrow:
        a, b = _pts([arrow["from"]])[0], _pts([arrow["to"]])[0]
        out["/planning/arrow"] = Element(
            "arrow", {"points": np.stack([a, b])[None] + [0, 0, 0.004], "color": COLORS["arrow"]}
        )
    arc = st.get("arc")
    if arc and abs(float(arc.get("dtheta", 0))) > 1e-6:
        pts = arc_points(
            arc["center"], float(arc["radius"]), float(arc["start"]), float(arc["dtheta"])
        )
        out["/planning/arc"] = Element(
            "line",
            {
                "points": (pts + [0, 0, 0.004]).astype(np.float32),
                "color": COLORS["arrow"],
                "thickness": 4.0,
            },
        )
    plan = st.get("plan")
    if plan:
        for key in ("pre_grasp", "grasp", "place", "retreat"):
            if plan.get(key) is not None:
                out[f"/planning/gripper/{key}"] = _frame_element(plan[key], length=0.05, label=key)
    label = f"step {int(st['index'])}: error {float(st.get('error') or 0) * 1000:.1f} mm"
    if st.get("hold_reason"):
        label += f" (hold: {st['hold_reason']})"
    if len(observed):
        out["/planning/label"] = Element(
            "label",
            {"text": label, "position": tuple(float(x) for x in observed[0] + [0, 0, 0.03])},
        )
    return out


def motion_elements(frame: Any) -> dict[str, Element]:
    """One frame of a step's motion ("play"): the DLO as it moves, drawn over the observed."""
    return shape_elements("/planning/motion", frame, (120, 60, 200), size=0.006)


def view_pose(scene: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Where a visitor's camera starts for a scene: (position, look_at) in the robot frame,
    above and in front of the table, far enough to see the table and the cameras."""
    table = scene.get("table") or {}
    centre = np.asarray((list(table.get("center") or [0.4, 0.0, 0.0]) + [0.0] * 3)[:3], float)
    extent = float(max(list(table.get("size") or [0.6, 0.6])[:2] + [0.3]))
    if scene.get("kind") == "session":
        shapes = [scene.get("target") or []] + [
            st.get("observed") or [] for st in scene.get("steps") or []
        ]
        pts = np.asarray([p for shape in shapes for p in shape], dtype=float).reshape(-1, 3)
        if len(pts):
            centre = (pts.min(0) + pts.max(0)) / 2
            extent = max(0.25, 1.3 * float(np.ptp(pts[:, :2], axis=0).max()))
    cams = [f["T_robot_camera"] for f in scene.get("frustums") or []]
    if cams:
        pos = np.asarray(cams, dtype=float).reshape(-1, 4, 4)[:, :3, 3]
        extent = max(extent, float(np.percentile(np.linalg.norm(pos - centre, axis=1), 90)) * 1.6)
    return centre + np.array([-0.55, -1.0, 0.8]) * extent, centre


def legend_markdown(kind: str | None) -> str:
    """The legend's text for a scene kind ('project' or 'session')."""

    def swatch(name: str, text: str) -> str:
        r, g, b = COLORS[name]
        return f"<span style='color:rgb({r},{g},{b})'>&#9632;</span> {text}"

    if kind == "session":
        rows = [
            swatch("observed", "observed shape"),
            swatch("target", "target"),
            swatch("predicted", "predicted shape"),
            swatch("grasp", "grasped edge, dx dy arrow, dtheta arc"),
            "gripper frames: pre-grasp, grasp, place, retreat (x red, y green, z blue)",
        ]
    else:
        rows = [
            swatch("frustum", "camera frustum (click: the image)"),
            swatch("refined_frustum", "refined frustum (label: correction)"),
            swatch("planned", "planned trajectory"),
            "tube: centreline at its diameter, colour per instance; dots: pen points; "
            "pale line: refined centreline (label: distance)",
            "frames: robot base, tracker (x red, y green, z blue)",
        ]
    return "  \n".join(rows)
