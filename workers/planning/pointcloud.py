"""Point cloud (robot frame) -> table plane removed -> DLO binary mask in the camera
-> perception.
"""

from __future__ import annotations

import io
import json
import re
import struct
import warnings
from typing import Any, cast

import cv2
import numpy as np

from workers.labeling.geometry import Intrinsics, as_intrinsics, as_transform
from workers.labeling.projection import project_points
from workers.planning.perception import Perceived, perceive_all, perceive_mask


def read_points(data: bytes | str | list) -> np.ndarray:
    """PLY (ascii or binary little/big endian, float/double x y z first), JSON [[x,y,z],...]
    or XYZ text (a line of x y z numbers per point, blank and # lines skipped) -> (N, 3) m."""
    if isinstance(data, list):
        P = np.asarray(data, dtype=np.float64)
    else:
        raw = data.encode() if isinstance(data, str) else bytes(data)
        raw = raw.removeprefix(b"\xef\xbb\xbf")  # a UTF-8 byte order mark (Notepad's)
        if raw[:3] == b"ply":
            P = _read_ply(raw)
        elif _first_byte(raw) in (b"[", b"{"):
            P = _read_json(raw)
        else:
            P = _read_xyz(raw)
    if P.ndim != 2 or P.shape[1] < 3:
        raise ValueError(f"points: expected (N, 3), got {P.shape}")
    P = P[:, :3]
    return P[np.all(np.isfinite(P), axis=1)]


_NUMBER_BYTES = b"0123456789.eE+- \t\r\n"
_SPACE = re.compile(rb"\s*")


def _first_byte(raw: bytes) -> bytes:
    """The first byte that is not white space (b"" for none), without copying `raw`."""
    k = cast(re.Match[bytes], _SPACE.match(raw)).end()
    return raw[k : k + 1]


def _read_json(raw: bytes) -> np.ndarray:
    """Points of a JSON list [[x, y, z, ...], ...] (every point as long as the first).
    Once its brackets and commas are those of such a list, numpy reads the numbers between
    them (no Python object a value: a 50 MB upload stays a few times its size in memory);
    any other JSON goes to json.loads, which names what is wrong with it."""
    skeleton = raw.translate(None, _NUMBER_BYTES)  # only the brackets and commas are left
    k = skeleton.find(b"]") - 1  # "[[" + (k - 1) commas + "]": the first point's length
    if k >= 1 and skeleton[:2] == b"[[":
        point = b"[" + b"," * (k - 1) + b"]"
        n = (len(skeleton) - 1) // (len(point) + 1)
        if skeleton == b"[" + b",".join([point] * n) + b"]":
            text = raw.translate(bytes.maketrans(b"[],", b"   ")).decode("ascii")
            try:  # a token that is no number: json.loads below says where
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", DeprecationWarning)
                    values = np.fromstring(text, dtype=np.float64, sep=" ")
            except ValueError:
                values = np.empty(0)
            if values.size == n * k:
                return values.reshape(n, k)
    try:
        return np.asarray(json.loads(raw.decode()), dtype=np.float64)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"points: not a JSON list of [x, y, z] points ({exc})") from exc


def _read_xyz(raw: bytes) -> np.ndarray:
    """Points of an XYZ text file (x y z, optionally more columns, spaces or commas; # starts
    a comment), read by numpy's loadtxt (no Python object a value)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # an empty file: no data
            return np.loadtxt(
                io.BytesIO(raw.replace(b",", b" ")), dtype=np.float64, comments="#", ndmin=2
            )
    except (UnicodeDecodeError, ValueError) as exc:
        raise ValueError(
            "points: expected a PLY file, a JSON list [[x, y, z], ...] or XYZ text (x y z a line)"
        ) from exc


_PLY_TYPES = {
    "float": "f",
    "float32": "f",
    "double": "d",
    "float64": "d",
    "uchar": "B",
    "uint8": "B",
    "char": "b",
    "int8": "b",
    "short": "h",
    "int16": "h",
    "ushort": "H",
    "uint16": "H",
    "int": "i",
    "int32": "i",
    "uint": "I",
    "uint32": "I",
}


_PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")


def _ply_header(lines: list[str]) -> tuple[str, int, list[tuple[str, str]]]:
    """A PLY header's lines -> (format, vertex count, vertex properties [(name, struct code)]).
    ValueError ("points: ...") naming the line that is wrong: the vertices must be the first
    element (what comes before them in a binary body is not skipped), of scalar properties."""
    fmt, n, props, element = "", -1, [], ""
    for line in lines[1:]:
        t = line.split()
        if not t or t[0] in ("comment", "obj_info"):
            continue
        if t[0] == "format":
            if len(t) < 2 or t[1] not in _PLY_FORMATS:
                raise ValueError(f"points: PLY format {line!r}: expected one of {_PLY_FORMATS}")
            fmt = t[1]
        elif t[0] == "element":
            if len(t) != 3 or not t[2].isdigit():
                raise ValueError(f"points: PLY {line!r}: expected 'element <name> <count>'")
            if not element and t[1] != "vertex":
                raise ValueError(f"points: PLY element {t[1]!r} before the vertices")
            element = t[1]
            if element == "vertex":
                n = int(t[2])
        elif t[0] == "property" and element == "vertex":
            if len(t) >= 2 and t[1] == "list":
                raise ValueError("points: PLY list properties on vertices are not supported")
            if len(t) != 3 or t[1] not in _PLY_TYPES:
                raise ValueError(
                    f"points: PLY {line!r}: expected 'property <type> <name>' with a type of "
                    f"{sorted(_PLY_TYPES)}"
                )
            props.append((t[2], _PLY_TYPES[t[1]]))
    if not fmt:
        raise ValueError("points: PLY without a format line")
    if n < 0:
        raise ValueError("points: PLY without 'element vertex <count>'")
    return fmt, n, props


def _read_ply(raw: bytes) -> np.ndarray:
    """Vertices x, y, z of a PLY file; ValueError ("points: ...") where it is malformed or
    holds fewer vertices than its header says."""
    end = raw.find(b"end_header")
    nl = raw.find(b"\n", end)
    if end < 0 or nl < 0:
        raise ValueError("points: PLY without an 'end_header' line")
    fmt, n, props = _ply_header(raw[:end].decode("ascii", "replace").splitlines())
    names = [p[0] for p in props]
    if len(set(names)) < len(names):
        raise ValueError(f"points: PLY vertex properties named twice: {names}")
    if not all(k in names for k in ("x", "y", "z")):
        raise ValueError("points: PLY vertices need x, y, z")
    ix = [names.index(k) for k in ("x", "y", "z")]
    body = raw[nl + 1 :]
    if fmt == "ascii":  # the vertex lines first; faces or other elements may follow
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # no lines at all
                A = np.loadtxt(
                    io.BytesIO(body), dtype=np.float64, usecols=ix, max_rows=n, ndmin=2
                ).reshape(-1, 3)
        except ValueError as exc:
            raise ValueError(
                f"points: a PLY vertex line is not {len(props)} numbers ({exc})"
            ) from exc
        if len(A) < n:
            raise ValueError(f"points: the PLY header says {n} vertices; the body holds {len(A)}")
        return A
    endian = "<" if fmt == "binary_little_endian" else ">"
    size = struct.calcsize(endian + "".join(p[1] for p in props))
    if len(body) < n * size:
        raise ValueError(
            f"points: the PLY header says {n} vertices of {size} bytes; the body holds "
            f"{len(body) // max(size, 1)}"
        )
    dt = np.dtype([(nm, endian + tp) for nm, tp in props])
    A = np.frombuffer(body[: n * size], dtype=dt, count=n)
    return np.stack([A["x"], A["y"], A["z"]], axis=1).astype(np.float64)


RANSAC_SAMPLE = 20_000  # points a plane hypothesis is scored on (a large cloud's subset)


def ransac_plane(
    points: np.ndarray, *, threshold: float = 0.003, iterations: int = 200, seed: int = 0
) -> tuple[np.ndarray, float]:
    """(N, 3) m -> plane (unit normal n with n_z >= 0, d) with n.p + d = 0, most inliers.
    The hypotheses are drawn from and scored on at most RANSAC_SAMPLE of the points (a
    seeded random subset: a cloud of millions costs what 20 000 do), the least-squares refit
    uses every inlier."""
    P = np.asarray(points, dtype=np.float64)
    if P.shape[0] < 3:
        raise ValueError("points: need at least 3 points")
    rng = np.random.default_rng(seed)
    S = P if len(P) <= RANSAC_SAMPLE else P[rng.choice(len(P), RANSAC_SAMPLE, replace=False)]
    best, best_in = (np.array([0.0, 0.0, 1.0]), 0.0), -1
    for _ in range(iterations):
        a, b, c = S[rng.choice(S.shape[0], 3, replace=False)]
        n = np.cross(b - a, c - a)
        nn = np.linalg.norm(n)
        if nn < 1e-12:
            continue
        n /= nn
        d = -n @ a
        k = int((np.abs(S @ n + d) < threshold).sum())
        if k > best_in:
            best, best_in = (n, d), k
    n, d = best
    inl = np.abs(P @ n + d) < threshold
    if inl.sum() >= 3:  # least-squares refit on the inliers
        Q = P[inl]
        c = Q.mean(axis=0)
        n = np.linalg.svd(Q - c, full_matrices=False)[2][-1]  # not the (N, N) U
        d = -n @ c
    if n[2] < 0:
        n, d = -n, -d
    return n, float(d)


def cloud_to_mask(
    points_robot: np.ndarray,
    *,
    intrinsics: Intrinsics | dict[str, Any],
    T_robot_camera: np.ndarray,
    threshold: float = 0.003,
    max_height: float = 0.05,
    close_px: int = 5,
    seed: int = 0,
) -> tuple[np.ndarray, float]:
    """(N, 3) m robot -> ((H, W) bool DLO mask, table_z m): the table plane and everything below
    it removed, the rest (up to max_height above it) projected into the camera, then closed."""
    P = read_points(points_robot) if not isinstance(points_robot, np.ndarray) else points_robot
    n, d = ransac_plane(P, threshold=threshold, seed=seed)
    h = P @ n + d  # signed height above the plane
    keep = (h > threshold) & (h < max_height)
    intr = as_intrinsics(intrinsics)
    W, H = intr.width, intr.height
    mask = np.zeros((H, W), np.uint8)
    uv, depth = project_points(P[keep], as_transform(T_robot_camera, name="T_robot_camera"), intr)
    uv = uv[depth > 1e-9]
    ij = np.round(uv).astype(int)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
    mask[ij[ok, 1], ij[ok, 0]] = 1
    if close_px > 1:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close_px, close_px))
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, k)
    # table height where the plane meets the camera's optical axis region: z of the plane at
    # the centroid of the kept points
    c = P[keep].mean(axis=0) if keep.any() else P.mean(axis=0)
    table_z = float(-(n[0] * c[0] + n[1] * c[1] + d) / n[2]) if abs(n[2]) > 1e-6 else float(c[2])
    return mask.astype(bool), table_z


def perceive_cloud(
    points_robot: np.ndarray,
    *,
    intrinsics: Intrinsics | dict[str, Any],
    T_robot_camera: np.ndarray,
    previous: np.ndarray | None = None,
    all_dlos: bool = False,
    **mask_kw: Any,
) -> Perceived | list[Perceived]:
    """(N, 3) m robot cloud -> the largest DLO (or all) as 16 nodes on the fitted table plane."""
    mask, table_z = cloud_to_mask(
        points_robot, intrinsics=intrinsics, T_robot_camera=T_robot_camera, **mask_kw
    )
    f = perceive_all if all_dlos else perceive_mask
    return f(
        mask,
        intrinsics=intrinsics,
        T_robot_camera=T_robot_camera,
        table_z=table_z,
        previous=previous,
    )
