"""Crossings in the labelling masks (issue 39): the pixels of a crossing go to the DLO on top,
by the photo's colour for 2D annotations and 3D instances, by depth for two DLOs of one colour;
a DLO nobody annotated takes its pixels out of the mask it lies on."""

import numpy as np

from workers.labeling.geometry import Intrinsics
from workers.labeling.masks import polyline_mask_2d
from workers.labeling.pipeline import Annotation2D, Instance3D, label_image

H, W = 160, 200
BG, RED, BLUE = (205, 200, 190), (190, 40, 35), (40, 60, 185)
WIDTH = 12.0


def _line(a, b, n=200):
    return np.linspace(a, b, n)


HORIZ = _line([10.0, 80.0], [190.0, 80.0])  # (u, v) px
VERT = _line([100.0, 8.0], [100.0, 152.0])


def _shaded(image, uv, width, colour):
    """Paint a rod: its colour, darker towards its two edges (a tube's shading)."""
    m = polyline_mask_2d(uv, width, (H, W))
    inner = polyline_mask_2d(uv, 0.5 * width, (H, W))
    image[m] = np.asarray(colour) * 0.75
    image[inner] = colour
    return m


def _photo(under, over, colours=(RED, BLUE)):
    """A photo of rod `under` crossed by rod `over` ((K, 2) px lines) -> (image, their masks)."""
    img = np.zeros((H, W, 3), np.float64) + BG
    m_under = _shaded(img, under, WIDTH, colours[0])
    m_over = _shaded(img, over, WIDTH, colours[1])
    return img.astype(np.uint8), m_under & ~m_over, m_over


def _clicks(line, every=40):
    return line[::every].copy() if len(line) % every == 1 else np.vstack([line[::every], line[-1]])


def _by_id(masks):
    return {(m.source, m.source_id): m for m in masks}


def _crossing_px(a, b):
    return polyline_mask_2d(a, WIDTH, (H, W)) & polyline_mask_2d(b, WIDTH, (H, W))


def test_2d_annotations_lower_rod_leaves_the_upper_rods_pixels():
    img, gt_under, gt_over = _photo(HORIZ, VERT)
    anns = [
        Annotation2D(id=1, uv=_clicks(HORIZ), width_px=WIDTH),
        Annotation2D(id=2, uv=_clicks(VERT), width_px=WIDTH),
    ]
    out = _by_id(
        label_image(
            image_shape=(H, W),
            intr=None,
            T_robot_camera=None,
            instances=[],
            annotations=anns,
            image=img,
            overlaps_by_colour=True,
        )
    )
    lower, upper = out["annotation", 1], out["annotation", 2]
    x = _crossing_px(HORIZ, VERT)
    assert not (lower.mask & x).any()  # the lower rod excludes the crossing
    assert (upper.mask & x).sum() >= 0.95 * x.sum()
    assert not (lower.mask & upper.mask).any()
    (c,) = lower.info["crossings"]
    assert c["with"] == {"source": "annotation", "id": 2}
    assert c["on_top"] is False and c["by"] == "colour+edges" and c["confidence"] > 0.3
    assert upper.info["crossings"][0]["on_top"] is True
    # and the other way round: the same clicks on the mirrored photo
    img2, _, _ = _photo(VERT, HORIZ, colours=(BLUE, RED))
    out2 = _by_id(
        label_image(
            image_shape=(H, W),
            intr=None,
            T_robot_camera=None,
            instances=[],
            annotations=anns,
            image=img2,
            overlaps_by_colour=True,
        )
    )
    assert not (out2["annotation", 2].mask & x).any()
    assert (out2["annotation", 1].mask & x).sum() >= 0.95 * x.sum()


# a camera 0.5 m above the table looking straight down (robot frame = camera frame)
FX = 500.0
INTR = Intrinsics(W, H, FX, FX, (W - 1) / 2, (H - 1) / 2)
T = np.eye(4)


def _to_3d(uv, z):
    """(K, 2) px at depth z m -> (K, 3) camera-frame points."""
    X = (uv[:, 0] - INTR.cx) * z / FX
    Y = (uv[:, 1] - INTR.cy) * z / FX
    return np.stack([X, Y, np.full(len(uv), z)], 1)


def _instances(z_horiz, z_vert):
    d = WIDTH * 0.5 / FX  # ~12 px wide at 0.5 m
    return [
        Instance3D(1, _to_3d(HORIZ[::20], z_horiz), d),
        Instance3D(2, _to_3d(VERT[::20], z_vert), d),
    ]


def _label_instances(img, insts):
    return _by_id(
        label_image(
            image_shape=(H, W),
            intr=INTR,
            T_robot_camera=T,
            instances=insts,
            annotations=[],
            image=img,
            overlaps_by_colour=True,
        )
    )


def test_3d_instance_lower_rod_leaves_the_upper_rods_pixels_by_colour():
    # the vertical rod is on top in the photo; the depths differ by less than depth can tell
    img, _, _ = _photo(HORIZ, VERT)
    out = _label_instances(img, _instances(0.5000, 0.5002))
    x = _crossing_px(HORIZ, VERT)
    lower, upper = out["instance", 1], out["instance", 2]
    assert (lower.mask & x).sum() <= 0.02 * x.sum()
    assert (upper.mask & x).sum() >= 0.9 * x.sum()
    (c,) = lower.info["crossings"]
    assert c["with"] == {"source": "instance", "id": 2} and c["on_top"] is False
    assert c["by"] == "colour+edges"


def test_same_colour_crossing_is_decided_by_the_instances_depth():
    img, _, _ = _photo(HORIZ, VERT, colours=(RED, RED))
    x = _crossing_px(HORIZ, VERT)
    for near, far in ((1, 2), (2, 1)):
        z = {near: 0.49, far: 0.50}
        out = _label_instances(img, _instances(z[1], z[2]))
        assert (out["instance", near].mask & x).sum() >= 0.9 * x.sum()
        assert (out["instance", far].mask & x).sum() <= 0.02 * x.sum()
        c = out["instance", far].info["crossings"][0]
        assert c["by"] == "depth" and c["on_top"] is False and c["confidence"] == 1.0


def test_unannotated_rod_on_top_takes_its_pixels_out():
    img, gt_under, _ = _photo(HORIZ, VERT)
    (m,) = label_image(
        image_shape=(H, W),
        intr=None,
        T_robot_camera=None,
        instances=[],
        annotations=[Annotation2D(id=1, uv=_clicks(HORIZ), width_px=WIDTH)],
        image=img,
        overlaps_by_colour=True,
    )
    x = _crossing_px(HORIZ, VERT)
    assert (m.mask & x).sum() <= 0.1 * x.sum()
    assert (m.mask & gt_under).sum() >= 0.95 * gt_under.sum()
    (h,) = m.info["hidden"]
    assert abs(h["at"][0] - 100) <= 3 and abs(h["at"][1] - 80) <= 3
    # without the other rod the mask runs straight through
    plain = np.zeros((H, W, 3), np.float64) + BG
    _shaded(plain, HORIZ, WIDTH, RED)
    (m2,) = label_image(
        image_shape=(H, W),
        intr=None,
        T_robot_camera=None,
        instances=[],
        annotations=[Annotation2D(id=1, uv=_clicks(HORIZ), width_px=WIDTH)],
        image=plain.astype(np.uint8),
        overlaps_by_colour=True,
    )
    assert (m2.mask & x).sum() >= 0.95 * x.sum() and "hidden" not in m2.info


def test_a_line_off_its_rod_for_a_stretch_is_not_hidden_by_another():
    # the photo shows the ground for 20 px along the rod's line (a gap, as where a corrected
    # line leaves its rod): the ground's colour is no DLO lying on it, nothing is reported
    from workers.labeling.crossings import hidden_by_unlabelled

    img = np.zeros((H, W, 3), np.float64) + BG
    _shaded(img, HORIZ, WIDTH, RED)
    gap = polyline_mask_2d(np.array([[90.0, 80.0], [110.0, 80.0]]), WIDTH + 2, (H, W))
    img[gap] = BG
    img = img.astype(np.uint8)
    tube = polyline_mask_2d(HORIZ, WIDTH, (H, W))
    out, hidden = hidden_by_unlabelled(img, tube, HORIZ, WIDTH)
    assert hidden == []
    # while a rod of another colour across it is
    img2, _, _ = _photo(HORIZ, VERT)
    _, hidden2 = hidden_by_unlabelled(img2, tube, HORIZ, WIDTH)
    assert len(hidden2) == 1
