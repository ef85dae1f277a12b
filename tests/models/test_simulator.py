import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from models.shapes import PARAM_RANGES
from models.simulator import (
    bending_angles,
    bending_energy,
    bending_forces,
    simulate,
    straight_shape,
)

torch.set_num_threads(1)


def _random_batch(b: int, seed: int):
    g = torch.Generator().manual_seed(seed)

    def u(lo, hi):
        return lo + (hi - lo) * torch.rand(b, generator=g, dtype=torch.float64)

    params = torch.stack([u(*PARAM_RANGES[k]) for k in ("kd", "kb", "length", "mass")], -1)
    edge = torch.randint(0, 15, (b,), generator=g)
    r, a = u(0.0, 0.1), u(-math.pi, math.pi)
    motion = torch.stack([r * torch.cos(a), r * torch.sin(a), u(-math.pi / 4, math.pi / 4)], -1)
    return params, edge, motion


def _curved(b: int, seed: int):
    params, edge, motion = _random_batch(b, seed)
    shape = simulate(straight_shape(params[:, 2]), edge, motion, params, steps=(30, 10))
    _, edge, motion = _random_batch(b, seed + 1)
    return shape, edge, motion, params


def test_bending_force_is_minus_grad_energy():
    g = torch.Generator().manual_seed(0)
    shape = torch.cumsum(0.02 * torch.randn(5, 16, 2, generator=g, dtype=torch.float64), 1)
    kb = torch.rand(5, generator=g, dtype=torch.float64) + 0.05
    x = shape.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(bending_energy(x, kb).sum(), x)
    torch.testing.assert_close(bending_forces(shape, kb), -grad, rtol=1e-9, atol=1e-9)


def test_bending_angle_uses_atan2_past_90_degrees():
    shape = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.0, 0.1]]], dtype=torch.float64)
    beta = bending_angles(shape)
    assert beta.item() == pytest.approx(math.pi - math.atan2(0.1, 1.0), abs=1e-9)


def test_translation_and_rotation_invariance():
    shape, edge, motion, params = _curved(6, 3)
    out = simulate(shape, edge, motion, params, steps=(40, 20))
    th, t = 0.7, torch.tensor([0.3, -1.2], dtype=torch.float64)
    rot = torch.tensor(
        [[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]], dtype=torch.float64
    )
    motion2 = motion.clone()
    motion2[:, :2] = motion[:, :2] @ rot.T
    out2 = simulate(shape @ rot.T + t, edge, motion2, params, steps=(40, 20))
    torch.testing.assert_close(out2, out @ rot.T + t, atol=1e-6, rtol=0)


def test_halving_dt_changes_result_by_less_than_half_mm():
    shape, edge, motion, params = _curved(24, 5)
    a = simulate(shape, edge, motion, params)
    b = simulate(shape, edge, motion, params, dt=0.005)
    err = (a - b).norm(dim=-1).mean(-1)
    assert err.mean().item() < 0.5e-3
    assert torch.quantile(err, 0.9).item() < 0.5e-3


def test_strain_bound_over_parameter_corners():
    corners = torch.tensor(
        [
            [kd, kb, ln, ms]
            for kd in (1.0, 30.0)
            for kb in (0.05, 1.5)
            for ln in (0.15, 0.5)
            for ms in (0.01, 0.1)
        ],
        dtype=torch.float64,
    )
    b = corners.shape[0]
    edge = torch.arange(b) % 15
    motion = torch.tensor(
        [[0.1, 0.0, math.pi / 4], [0.0, -0.1, -math.pi / 4]], dtype=torch.float64
    ).repeat(b // 2, 1)
    final, traj = simulate(
        straight_shape(corners[:, 2]), edge, motion, corners, return_trajectory=True
    )
    link = (traj[:, :, 1:] - traj[:, :, :-1]).norm(dim=-1)
    strain = (link / (corners[:, 2, None, None] / 15) - 1).abs()
    assert torch.isfinite(final).all()
    assert strain.max().item() < 0.02


@settings(max_examples=8, deadline=None)
@given(
    kd=st.floats(1.0, 30.0),
    kb=st.floats(0.05, 1.5),
    length=st.floats(0.15, 0.5),
    mass=st.floats(0.01, 0.1),
    edge=st.integers(0, 14),
    r=st.floats(0.0, 0.1),
    ang=st.floats(-math.pi, math.pi),
    dth=st.floats(-math.pi / 4, math.pi / 4),
)
def test_no_nan_anywhere(kd, kb, length, mass, edge, r, ang, dth):
    params = torch.tensor([[kd, kb, length, mass]], dtype=torch.float64)
    motion = torch.tensor([[r * math.cos(ang), r * math.sin(ang), dth]], dtype=torch.float64)
    out = simulate(
        straight_shape(params[:, 2]), torch.tensor([edge]), motion, params, steps=(50, 25)
    )
    assert torch.isfinite(out).all()
    link = (out[:, 1:] - out[:, :-1]).norm(dim=-1)
    assert (link / (length / 15) - 1).abs().max().item() < 0.02


def test_straight_rope_pulled_at_end_translates():
    params = torch.tensor([[10.0, 0.5, 0.3, 0.05]], dtype=torch.float64)
    shape = straight_shape(params[:, 2])
    motion = torch.tensor([[0.05, 0.0, 0.0]], dtype=torch.float64)
    out = simulate(shape, torch.tensor([14]), motion, params)
    shift = out - shape
    torch.testing.assert_close(
        shift[..., 0], torch.full_like(shift[..., 0], 0.05), atol=1e-4, rtol=0
    )
    assert shift[..., 1].abs().max().item() < 1e-6


def test_stiffer_rope_is_straighter():
    soft = torch.tensor([[10.0, 0.05, 0.3, 0.05]], dtype=torch.float64)
    stiff = torch.tensor([[10.0, 1.5, 0.3, 0.05]], dtype=torch.float64)
    shape = straight_shape(torch.tensor([0.3]))
    motion = torch.tensor([[0.0, 0.08, 0.0]], dtype=torch.float64)
    bend = [
        bending_angles(simulate(shape, torch.tensor([7]), motion, p)).abs().sum().item()
        for p in (soft, stiff)
    ]
    assert bend[1] < bend[0]


def test_rejects_bad_input():
    params = torch.tensor([[10.0, 0.5, 0.3, 0.05]], dtype=torch.float64)
    shape = straight_shape(params[:, 2])
    with pytest.raises(ValueError, match="edge"):
        simulate(shape, torch.tensor([15]), torch.zeros(1, 3), params)
    with pytest.raises(ValueError, match="shape"):
        simulate(shape[:, :5], torch.tensor([1]), torch.zeros(1, 3), params)
