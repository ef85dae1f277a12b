import numpy as np
import pytest
from scipy.spatial import cKDTree

from workers.labeling.geometry import Intrinsics, make_transform
from workers.labeling.masks import (
    LineDepth,
    mask_iou,
    nonzero_2d,
    polyline_mask_2d,
    resolve_overlaps,
    tube_mask_3d,
)
from workers.labeling.projection import project_points
from workers.labeling.trajectory import look_at_rotation


def coverage_gt(uv, w, shape, ss=4):
    """Independent 4x supersampled GT: subpixel within w/2 of the polyline, coverage >= 0.5."""
    H, W = shape
    seg = np.linalg.norm(np.diff(uv, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0, s[-1], int(s[-1] / 0.02) + 2)
    dense = np.stack([np.interp(t, s, uv[:, 0]), np.interp(t, s, uv[:, 1])], 1)
    ys, xs = np.mgrid[0 : H * ss, 0 : W * ss]
    q = np.stack([(xs.ravel() + 0.5) / ss - 0.5, (ys.ravel() + 0.5) / ss - 0.5], 1)
    best, _ = cKDTree(dense).query(q, distance_upper_bound=w)
    return (best <= w / 2).reshape(H, ss, W, ss).mean((1, 3)) >= 0.5


def test_polyline_mask_exact_rectangle():
    m = polyline_mask_2d(np.array([[10.0, 20.0], [50.0, 20.0]]), 6.0, (40, 70))
    # pixel centres within 3 px of the segment: rows 17..23, caps round
    assert m[17:24, 10:51].all() and not m[16, 30] and not m[24, 30]
    assert m[20, 7] and not m[20, 6] and m[20, 53] and not m[20, 54]


@pytest.mark.parametrize("w", [3.0, 5.5, 9.0])
def test_polyline_mask_matches_coverage_gt(w):
    t = np.linspace(0, 1, 25)
    uv = np.stack([10 + 100 * t, 40 + 20 * np.sin(5 * t)], 1)
    gt = coverage_gt(uv, w, (80, 120))
    m = polyline_mask_2d(uv, w, (80, 120))
    assert mask_iou(m, gt) > 0.96


def test_polyline_mask_variable_width_and_values():
    uv = np.array([[10.0, 30.0], [90.0, 30.0]])
    m, vmap = polyline_mask_2d(uv, np.array([2.0, 12.0]), (60, 100), values=np.array([1.0, 2.0]))
    assert m[:, 15].sum() < m[:, 85].sum()
    assert np.isclose(vmap[30, 50], 1.5, atol=0.02) and np.isnan(vmap[0, 0])


def _within_radius(uv, r, shape, step=0.01):
    """Brute force: pixel centres within r (scalar or per vertex, linear along the line) of a
    polyline sampled every `step` px: the union of the swept discs."""
    H, W = shape
    seg = np.linalg.norm(np.diff(uv, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0, s[-1], int(s[-1] / step) + 2)
    dense = np.stack([np.interp(t, s, uv[:, 0]), np.interp(t, s, uv[:, 1])], 1)
    rd = np.interp(t, s, np.broadcast_to(r, (len(uv),)))
    ys, xs = np.mgrid[0:H, 0:W]
    q = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    best = np.full(len(q), np.inf)
    for i in range(0, len(dense), 500):
        d = np.linalg.norm(q[:, None] - dense[None, i : i + 500], axis=2) - rd[None, i : i + 500]
        best = np.minimum(best, d.min(1))
    return (best <= 1e-6).reshape(H, W)


@pytest.mark.parametrize("seed", range(6))
def test_polyline_mask_is_exact_coverage_of_the_swept_disc(seed):
    # random walks (sharp corners, folds), some on the pixel lattice; seeds 3-5 with widths
    # varying along the line
    rng = np.random.default_rng(seed)
    uv = np.cumsum(rng.normal(0, 3, (int(rng.integers(2, 14)), 2)), 0) + [25.0, 20.0]
    if seed == 1:
        uv = np.round(uv)
    w = (
        float(rng.uniform(1, 12))
        if seed < 3
        else np.clip(rng.uniform(3, 12) + np.cumsum(rng.normal(0, 0.5, len(uv))), 1, None)
    )
    m = polyline_mask_2d(uv, w, (40, 50))
    assert m.any()
    assert np.array_equal(m, _within_radius(uv, np.asarray(w) / 2, (40, 50)))


@pytest.mark.parametrize("seed", range(6))
def test_polyline_mask_of_many_overlaps_is_the_same_coverage(seed, monkeypatch):
    """Intervals summed row by row (the way for wide DLOs, forced here) give the same exact
    coverage as the pixels laid out one by one."""
    import workers.labeling.masks as masks

    monkeypatch.setattr(masks, "_EXPAND_FACTOR", 0)
    rng = np.random.default_rng(seed)
    uv = np.cumsum(rng.normal(0, 3, (int(rng.integers(2, 14)), 2)), 0) + [25.0, 20.0]
    w = float(rng.uniform(1, 12)) if seed < 3 else rng.uniform(1, 12, len(uv))
    m = polyline_mask_2d(uv, w, (40, 50))
    assert m.any()
    assert np.array_equal(m, _within_radius(uv, np.asarray(w) / 2, (40, 50)))


def test_a_wide_dense_line_is_drawn_the_same_either_way(monkeypatch):
    import workers.labeling.masks as masks

    t = np.linspace(0, 1, 400)
    uv = np.stack([-30 + 260 * t, 80 + 40 * np.sin(4 * t)], 1)  # ~1 px apart, off the left
    w = 90 + 40 * t
    z = 0.5 + 0.3 * t
    wide = polyline_mask_2d(uv, w, (150, 200), values=z)  # ~100 overlaps deep: summed
    monkeypatch.setattr(masks, "_EXPAND_FACTOR", 10**9)
    laid = polyline_mask_2d(uv, w, (150, 200), values=z)
    assert wide[0].sum() > 10_000
    assert np.array_equal(wide[0], laid[0])
    assert np.allclose(wide[1][wide[0]], laid[1][laid[0]], atol=1e-6)
    assert np.isnan(wide[1][~wide[0]]).all()


def test_polyline_mask_values_follow_the_nearest_centreline_point():
    t = np.linspace(0, 1, 120)
    uv = np.stack([20 + 160 * t, 50 + 30 * np.sin(5 * t)], 1)
    z = 0.5 + 0.2 * t
    m, vmap = polyline_mask_2d(uv, 10.0, (100, 200), values=z)
    vv, uu = np.nonzero(m)
    _, j = cKDTree(uv).query(np.stack([uu, vv], 1))
    assert np.abs(vmap[vv, uu] - z[j]).max() < 0.004  # 2 % of the range, at the caps
    assert np.isnan(vmap[~m]).all()


def test_line_depth_nearest_point_and_mean_over_runs():
    a = LineDepth([[0.0, 0.0], [10.0, 0.0]], [1.0, 2.0])
    b = LineDepth([[0.0, 5.0], [10.0, 5.0], [40.0, 5.0]], [3.0, 3.0, 6.0])
    both = LineDepth.concat([a, LineDepth(np.zeros((0, 2)), []), b])
    # (row, col): nearest point's depth
    assert both.at(np.array([1, 4, 5]), np.array([9, 1, 39])).tolist() == [2.0, 3.0, 6.0]
    # length-weighted, the jump from one run to the next is not part of the line
    assert both.breaks == (1,)
    assert both.mean() == pytest.approx((10 * 1.5 + 10 * 3.0 + 30 * 4.5) / 50)
    assert LineDepth(np.zeros((0, 2)), []).mean() is None
    with pytest.raises(ValueError, match="z"):
        LineDepth([[0.0, 0.0]], [1.0, 2.0])
    # points without a position or a depth are left out
    gaps = LineDepth([[0.0, 0.0], [np.nan, 1.0], [10.0, 0.0], [20.0, 0.0]], [1.0, 5.0, 2.0, np.nan])
    assert gaps.z.tolist() == [1.0, 2.0] and gaps.at(np.array([0]), np.array([9])).tolist() == [2.0]


def test_resolve_overlaps_with_line_depths_matches_depth_maps():
    # two lines crossing at right angles at different depths: the crossing goes to the nearer
    # one whether the depths come as maps or as centreline depths
    h = np.stack([np.linspace(5, 55, 26), np.full(26, 30.0)], 1)
    v = np.stack([np.full(26, 30.0), np.linspace(5, 55, 26)], 1)
    zh, zv = np.linspace(0.40, 0.50, 26), np.full(26, 0.42)
    (mh, dh), (mv, dv) = (
        polyline_mask_2d(p, 8.0, (60, 60), values=z) for p, z in ((h, zh), (v, zv))
    )
    by_map = resolve_overlaps([mh, mv], [dh, dv])
    by_line = resolve_overlaps([mh, mv], [LineDepth(h, zh), LineDepth(v, zv)])
    assert by_line[1][30, 30] and not by_line[0][30, 30]  # 0.45 behind 0.42
    assert all(np.array_equal(a, b) for a, b in zip(by_map, by_line, strict=True))


def test_tube_mask_line_depth_follows_the_depth_map():
    intr = Intrinsics(320, 240, 300.0, 300.0, 159.5, 119.5)
    T = _cam([0.0, 0.05, 0.5])
    s = np.linspace(0, 1, 40)
    C = np.stack([-0.2 + 0.4 * s, 0.05 * np.sin(4 * s), 0.1 * s], 1)
    m, dmap = tube_mask_3d(C, 0.01, T, intr)
    m2, line = tube_mask_3d(C, 0.01, T, intr, depth_map=False)
    assert np.array_equal(m, m2) and isinstance(line, LineDepth)
    vv, uu = np.nonzero(m)
    assert np.abs(line.at(vv, uu) - dmap[vv, uu]).max() < 0.005
    assert line.mean() == pytest.approx(float(np.nanmean(dmap)), abs=0.005)


def _cam(pos, target=(0, 0, 0)):
    return make_transform(look_at_rotation(np.array(pos, float), np.array(target, float)), pos)


def test_tube_mask_matches_2d_width_and_depth():
    intr = Intrinsics(320, 240, 300.0, 300.0, 159.5, 119.5)
    T = _cam([0.0, 0.0, 0.5])
    C = np.stack(
        [np.linspace(-0.15, 0.15, 50), 0.03 * np.sin(np.linspace(0, 6, 50)), np.zeros(50)], 1
    )
    m, depth = tube_mask_3d(C, 0.01, T, intr)
    uv, z = project_points(C, T, intr)
    gt = coverage_gt(uv, 300 * 0.01 / 0.5, (240, 320), ss=2)
    assert mask_iou(m, gt) > 0.9
    assert np.nanmean(depth) == pytest.approx(0.5, abs=0.002) and np.isnan(depth[~m]).all()


@pytest.mark.parametrize("seed", range(6))
def test_tube_mask_depth_defined_exactly_on_the_mask(seed):
    """The depth map is drawn with the mask's own calls: finite on it, NaN off it (quads,
    caps, thin and wide tubes, curves that leave the image)."""
    rng = np.random.default_rng(seed)
    intr = Intrinsics(320, 240, 300.0, 300.0, 159.5, 119.5, (-0.1, 0.02, 0.0, 0.0, 0.0))
    T = _cam([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.3, 0.6)])
    s = np.linspace(0, 1, 40)
    C = np.stack(
        [
            rng.uniform(-0.3, 0.0) + rng.uniform(0.2, 0.6) * s,
            rng.uniform(0.01, 0.1) * np.sin(rng.uniform(2, 12) * s),
            np.zeros_like(s),
        ],
        1,
    )
    m, depth = tube_mask_3d(C, rng.uniform(0.001, 0.02), T, intr)
    assert m.dtype == bool and m.any()
    assert np.array_equal(np.isnan(depth), ~m)


def test_tube_mask_leaving_image_not_bridged():
    intr = Intrinsics(200, 100, 200.0, 200.0, 99.5, 49.5)
    T = _cam([0.0, 0.0, 0.5])
    # U shape that leaves the image at the top and comes back
    x = np.concatenate([np.full(20, -0.15), np.linspace(-0.15, 0.15, 30), np.full(20, 0.15)])
    y = np.concatenate(
        [np.linspace(0.05, -0.5, 20), np.full(30, -0.5), np.linspace(-0.5, 0.05, 20)]
    )
    C = np.stack([x, y, np.zeros_like(x)], 1)
    m, _ = tube_mask_3d(C, 0.004, T, intr)
    # legs at u = 39.5 and 159.5; the bottom of the U (out of view) is never bridged
    assert m[:, 45:155].sum() == 0
    assert m[:, 35:45].sum() > 100 and m[:, 155:165].sum() > 100


def test_resolve_overlaps_nearer_wins():
    a = np.zeros((10, 10), bool)
    a[2:8, :] = True
    b = np.zeros((10, 10), bool)
    b[:, 3:6] = True
    da = np.where(a, 1.0, np.nan)
    db = np.full((10, 10), 0.5)
    ra, rb = resolve_overlaps([a, b], [da, db])
    assert not (ra & rb).any() and rb[4, 4] and not ra[4, 4] and ra[4, 0]
    ra, rb = resolve_overlaps([a, b], [0.4, 0.9])
    assert ra[4, 4] and not rb[4, 4] and rb[0, 4]
    with pytest.raises(ValueError, match="depths"):
        resolve_overlaps([a], [])


def test_mask_iou():
    a = np.zeros((4, 4), bool)
    a[:2] = True
    b = np.zeros((4, 4), bool)
    b[1:3] = True
    assert mask_iou(a, b) == pytest.approx(1 / 3)
    assert mask_iou(np.zeros((2, 2), bool), np.zeros((2, 2), bool)) == 1.0


def _crossing(top_colour, under_colour):
    """Two 9 px bands crossing at right angles; the vertical one is drawn on top."""
    img = np.full((60, 60, 3), 200, np.uint8)
    a = np.zeros((60, 60), bool)
    a[26:35, :] = True  # horizontal, underneath
    b = np.zeros((60, 60), bool)
    b[:, 26:35] = True  # vertical, on top
    img[a] = under_colour
    img[b] = top_colour
    return img, a, b


def test_resolve_overlaps_gives_a_crossing_to_the_dlo_it_shows():
    img, a, b = _crossing((40, 40, 200), (200, 40, 40))
    # the depths (a few mm off) say the one underneath is nearer
    ra, rb = resolve_overlaps([a, b], [0.40, 0.41], image=img)
    assert rb[30, 30] and not ra[30, 30] and (rb & a).sum() == 81
    ra, rb = resolve_overlaps([a, b], [0.40, 0.41])
    assert ra[30, 30] and not rb[30, 30]


def test_resolve_overlaps_same_colour_falls_back_to_depth():
    img, a, b = _crossing((40, 40, 40), (44, 40, 40))
    ra, rb = resolve_overlaps([a, b], [0.40, 0.41], image=img)
    assert ra[30, 30] and not rb[30, 30]
    with pytest.raises(ValueError, match="image"):
        resolve_overlaps([a, b], [0.40, 0.41], image=img[:10])


def test_resolve_overlaps_by_colour_whatever_the_order_and_number_of_claimants():
    img, a, b = _crossing((40, 40, 200), (200, 40, 40))
    rb, ra = resolve_overlaps([b, a], [0.41, 0.40], image=img)  # the top one listed first
    assert rb[30, 30] and not ra[30, 30] and (rb & a).sum() == 81
    # a third DLO (green, diagonal band) over the same crossing: each overlap pixel goes to
    # the claimant whose colour it shows (the three-claimant path)
    c = np.abs(np.subtract.outer(np.arange(60), np.arange(60))) <= 4
    img[c] = (40, 200, 40)
    ra, rb, rc = resolve_overlaps([a, b, c], [0.40, 0.41, 0.42], image=img)
    assert rc[30, 30] and not (ra[30, 30] or rb[30, 30])
    assert rb[27, 33] and not rc[27, 33]  # in b's band, outside c's
    assert not ((ra & rb) | (ra & rc) | (rb & rc)).any() and ((ra | rb | rc) == (a | b | c)).all()


def test_nonzero_2d_is_np_nonzero():
    rng = np.random.default_rng(3)
    for shape in ((1, 1), (7, 13), (54, 96)):
        a = rng.random(shape) < 0.2
        got, want = nonzero_2d(a), np.nonzero(a)
        assert all(np.array_equal(g, w) for g, w in zip(got, want, strict=True))
    assert all(len(x) == 0 for x in nonzero_2d(np.zeros((3, 4), bool)))
    with pytest.raises(ValueError, match="2D"):
        nonzero_2d(np.zeros(5, bool))
