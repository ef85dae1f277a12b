"""The corrector benchmark's image-evidence check of ground-truth centrelines."""

import numpy as np

from bench.corrector import (
    affine_residuals,
    contrast_map,
    image_centre_offsets,
    photo_centreline,
    photo_edge_offsets,
)
from models.polylines import polyline_tangents


def _tube_image(centre_v: float, width: float) -> np.ndarray:
    """A grey board with a dark horizontal cable of `width` px centred at row centre_v
    (anti-aliased)."""
    img = np.full((120, 200, 3), 200, np.uint8)
    vv = np.arange(120)[:, None] + 0.0 * np.arange(200)[None, :]
    cover = np.clip(width / 2 + 0.5 - np.abs(vv - centre_v), 0, 1)
    img[:] = (200 - 170 * cover[..., None]).astype(np.uint8)
    return img


def test_centre_offsets_measure_how_far_a_line_lies_from_the_dlo_in_the_photo():
    width = 8.0
    contrast = contrast_map(_tube_image(60.3, width))
    u = np.arange(30.0, 170.0)
    on = image_centre_offsets(contrast, np.stack([u, np.full_like(u, 60.3)], 1), width)
    assert np.nanmedian(np.abs(on)) < 0.15
    # a line 1.5 px below the cable: the cable's centre lies 1.5 px along the normal (-v here)
    below = image_centre_offsets(contrast, np.stack([u, np.full_like(u, 61.8)], 1), width)
    assert abs(np.nanmedian(below) - 1.5) < 0.2
    # reversed direction flips the normal and the sign
    back = image_centre_offsets(contrast, np.stack([u[::-1], np.full_like(u, 61.8)], 1), width)
    assert abs(np.nanmedian(back) + 1.5) < 0.2


def test_centre_offsets_are_nan_where_the_photo_shows_nothing():
    flat = contrast_map(np.full((80, 80, 3), 128, np.uint8))
    u = np.arange(10.0, 70.0)
    off = image_centre_offsets(flat, np.stack([u, np.full_like(u, 40.0)], 1), 6.0)
    assert np.isnan(off).all()
    assert image_centre_offsets(flat, np.array([[5.0, 5.0]]), 6.0).shape == (1,)


def test_edge_offsets_find_the_dlo_between_its_edges_shaded_side_and_shadow_too():
    width = 8.0
    img = _tube_image(60.3, width)
    u = np.arange(30.0, 170.0)
    for v in (60.3, 61.8, 59.0):  # along the normal (0, -1): the cable lies v - 60.3 px away
        off = photo_edge_offsets(img, np.stack([u, np.full_like(u, v)], 1), width)
        assert abs(np.nanmedian(off) - (v - 60.3)) < 0.05
    # its lower half in shade and a shadow cast below it: the contrast's centroid leans
    # towards them, the edges do not
    shaded = img.astype(float)
    vv = np.arange(120)[:, None] + 0.0 * np.arange(200)[None, :]
    shaded[(vv > 60.3) & (vv < 64.3)] *= 0.5
    shaded[(vv >= 64.8) & (vv < 68)] -= 60
    shaded = shaded.clip(0, 255).astype(np.uint8)
    line = np.stack([u, np.full_like(u, 60.3)], 1)
    assert abs(np.nanmedian(photo_edge_offsets(shaded, line, width))) < 0.1
    assert abs(np.nanmedian(image_centre_offsets(contrast_map(shaded), line, width))) > 0.5
    flat = np.full((80, 80, 3), 128, np.uint8)
    assert np.isnan(photo_edge_offsets(flat, line[:20] - [0, 30], width)).all()


def test_photo_centreline_moves_a_line_onto_the_dlo_the_photo_shows():
    width = 8.0
    img = _tube_image(60.3, width)
    u = np.arange(30.0, 170.0)
    line = np.stack([u, np.full_like(u, 61.8)], 1)
    moved = photo_centreline(line, photo_edge_offsets(img, line, width))
    assert np.abs(moved[:, 1] - 60.3).max() < 0.05
    np.testing.assert_allclose(moved[:, 0], u)
    # NaN offsets are filled from their neighbours; with under two known, the line stays
    d = np.full(len(u), np.nan)
    d[[10, 100]] = 1.5  # along the normal (0, -1)
    np.testing.assert_allclose(photo_centreline(line, d)[:, 1], 60.3, atol=1e-9)
    d[10] = np.nan
    np.testing.assert_array_equal(photo_centreline(line, d), line)


def _offsets_of_an_affine_map(lines, a, b, shape):
    """The normal components of the displacement A q + b (q: px from the image centre / 100)
    at every point of the lines."""
    out = []
    for uv in lines:
        tg = polyline_tangents(uv)
        n = np.stack([tg[:, 1], -tg[:, 0]], 1)
        q = (uv - [shape[1] / 2, shape[0] / 2]) / 100.0
        out.append(((q @ np.asarray(a).T + b) * n).sum(1))
    return out


def test_affine_residuals_leave_what_no_registration_explains():
    shape = (480, 640)
    t = np.linspace(0, 1, 200)[:, None]
    lines = [
        np.hstack([60 + 500 * t, 100 + 40 * np.sin(6 * t)]),
        np.hstack([300 + 80 * np.cos(4 * t), 60 + 380 * t]),
        np.hstack([600 - 520 * t, 420 - 300 * t**2]),
    ]
    a, b = [[0.02, -0.01], [0.015, 0.03]], [0.9, -0.4]
    offs = _offsets_of_an_affine_map(lines, a, b, shape)
    assert np.median(np.abs(np.concatenate(offs))) > 0.3
    assert np.abs(affine_residuals(lines, offs, shape)).max() < 1e-6
    # a local bump of 1.5 px on one line is what stays; the map is not pulled by it
    offs[1] = offs[1] + np.where(np.abs(t[:, 0] - 0.5) < 0.1, 1.5, 0.0)
    offs[0][:5] = np.nan
    left = affine_residuals(lines, offs, shape)
    assert len(left) == 3 * 200 - 5
    bump = np.abs(left[195 + np.flatnonzero(np.abs(t[:, 0] - 0.5) < 0.1)])
    assert np.median(bump) > 1.3
    assert np.median(np.abs(left)) < 0.05
    assert len(affine_residuals([lines[2][:8]], [offs[2][:8]], shape)) == 0  # too few


def _two_bands(colour_a, colour_b):
    """A grey board with a horizontal band (colour_a, a white highlight along its middle) and a
    vertical band over it (colour_b): the image, the semantic mask and the two true masks."""
    img = np.full((160, 200, 3), 120, np.uint8)
    a = np.zeros((160, 200), bool)
    a[70:86, 10:190] = True
    b = np.zeros((160, 200), bool)
    b[10:150, 92:108] = True
    img[a] = colour_a
    img[74:76, 10:190] = (250, 250, 250)  # a specular highlight: no chroma
    img[b] = colour_b
    return img, a | b, a & ~b, b


def test_split_by_colour_gives_each_of_two_coloured_dlos_its_own_mask():
    from bench.corrector import iou, split_by_colour

    img, sem, a, b = _two_bands((200, 30, 30), (30, 40, 200))
    parts = split_by_colour(img, sem)
    assert parts is not None and len(parts) == 2
    ious = sorted([max(iou(p, a), iou(p, b)) for p in parts])
    assert ious[0] > 0.95
    assert {int(np.argmax([iou(p, a), iou(p, b)])) for p in parts} == {0, 1}


def test_split_by_colour_gives_up_on_dlos_of_one_colour():
    from bench.corrector import split_by_colour

    img, sem, _, _ = _two_bands((200, 30, 30), (190, 35, 35))
    assert split_by_colour(img, sem) is None
