"""workers.labeling.mask_snap: projected centreline points move along their normals to the
middle of the mask's nearest DLO run, within reach."""

from __future__ import annotations

import numpy as np

from workers.labeling.mask_snap import MaskSnapCorrector, snap_to_mask


def test_points_snap_to_the_middle_of_the_nearest_run_within_reach():
    mask = np.zeros((100, 120), bool)
    mask[50:56, 10:110] = True  # a DLO 6 px wide, its middle at v = 52.5
    mask[20:24, 10:110] = True  # another, farther from the line
    line = np.stack([np.linspace(20, 100, 9), np.full(9, 42.0)], 1)
    cl, width, conf = snap_to_mask(mask, line, 5.0, reach_px=25.0)
    assert (conf == 1).all()
    assert np.allclose(cl[:, 1], 52.5, atol=0.5) and np.allclose(cl[:, 0], line[:, 0])
    assert np.allclose(width, 6.0, atol=1.0)
    far = np.stack([np.linspace(20, 100, 5), np.full(5, 90.0)], 1)
    cl, width, conf = MaskSnapCorrector(reach_px=10.0)(mask, far, np.full(5, 5.0))
    assert (conf == 0).all() and np.array_equal(cl, far) and (width == 5.0).all()
