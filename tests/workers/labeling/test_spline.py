import numpy as np
import pytest

from models.polylines import polyline_length, resample_by_spacing
from workers.labeling.spline import CLICK_SIGMA_PX, label_spline, smooth_polyline


def test_two_points_straight_line():
    out = smooth_polyline(np.array([[0.0, 0.0], [10.0, 0.0]]), spacing_px=1.0)
    assert np.allclose(out[:, 0], np.arange(11)) and np.allclose(out[:, 1], 0)


def test_three_points_quadratic_passes_through():
    P = np.array([[0.0, 0.0], [10.0, 5.0], [20.0, 0.0]])
    out = smooth_polyline(P, spacing_px=0.5)
    assert np.allclose(out[0], P[0]) and np.allclose(out[-1], P[-1])
    assert np.min(np.linalg.norm(out - P[1], axis=1)) < 0.3
    steps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert steps.max() <= 0.51 and steps.min() > 0.45


def test_circle_equal_spacing_and_on_curve():
    th = np.linspace(0, np.pi, 9)
    P = np.stack([100 + 50 * np.cos(th), 100 + 50 * np.sin(th)], 1)
    out, par = smooth_polyline(np.vstack([P[:3], P[2:3], P[3:]]), spacing_px=1.0, return_param=True)
    r = np.linalg.norm(out - 100, axis=1)
    assert np.max(np.abs(r - 50)) < 0.05
    steps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert np.ptp(steps) < 0.02 and abs(steps.mean() - 1) < 0.02
    assert par[0] == 0 and par[-1] == pytest.approx(8) and np.all(np.diff(par) > 0)


def test_smoothing_reduces_noise():
    rng = np.random.default_rng(1)
    x = np.linspace(0, 200, 21)
    P = np.stack([x, 0.5 * x], 1) + rng.normal(0, 2, (21, 2))
    s0 = smooth_polyline(P)
    s1 = smooth_polyline(P, smoothing=21 * 8.0)
    assert polyline_length(s1) < polyline_length(s0)


def test_resample_any_dim():
    P = np.array([[0, 0, 0], [0, 0, 1.0], [0, 1.0, 1.0]])
    out = resample_by_spacing(P, 0.25)
    assert out.shape == (9, 3) and np.allclose(out[4], [0, 0, 1])
    assert resample_by_spacing(np.zeros((3, 3)), 0.1).shape == (1, 3)


def test_bad_input():
    with pytest.raises(ValueError, match="uv"):
        smooth_polyline(np.array([[0.0, np.nan], [1.0, 1.0]]))
    with pytest.raises(ValueError, match="spacing"):
        resample_by_spacing(np.zeros((2, 2)), 0)


def test_dedupe_drops_points_closer_than_tol_to_the_last_kept_one():
    from workers.labeling.spline import _dedupe

    P = np.array([[0.0, 0], [0, 0], [1, 0], [1, 1e-12], [1, 2e-12], [2, 0]])
    np.testing.assert_array_equal(_dedupe(P, 1e-9), P[[0, 2, 5]])
    Q = np.array([[0.0, 0], [1, 0], [2, 0]])
    assert _dedupe(Q, 1e-9) is Q  # nothing to drop


def test_label_spline_approximates_by_the_click_noise():
    rng = np.random.default_rng(2)
    x = np.linspace(0, 300, 16)
    truth = np.stack([x, 100 + 0.002 * (x - 150) ** 2], 1)
    P = truth + rng.normal(0, 1.5, truth.shape)
    interp = label_spline(P)  # the default: interpolating (s = 0)
    approx = label_spline(P, sigma_px=CLICK_SIGMA_PX)  # s = 16 * 1.5**2
    assert np.array_equal(interp, smooth_polyline(P))
    assert np.array_equal(approx, smooth_polyline(P, smoothing=len(P) * CLICK_SIGMA_PX**2))

    def err(c):
        return np.abs(c[:, 1] - (100 + 0.002 * (c[:, 0] - 150) ** 2)).mean()

    assert err(approx) < err(interp)
