"""A corrected line's mask follows the photo's colours (issue 39, workers.labeling.pixels): a
rod wider and narrower than the tube in places is followed to within a pixel; a crossing DLO
of another colour keeps the tube's pixels (the crossings decide them); where the colours do
not separate the tube is kept."""

import numpy as np

from workers.labeling.masks import polyline_mask_2d
from workers.labeling.pixels import follow_colours

H, W = 120, 260
GROUND, ROD, OTHER = (25, 25, 30), (215, 190, 60), (40, 80, 220)
TUBE_W = 13.0  # the line's width: the rod is 12 px wide, where it is not thicker or thinner


def _bulging_photo(rod=ROD, ground=GROUND):
    """A horizontal rod at v=60 from u=20 to 240, 12 px wide but 16 px over u in [60, 85] and
    8 px over u in [150, 180], drawn exactly -> (image, true mask, centreline (K, 2) px)."""
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    w = np.full(W, 12.0)
    w[60:86], w[150:181] = 16.0, 8.0
    gt = (uu >= 20) & (uu <= 240) & (np.abs(vv - 60.0) <= w[uu] / 2)
    img = np.zeros((H, W, 3), np.uint8) + np.array(ground, np.uint8)
    img[gt] = rod
    line = np.stack([np.linspace(20.0, 240.0, 221), np.full(221, 60.0)], 1)
    return img, gt, line


def _widths(mask, cols):
    return np.array([mask[:, c].sum() for c in cols], float)


def test_followed_mask_takes_the_rods_width_where_the_tube_does_not():
    img, gt, line = _bulging_photo()
    tube = polyline_mask_2d(line, TUBE_W, (H, W))
    out, info = follow_colours(img, tube, line, TUBE_W)
    assert info["followed"] is True and info["contrast"] > 150
    cols = np.arange(30, 231)
    err_tube = np.abs(_widths(tube, cols) - _widths(gt, cols))
    err_out = np.abs(_widths(out, cols) - _widths(gt, cols))
    assert err_tube.max() >= 4  # the tube misses the bulge and claims ground at the waist
    assert err_out.max() <= 1  # the followed mask is the rod's to within a pixel
    iou = (out & gt).sum() / (out | gt).sum()
    assert iou > 0.99 > (tube & gt).sum() / (tube | gt).sum()


def test_a_crossing_dlo_of_another_colour_keeps_the_tubes_pixels():
    img, gt, line = _bulging_photo()
    cross = polyline_mask_2d(np.array([[120.0, 0.0], [120.0, 119.0]]), 14.0, (H, W))
    img[cross] = OTHER  # another DLO on top, across the rod
    tube = polyline_mask_2d(line, TUBE_W, (H, W))
    out, info = follow_colours(img, tube, line, TUBE_W)
    assert info["followed"] is True
    assert (out & tube & cross).sum() == (tube & cross).sum()  # left for the crossings
    assert not (out & cross & ~tube).any()  # and nothing of the other DLO added


def test_colours_that_do_not_separate_keep_the_tube():
    img, _, line = _bulging_photo(rod=(120, 110, 100), ground=(90, 90, 90))
    tube = polyline_mask_2d(line, TUBE_W, (H, W))
    out, info = follow_colours(img, tube, line, TUBE_W)
    assert info["followed"] is False and info["contrast"] < 150
    assert np.array_equal(out, tube)


def test_a_dim_limb_inside_the_tube_stays_the_rods():
    """A rod whose outer 2 px each side are shaded to a third of the way from the ground's
    colour (below `ALPHA`): the threshold falls so the mask is not smaller than the tube's
    pixels of the two colours, and the limb stays the rod's (its 12 px, to within a pixel)."""
    img, gt, line = _bulging_photo()
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    w = np.full(W, 12.0)
    w[60:86], w[150:181] = 16.0, 8.0
    limb = gt & (np.abs(vv - 60.0) > w[uu] / 2 - 2)
    img[limb] = (np.array(GROUND) + 0.33 * (np.array(ROD) - np.array(GROUND))).astype(np.uint8)
    straight = np.r_[30:55, 95:145, 190:231]  # where the rod is 12 px wide
    tube = polyline_mask_2d(line, TUBE_W, (H, W))
    out, info = follow_colours(img, tube, line, TUBE_W)
    assert info["followed"] is True and info["alpha"] < 0.33
    assert np.abs(_widths(out, straight) - 12).max() <= 1
    assert (out & limb).sum() >= 0.95 * limb.sum()
