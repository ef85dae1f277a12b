"""kb/kd recovery from 5 random actions (simulated ropes), both methods, and the split rule."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from models.polylines import resample_by_count
from workers.planning.estimation import (
    R_MAX,
    R_MIN,
    estimate_params,
    fit_length,
    random_probe_actions,
    split_ratio,
)
from workers.planning.model import SimulatorModel, SurrogateModel
from workers.planning.simsystem import APART, SimulatedRope


def _observations(model, kd, kb, length, mass, rng, n=5):
    s = np.zeros((16, 2))
    s[:, 0] = np.linspace(0, length, 16)
    out = []
    for a in random_probe_actions(n, rng):
        m = np.array([a["dx"], a["dy"], a["dtheta"]])
        f = model(
            torch.as_tensor(s)[None],
            torch.tensor([a["edge"]]),
            torch.as_tensor(m)[None],
            torch.tensor([[kd, kb, length, mass]], dtype=torch.float64),
        )
        f = f[0].detach().numpy()
        out.append((s, a["edge"], m, f))
        s = f
    return out


@pytest.mark.parametrize("r", [R_MIN, 0.01, 0.3, R_MAX, 10.0])
def test_split_rule_in_range(r):
    kd, kb = split_ratio(r)
    assert 1.0 <= kd <= 30.0 and 0.05 <= kb <= 1.5
    if R_MIN <= r <= R_MAX:
        assert math.isclose(kb / kd, r, rel_tol=1e-9)


def test_grid_recovers_ratio_with_simulator():
    rng = np.random.default_rng(3)
    sim = SimulatorModel()
    errs = []
    for _ in range(3):
        kd, kb, length = rng.uniform(1, 30), rng.uniform(0.05, 1.5), rng.uniform(0.3, 0.45)
        rope = SimulatedRope(length, 0.05, kd, kb, seed=int(rng.integers(1000)), noise=0.0)
        obs = []
        for a in random_probe_actions(5, rng):
            before = rope.observe()
            after = rope.execute(a)
            obs.append((before, a["edge"], np.array([a["dx"], a["dy"], a["dtheta"]]), after))
        est = estimate_params(
            obs, length=length, mass=0.05, model=sim, method="gradient", n_coarse=11, n_fine=5
        )
        assert est.method.startswith("grid")  # the simulator has no gradients
        kd_exact, kb_exact = split_ratio(kb / kd)  # what an exact ratio would give
        assert est.kd == pytest.approx(kd_exact, rel=0.35), (est, kd, kb)
        assert est.kb == pytest.approx(kb_exact, rel=0.35), (est, kd, kb)
        errs.append(abs(est.ratio / (kb / kd) - 1))
    assert np.median(errs) < 0.10, errs


def test_gradient_recovers_ratio_with_differentiable_model():
    rng = np.random.default_rng(4)
    sur = SurrogateModel(substeps=6, settle=3)
    errs = []
    for _ in range(3):
        kd, kb = rng.uniform(1, 30), rng.uniform(0.05, 1.5)
        obs = _observations(sur, kd, kb, 0.4, 0.05, rng)
        est = estimate_params(  # (the surrogate stretches the rope: not fitted to its length)
            obs, length=0.4, mass=0.05, model=sur, method="gradient", starts=3, steps=40, fit=False
        )
        assert est.method == "gradient" and len(est.loss_curve) == 40
        assert est.loss_curve[-1] < est.loss_curve[0]
        errs.append(abs(est.ratio / (kb / kd) - 1))
    assert np.median(errs) < 0.10, errs


def test_bad_inputs():
    with pytest.raises(ValueError, match="observations"):
        estimate_params([], length=0.4, mass=0.05, model=SurrogateModel())
    with pytest.raises(ValueError, match="method"):
        estimate_params(
            [(np.zeros((16, 2)), 0, np.zeros(3), np.zeros((16, 2)))],
            length=0.4,
            mass=0.05,
            model=SurrogateModel(),
            method="magic",
        )


def _extended(shape: np.ndarray, by: float) -> np.ndarray:
    """The shape as a mask's line graph sees it: reaching `by` m further at both ends (the
    round end caps), 16 nodes by arc length along that."""
    s = np.array(shape, dtype=np.float64)
    for end, nxt in ((0, 1), (-1, -2)):
        t = s[end] - s[nxt]
        s[end] = s[end] + by * t / np.linalg.norm(t)
    return resample_by_count(s, 16)


def test_fit_length_takes_the_middle_stretch_of_a_long_seen_shape():
    true = np.zeros((16, 2))
    true[:, 0] = np.linspace(0.2, 0.56, 16)
    true[:, 1] = 0.02 * np.sin(np.linspace(0, 3, 16))
    length = float(np.linalg.norm(np.diff(true, axis=0), axis=1).sum())
    fitted = fit_length(_extended(true, 0.006), length)
    assert fitted.shape == (16, 2)
    assert np.linalg.norm(np.diff(fitted, axis=0), axis=1).sum() == pytest.approx(length, rel=1e-3)
    assert np.linalg.norm(fitted - true, axis=1).mean() < 0.001
    # a shape not longer than the length is kept as it is
    assert np.array_equal(fit_length(true, length), true)
    assert np.array_equal(fit_length(true, length * 1.2), true)


def test_fitting_to_the_length_lowers_the_ratio_error_of_mask_observations():
    """Ropes seen through the line graph of rendered masks (the `apart` rope, ~3 % long):
    estimates from observations fitted to the length are closer to the hidden kb/kd."""
    sim = SimulatorModel()
    rng = np.random.default_rng(0)
    for kd, kb, length in [(7.87, 0.598, 0.36), (2.77, 0.211, 0.26), (8.7, 0.125, 0.26)]:
        rope = SimulatedRope(length, 0.05, kd, kb, config=APART)
        obs = []
        for a in random_probe_actions(3, rng):
            before = rope.observe()
            after = rope.execute(a)
            obs.append((before, a["edge"], np.array([a["dx"], a["dy"], a["dtheta"]]), after))
        kw = {"length": length, "mass": 0.05, "model": sim, "method": "grid"}
        fitted = estimate_params(obs, **kw, n_coarse=11, n_fine=5)
        raw = estimate_params(obs, **kw, n_coarse=11, n_fine=5, fit=False)
        err = [abs(math.log(e.ratio / (kb / kd))) for e in (fitted, raw)]
        assert err[0] < err[1], (kd, kb, fitted.ratio, raw.ratio)
