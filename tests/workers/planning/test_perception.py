"""Perception: mask -> line graph -> 16 nodes on the table (mBEST real masks, rendered ropes)."""

from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from models.polylines import resample_by_count
from workers.labeling.geometry import Intrinsics
from workers.labeling.projection import project_points
from workers.planning import perception
from workers.planning.perception import (
    extract_line_graphs,
    perceive_all,
    perceive_mask,
    zhang_suen_thinning,
)

REPO = Path(__file__).resolve().parents[3]
PEER = Path(os.environ.get("DLOLAB_PEERDATA", REPO / ".." / "shared" / "peerdata"))
MBEST = PEER / "mBEST"

INTR = {
    "width": 640,
    "height": 480,
    "fx": 600.0,
    "fy": 600.0,
    "cx": 319.5,
    "cy": 239.5,
    "dist": [-0.08, 0.02, 0.0005, -0.0003, 0.0],
}


def camera_pose(height: float = 0.7, tilt_deg: float = 8.0) -> np.ndarray:
    """Camera above (0.45, 0) looking down, slightly tilted about its x axis."""
    t = math.radians(tilt_deg)
    R_down = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # x_c=-y, z_c=-z
    Rx = np.array([[1, 0, 0], [0, math.cos(t), -math.sin(t)], [0, math.sin(t), math.cos(t)]])
    T = np.eye(4)
    T[:3, :3] = R_down @ Rx
    T[:3, 3] = [0.45, 0.0, height]
    return T


def rope_curve(kind: str, length: float = 0.40, centre=(0.45, 0.0)) -> np.ndarray:
    """A dense (M, 2) m rope centreline of the given arc length."""
    s = np.linspace(0, 1, 800)
    if kind == "arc":
        pts = np.stack([s, 0.25 * np.sin(math.pi * s)], axis=1)
    elif kind == "s":
        pts = np.stack([s, 0.15 * np.sin(2 * math.pi * s)], axis=1)
    else:
        pts = np.stack([0.1 * s, s], axis=1)  # along y: the long image axis
    L = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
    pts = pts * (length / L)
    return pts - pts.mean(axis=0) + np.asarray(centre)


def render_rope(curve: np.ndarray, *, diameter: float, T: np.ndarray, table_z: float = 0.0):
    """Binary mask of the rope's footprint (flat-cut ends) on the table seen by the camera."""
    d = np.gradient(curve, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    nrm = np.stack([-d[:, 1], d[:, 0]], axis=1)
    left, right = curve + nrm * diameter / 2, curve - nrm * diameter / 2
    z = np.full((len(curve), 1), table_z)
    uvl, _ = project_points(np.hstack([left, z]), T, Intrinsics.from_dict(INTR))
    uvr, _ = project_points(np.hstack([right, z]), T, Intrinsics.from_dict(INTR))
    mask = np.zeros((INTR["height"], INTR["width"]), np.uint8)
    sh = 4  # sub-pixel drawing
    for i in range(len(curve) - 1):
        quad = np.array([uvl[i], uvl[i + 1], uvr[i + 1], uvr[i]])
        cv2.fillConvexPoly(
            mask,
            np.round((quad + 0.0) * (1 << sh)).astype(np.int32),
            1,
            lineType=cv2.LINE_8,
            shift=sh,
        )
    return mask.astype(bool)


def test_thinning_is_one_pixel_wide():
    m = np.zeros((60, 80), bool)
    cv2.line(m.view(np.uint8), (5, 10), (70, 50), 1, 9)
    sk = zhang_suen_thinning(m)
    assert sk.sum() > 50 and sk.sum() < 120
    assert (sk & ~m).sum() == 0


@pytest.mark.parametrize("kind", ["arc", "s", "line"])
def test_rendered_rope_nodes_within_2mm(kind):
    T = camera_pose()
    curve = rope_curve(kind)
    mask = render_rope(curve, diameter=0.008, T=T)
    p = perceive_mask(mask, intrinsics=INTR, T_robot_camera=T, table_z=0.0)
    truth = resample_by_count(curve, 16)
    truth = truth if truth[0, 0] <= truth[-1, 0] else truth[::-1]
    err = np.linalg.norm(p.shape - truth, axis=1)
    assert p.shape.shape == (16, 2)
    assert err.mean() <= 0.002, err
    assert abs(p.length - 0.40) < 0.012
    assert 4.0 < p.width_px < 9.0


def test_ordering_follows_previous():
    T = camera_pose()
    curve = rope_curve("arc")
    mask = render_rope(curve, diameter=0.008, T=T)
    truth = resample_by_count(curve, 16)
    prev = truth[::-1] if truth[0, 0] <= truth[-1, 0] else truth  # node 0 at the larger-x end
    p = perceive_mask(mask, intrinsics=INTR, T_robot_camera=T, previous=prev + 0.01)
    assert np.linalg.norm(p.shape[0] - prev[0]) < 0.01
    q = perceive_mask(mask, intrinsics=INTR, T_robot_camera=T)
    assert q.shape[0, 0] <= q.shape[-1, 0]
    assert np.allclose(p.shape[::-1], q.shape)


@pytest.mark.parametrize("kind", ["arc", "s"])
def test_a_mask_of_many_pixels_is_read_coarser_and_nearly_the_same(kind, monkeypatch):
    """A mask of more foreground pixels than MAX_THINNED_PX is read at half resolution (or
    coarser): the rope's nodes within 2 mm of those read at full resolution, the same
    length to 1 %. (A limit of a few thousand pixels stands in for the 4 M of a real one.)"""
    T = camera_pose()
    mask = render_rope(rope_curve(kind), diameter=0.016, T=T)
    full = perceive_mask(mask, intrinsics=INTR, T_robot_camera=T, table_z=0.0)
    area = int(mask.sum())
    for limit, scale in ((area // 3, 2), (area // 10, 4)):
        monkeypatch.setattr(perception, "MAX_THINNED_PX", limit)
        coarse = perceive_mask(mask, intrinsics=INTR, T_robot_camera=T, table_z=0.0)
        assert np.linalg.norm(coarse.shape - full.shape, axis=1).mean() < 0.002, scale
        assert coarse.length == pytest.approx(full.length, rel=0.01), scale
        assert coarse.width_px == pytest.approx(full.width_px, abs=scale), scale


def test_perceive_all_two_ropes_crossing():
    T = camera_pose()
    a = rope_curve("line", 0.30, centre=(0.45, 0.0))
    b = rope_curve("line", 0.30, centre=(0.45, 0.0)) - (0.45, 0.0)
    b = b @ np.array([[0.0, 1.0], [-1.0, 0.0]]) + (0.45, 0.0)  # rotated 90 degrees
    mask = render_rope(a, diameter=0.008, T=T) | render_rope(b, diameter=0.008, T=T)
    ps = perceive_all(mask, intrinsics=INTR, T_robot_camera=T)
    assert len(ps) == 2
    for p in ps:
        assert abs(p.length - 0.30) < 0.015
    with pytest.raises(ValueError):
        perceive_mask(np.zeros((10, 10), bool), intrinsics=INTR, T_robot_camera=T)


def _band(shape: tuple[int, int], dense_uv: np.ndarray, width: float) -> np.ndarray:
    """Pixels whose centre lies within width/2 of the (u, v) polyline: the line drawn at the
    DLO width (cv2.polylines' thickness t paints t+1..t+2 px, so it is not used here)."""
    d = np.ones(shape, np.uint8)
    cv2.polylines(d, [np.round(dense_uv).astype(np.int32).reshape(-1, 1, 2)], False, 0, 1)
    near = cv2.distanceTransform(d, cv2.DIST_L2, 5) <= width / 2 + 1.5
    length = np.linalg.norm(np.diff(dense_uv, axis=0), axis=1).sum()
    P = resample_by_count(dense_uv, max(2, int(length / 0.2)))
    vv, uu = np.nonzero(near)
    dist, _ = cKDTree(P).query(np.stack([uu, vv], 1).astype(np.float64))
    out = np.zeros(shape, bool)
    ok = dist <= width / 2
    out[vv[ok], uu[ok]] = True
    return out


def test_band_has_the_asked_width():
    t = np.linspace(0, 1, 500)
    pts = np.stack([20 + 300 * t, 100 + 40 * np.sin(5 * t)], 1)
    length = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
    for w in (5.0, 8.0, 9.0):
        assert abs(_band((200, 340), pts, w).sum() / length - w) < 0.3


def _instance_ious(label: np.ndarray) -> np.ndarray:
    k = int(label.max())
    lgs = extract_line_graphs(label > 0)
    iou = np.zeros((k, max(1, len(lgs))))
    for j, lg in enumerate(lgs):
        d = _band(label.shape, lg.dense_px, lg.width_px)
        for a in range(k):
            g = label == a + 1
            iou[a, j] = (g & d).sum() / (g | d).sum()
    r, c = linear_sum_assignment(-iou)
    out = np.zeros(k)
    out[r] = iou[r, c]
    return out


@pytest.mark.parametrize("width", [5.0, 8.0, 11.0])
def test_rendered_band_width_and_cover(width):
    t = np.linspace(0, 1, 2000)
    pts = np.stack([60 + 500 * t, 300 + 120 * np.sin(2 * np.pi * 1.3 * t)], 1)
    mask = _band((600, 640), pts, width)
    (lg,) = extract_line_graphs(mask)
    assert abs(lg.width_px - width) < 0.8
    d = _band(mask.shape, lg.dense_px, lg.width_px)
    assert (mask & d).sum() / (mask | d).sum() > 0.85


@pytest.mark.skipif(not MBEST.exists(), reason="peerdata/mBEST absent")
def test_mbest_instances_covered():
    ious = []
    for s in ("S1", "S2", "S3"):
        for i in range(20):
            label = cv2.imread(str(MBEST / s / "labels_png" / f"img{i}.png"), cv2.IMREAD_GRAYSCALE)
            ious.extend(_instance_ious(label))
    ious = np.array(ious)
    print(f"mBEST IoU mean {ious.mean():.3f} min {ious.min():.3f} n {len(ious)}")
    assert len(ious) == 120
    assert ious.mean() >= 0.88
    assert ious.min() >= 0.8  # shallow crossings (S2 7, 8, 12, S3 9, 10, 18) included
