import math

import numpy as np
import pytest
import torch

from models.polylines import arc_length, resample_by_count, resample_by_count_torch
from models.shapes import N_NODES, canonical_frame, shape_error


def test_resample_equal_arc_length():
    pts = np.array([[0.0, 0.0], [0.1, 0.0], [0.1, 0.2]])
    out = resample_by_count(pts, N_NODES)
    assert out.shape == (16, 2)
    seg = np.linalg.norm(np.diff(out, axis=0), axis=1)
    np.testing.assert_allclose(seg[[0, 1, 2, 8, 9]], 0.3 / 15, rtol=1e-9)
    np.testing.assert_allclose(out[[0, -1]], pts[[0, -1]])
    assert arc_length(pts) == pytest.approx(0.3)


def test_resample_torch_matches_numpy():
    rng = np.random.default_rng(0)
    pts = np.cumsum(rng.normal(size=(7, 2)), axis=0)
    t = resample_by_count_torch(torch.tensor(pts)[None], N_NODES)[0].numpy()
    np.testing.assert_allclose(t, resample_by_count(pts, N_NODES), atol=1e-9)


def test_resample_rejects_bad_points():
    with pytest.raises(ValueError, match="points"):
        resample_by_count(np.zeros((1, 2)), N_NODES)


def test_shape_error_is_mean_node_distance():
    a = np.zeros((16, 2))
    b = a.copy()
    b[:, 1] = 0.003
    assert shape_error(a, b) == pytest.approx(0.003)


def test_canonical_frame_is_rotation_invariant_and_flips_by_edge():
    rng = np.random.default_rng(1)
    shape = torch.tensor(np.cumsum(rng.normal(scale=0.02, size=(1, 16, 2)), axis=1))
    shape[..., 0] += torch.linspace(0, 0.3, 16, dtype=torch.float64)
    th = 2.0
    rot = torch.tensor(
        [[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]], dtype=torch.float64
    )
    for edge in (2, 12):
        e = torch.tensor([edge])
        c1, r1, f1 = canonical_frame(shape, e)
        c2, r2, f2 = canonical_frame(shape @ rot.T + 0.5, e)
        q1 = (shape - c1[:, None]) @ r1.transpose(1, 2)
        q2 = (shape @ rot.T + 0.5 - c2[:, None]) @ r2.transpose(1, 2)
        torch.testing.assert_close(q1, q2)
        assert bool(f1) == (edge > 7)
        first, last = (q1[0, -1], q1[0, 0]) if bool(f1) else (q1[0, 0], q1[0, -1])
        assert last[0] > first[0]
