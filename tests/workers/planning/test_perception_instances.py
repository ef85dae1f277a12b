"""Instances from a mask (+ photo): crossings with holes, the rod on top, mBEST regression."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from workers.planning.instances import render_band, segment_instances

REPO = Path(__file__).resolve().parents[3]
PEER = Path(os.environ.get("DLOLAB_PEERDATA", REPO / ".." / "shared" / "peerdata"))
MBEST = PEER / "mBEST"
H, W = 480, 640
PINK, GREEN = (230, 90, 150), (60, 200, 90)


def _curve(kind: str) -> np.ndarray:
    t = np.linspace(0, 1, 600)
    if kind == "a":  # a gentle arc across the image
        return np.stack([40 + 560 * t, 240 + 60 * np.sin(np.pi * t)], 1)
    return np.stack([150 + 340 * t, 30 + 420 * t + 25 * np.sin(3 * t)], 1)  # a diagonal


def _scene(
    top: str, hole_px: int, colours: tuple[tuple[int, int, int], ...] = (PINK, GREEN)
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two 11 px rods crossing once -> (mask with a hole_px gap where the lower rod meets the
    upper one, the true label map (1 = a, 2 = b; the crossing to the rod on top), RGB photo)."""
    a = render_band((H, W), _curve("a"), 11.0)
    b = render_band((H, W), _curve("b"), 11.0)
    upper, lower = (a, b) if top == "a" else (b, a)
    grown = cv2.dilate(upper.astype(np.uint8), np.ones((2 * hole_px + 1,) * 2, np.uint8)) > 0
    lower_seen = lower & ~grown if hole_px else lower & ~upper
    truth = np.zeros((H, W), np.int32)
    truth[a if top == "a" else lower_seen] = 1
    truth[b if top == "b" else lower_seen] = 2
    mask = truth > 0
    # the photo: dark table, each rod its colour, darker towards its edges (a round rod)
    rng = np.random.default_rng(0)
    img = np.full((H, W, 3), 25.0) + rng.normal(0, 3, (H, W, 3))
    for lab, col in ((1, colours[0]), (2, colours[1])):
        m = truth == lab
        dt = cv2.distanceTransform(m.astype(np.uint8), cv2.DIST_L2, 5)
        shade = 0.55 + 0.45 * np.clip(dt / 5.5, 0, 1)
        img[m] = np.asarray(col, float)[None, :] * shade[m][:, None]
    return mask, truth, np.clip(img, 0, 255).astype(np.uint8)


def _ious(truth: np.ndarray, labels: np.ndarray) -> np.ndarray:
    k, n = int(truth.max()), int(labels.max())
    iou = np.zeros((k, max(1, n)))
    for i in range(k):
        for j in range(n):
            g, p = truth == i + 1, labels == j + 1
            iou[i, j] = (g & p).sum() / max(1, (g | p).sum())
    r, c = linear_sum_assignment(-iou)
    out = np.zeros(max(k, n))
    out[: len(r)] = iou[r, c]
    return out


@pytest.mark.parametrize("top", ["a", "b"])
@pytest.mark.parametrize("hole_px", [0, 3])
@pytest.mark.parametrize("colours", [(PINK, GREEN), (PINK, PINK)], ids=["two_colours", "one"])
def test_crossing_goes_to_the_rod_on_top(top, hole_px, colours):
    """One colour: only the shading (a round rod's darker edges) tells which rod is on top."""
    mask, truth, img = _scene(top, hole_px, colours)
    lgs, labels = segment_instances(mask, image=img)
    assert len(lgs) == 2
    ious = _ious(truth, labels)
    assert ious.min() >= 0.95, ious
    # the crossing: both rods' full bands; its pixels carry the label of the rod on top
    cross = render_band((H, W), _curve("a"), 11.0) & render_band((H, W), _curve("b"), 11.0)
    top_label = 1 if top == "a" else 2
    # which predicted instance is the top rod: the one that holds most of its true pixels
    pred_top = np.bincount(labels[truth == top_label], minlength=3)[1:].argmax() + 1
    assert (labels[cross] == pred_top).mean() >= 0.9


@pytest.mark.parametrize("hole_px", [0, 3])
def test_without_a_photo_two_instances_cover_the_mask(hole_px):
    mask, truth, _ = _scene("a", hole_px)
    lgs, labels = segment_instances(mask)
    assert len(lgs) == 2
    assert ((labels > 0) == mask).all()
    assert _ious(truth, labels).min() >= 0.9


def test_guards_and_empty_mask():
    lgs, labels = segment_instances(np.zeros((20, 30), bool))
    assert lgs == [] and labels.shape == (20, 30) and not labels.any()
    with pytest.raises(ValueError, match="mask"):
        segment_instances(np.zeros((4, 4, 3), bool))
    with pytest.raises(ValueError, match="image"):
        segment_instances(np.zeros((20, 30), bool), image=np.zeros((20, 31, 3), np.uint8))


@pytest.mark.skipif(not MBEST.exists(), reason="peerdata/mBEST absent")
def test_mbest_dev_instances_with_photos():
    """mBEST ids 0-19 (the development split), GT union after a 3x3 close-open: the right count
    on every image and a mean instance IoU at the issue's target with margin."""
    k3 = np.ones((3, 3), np.uint8)
    ious, wrong = [], []
    for s in ("S1", "S2", "S3"):
        for i in range(20):
            label = cv2.imread(str(MBEST / s / "labels_png" / f"img{i}.png"), cv2.IMREAD_GRAYSCALE)
            img = cv2.cvtColor(
                cv2.imread(str(MBEST / s / "images" / f"img{i}.jpg")), cv2.COLOR_BGR2RGB
            )
            m = cv2.morphologyEx((label > 0).astype(np.uint8), cv2.MORPH_CLOSE, k3)
            m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k3) > 0
            _, labels = segment_instances(m, image=img)
            if labels.max() != label.max():
                wrong.append(f"{s}/img{i}")
            ious.extend(_ious(label, labels))
    assert not wrong
    assert np.mean(ious) >= 0.95, np.mean(ious)
