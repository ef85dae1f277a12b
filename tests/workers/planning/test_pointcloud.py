"""Point cloud -> plane removal -> mask -> perception, on a synthetic cloud."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from models.polylines import resample_by_count
from workers.planning.pointcloud import RANSAC_SAMPLE, perceive_cloud, ransac_plane, read_points

_spec = importlib.util.spec_from_file_location(
    "_perc_helpers", Path(__file__).with_name("test_perception.py")
)
_h = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_h)


def synthetic_cloud(curve: np.ndarray, *, table_z: float, radius: float, rng) -> np.ndarray:
    """Table grid (noisy) plus the upper half of a tube of `radius` m along curve (M, 2)."""
    g = np.arange(0.15, 0.75, 0.004)
    X, Y = np.meshgrid(g, np.arange(-0.3, 0.3, 0.004))
    table = np.stack([X.ravel(), Y.ravel(), table_z + rng.normal(0, 0.0005, X.size)], axis=1)
    d = np.gradient(curve, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    nrm = np.stack([-d[:, 1], d[:, 0]], axis=1)
    pts = []
    for a in np.linspace(0, math.pi, 9):
        xy = curve + nrm * radius * math.cos(a)
        z = table_z + radius + radius * math.sin(a)
        pts.append(np.hstack([xy, np.full((len(curve), 1), z)]))
    below = np.hstack([curve[::10], np.full((len(curve[::10]), 1), table_z - 0.05)])  # outliers
    return np.concatenate([table, *pts, below])


def test_ply_and_json_readers_roundtrip():
    P = np.random.default_rng(0).normal(size=(20, 3))
    txt = (
        "ply\nformat ascii 1.0\nelement vertex 20\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n" + "\n".join(" ".join(f"{v:.6f}" for v in p) for p in P)
    )
    assert np.allclose(read_points(txt), P, atol=1e-5)
    hdr = (
        b"ply\nformat binary_little_endian 1.0\nelement vertex 20\nproperty double x\n"
        b"property double y\nproperty double z\nproperty uchar red\nend_header\n"
    )
    rec = np.zeros(20, dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("r", "u1")])
    rec["x"], rec["y"], rec["z"] = P.T
    assert np.allclose(read_points(hdr + rec.tobytes()), P)
    assert np.allclose(read_points(P.tolist()), P)
    xyz = "# x y z\n" + "\n".join(",".join(f"{v:.6f}" for v in p) + " 255" for p in P) + "\n\n"
    assert np.allclose(read_points(xyz), P, atol=1e-5)  # XYZ text, extra columns dropped
    bom = b"\xef\xbb\xbf"  # a UTF-8 byte order mark, CRLF lines: a Windows editor's
    assert np.allclose(read_points(bom + xyz.replace("\n", "\r\n").encode()), P, atol=1e-5)
    assert np.allclose(read_points(bom + json.dumps(P.tolist()).encode()), P)
    bad_files = (
        b"",
        b"\x93NUMPY\x01\x00",
        b"1 2 3\n4 5\n",
        b"[[1, 2, 3], [4, 5]]",
        b"[[1, 2, 3, 4], [5, 6]]",  # as many numbers as two points of 3, in other lists
        b"[[1.2.3, 2, 3]]",
        b"[[1 2, 3, 4]]",
        b"[[1, 2, 3],]",
        b"[[[1, 2, 3]]]",
    )
    for bad in bad_files:
        with pytest.raises(ValueError, match="points: "):
            read_points(bad)


def test_json_points_read_as_json_loads_reads_them():
    """The JSON list of points is read without json.loads where its brackets and commas
    allow; the values are what json.loads gives, whatever the spacing and number forms."""
    P = np.random.default_rng(5).normal(scale=[1.0, 1e-4, 1e4], size=(50, 3))
    for text in (
        json.dumps(P.tolist()),
        json.dumps(P.tolist(), indent=2),
        json.dumps(np.column_stack([P, np.ones(50)]).tolist()),  # a fourth value: dropped
        "[" + ",".join(f"[{x:.6e}, {y:.3E}, {z:.1f}]" for x, y, z in P) + "]",
    ):
        want = np.asarray(json.loads(text), dtype=np.float64)[:, :3]
        assert np.array_equal(read_points(text.encode()), want)
    assert read_points(b"[[1, 2, 3], [NaN, 2, 3]]").tolist() == [[1.0, 2.0, 3.0]]


def test_ransac_finds_table():
    rng = np.random.default_rng(1)
    curve = _h.rope_curve("arc")
    cloud = synthetic_cloud(curve, table_z=0.02, radius=0.004, rng=rng)
    n, d = ransac_plane(cloud)
    assert n[2] > 0.999 and abs(-d - 0.02) < 0.001


def test_ransac_scores_a_large_cloud_on_a_subset():
    """A cloud over RANSAC_SAMPLE points: the hypotheses are scored on a subset, the refit on
    all inliers finds the tilted table as well as on a small cloud."""
    rng = np.random.default_rng(4)
    xy = rng.uniform(-0.5, 0.5, (RANSAC_SAMPLE * 5, 2))
    z = 0.01 + 0.05 * xy[:, 0] + rng.normal(0, 0.0005, len(xy))  # ~3 degrees about y
    clutter = rng.uniform(-0.5, 0.5, (len(xy) // 3, 3))  # a third as many points off it
    n, d = ransac_plane(np.concatenate([np.column_stack([xy, z]), clutter]))
    truth = np.array([-0.05, 0.0, 1.0]) / np.linalg.norm([-0.05, 0.0, 1.0])
    assert np.degrees(np.arccos(min(n @ truth, 1.0))) < 0.1
    assert abs(-d / n[2] - 0.01) < 0.0005


def test_cloud_perception_matches_rope():
    rng = np.random.default_rng(2)
    T = _h.camera_pose()
    curve = _h.rope_curve("s")
    cloud = synthetic_cloud(curve, table_z=0.0, radius=0.004, rng=rng)
    p = perceive_cloud(cloud, intrinsics=_h.INTR, T_robot_camera=T)
    truth = resample_by_count(curve, 16)
    truth = truth if truth[0, 0] <= truth[-1, 0] else truth[::-1]
    err = np.linalg.norm(p.shape - truth, axis=1).mean()
    assert err < 0.004, err
    assert abs(p.length - 0.40) < 0.02
