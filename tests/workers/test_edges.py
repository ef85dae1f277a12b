"""Masks that follow the DLO's silhouette (issue 39): a width varying along the DLO is followed
to within a pixel; a cut end is square, a rounded one round."""

import numpy as np

from workers.labeling.edges import silhouette_mask
from workers.labeling.masks import polyline_mask_2d
from workers.labeling.pipeline import Annotation2D, label_image

H, W = 120, 260
BG, ROD = (200, 205, 195), (60, 70, 170)


def _tapered_photo():
    """A horizontal rod from u=20 to 240 at v=60 whose width grows from 8 to 18 px, drawn
    exactly (a pixel is the rod's where |v - 60| <= w(u)/2)."""
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    w = 8.0 + 10.0 * (uu - 20) / 220.0
    gt = (uu >= 20) & (uu <= 240) & (np.abs(vv - 60.0) <= w / 2)
    img = np.zeros((H, W, 3), np.uint8) + np.array(BG, np.uint8)
    img[gt] = ROD
    return img, gt


def _column_widths(mask, cols):
    return np.array([mask[:, c].sum() for c in cols], float)


def test_width_varying_along_the_rod_is_followed_within_a_pixel():
    img, gt = _tapered_photo()
    clicks = np.array([[26.0, 61.0], [90.0, 59.0], [150.0, 61.0], [234.0, 60.0]])
    (m,) = label_image(
        image_shape=(H, W),
        intr=None,
        T_robot_camera=None,
        instances=[],
        annotations=[Annotation2D(id=1, uv=clicks, width_px=13.0)],  # the mean width
        image=img,
        overlaps_by_colour=True,
    )
    cols = np.arange(40, 221, 10)
    got, want = _column_widths(m.mask, cols), _column_widths(gt, cols)
    assert np.abs(got - want).max() <= 1.0, (got, want)
    # a tube of the given width misses by up to 5 px
    tube = polyline_mask_2d(np.array([[26.0, 60.0], [234.0, 60.0]]), 13.0, (H, W))
    assert np.abs(_column_widths(tube, cols) - want).max() >= 4
    assert m.info["edges"]["edges_found"] > 0.9


def test_flat_end_is_square_and_round_end_round():
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    img = np.zeros((H, W, 3), np.uint8) + np.array(BG, np.uint8)
    r = 7.0
    body = (uu >= 40) & (uu <= 200) & (np.abs(vv - 60.0) <= r)  # cut square at u=40
    cap = np.hypot(uu - 200.0, vv - 60.0) <= r  # rounded at u=200
    img[body | cap] = ROD
    line = np.stack([np.linspace(40 + r, 200, 200), np.full(200, 60.0)], 1)
    mask, info = silhouette_mask(img, line, 2 * r, (H, W))
    assert info["ends"] == ["flat", "round"]
    # the square end's corners are in, the round end's are not
    assert mask[60 - 6, 41] and mask[60 + 6, 41]
    assert not mask[60 - 6, 205] and not mask[60 + 6, 205]
