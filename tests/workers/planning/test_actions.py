"""Best action: bounds, recovery of a known one-action target, grasp poses, short closed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from workers.planning.actions import best_action, grasp_poses, validate_action
from workers.planning.model import SurrogateModel
from workers.planning.simsystem import SimulatedRope
from workers.planning.targets import SHAPES, target_shape

SUR = SurrogateModel(substeps=6, settle=3)


def _straight(length=0.4):
    s = np.zeros((16, 2))
    s[:, 0] = np.linspace(0.25, 0.25 + length, 16)
    return s


def test_validate_action():
    assert validate_action({"edge": 3, "dx": 0.06, "dy": -0.08, "dtheta": 0.7})["edge"] == 3
    for bad in (
        {"edge": 15, "dx": 0, "dy": 0, "dtheta": 0},
        {"edge": 2, "dx": 0.08, "dy": 0.07, "dtheta": 0},
        {"edge": 2, "dx": 0, "dy": 0, "dtheta": 0.8},
        {"edge": 1.5, "dx": 0, "dy": 0, "dtheta": 0},
        [1, 2],
    ):
        with pytest.raises(ValueError):
            validate_action(bad)


def test_known_action_is_found_and_valid():
    s = _straight()
    params = np.array([8.0, 0.1, 0.4, 0.05])
    true = {"edge": 10, "dx": 0.03, "dy": 0.07, "dtheta": -0.4}
    tgt = SUR(
        torch.as_tensor(s, dtype=torch.float32)[None],
        torch.tensor([true["edge"]]),
        torch.tensor([[true["dx"], true["dy"], true["dtheta"]]]),
        torch.as_tensor(params, dtype=torch.float32)[None],
    )
    tgt = tgt[0].detach().double().numpy()
    assert np.linalg.norm(tgt - s, axis=1).mean() > 0.008
    r = best_action(s, tgt, params, model=SUR, restarts=2, steps=80, lr=0.1)
    validate_action(r.action)
    for c in r.candidates:
        validate_action({k: c[k] for k in ("edge", "dx", "dy", "dtheta")})
    assert r.predicted_error < 0.003 and abs(r.action["edge"] - true["edge"]) <= 1
    assert r.predicted.shape == (16, 2)
    r2 = best_action(s, tgt, params, model=SUR, restarts=2, steps=20, horizon=2, beam=2)
    validate_action(r2.action)
    assert r2.sequence_error <= r2.predicted_error + 1e-9


def test_grasp_poses():
    s = _straight()
    before, after = grasp_poses(s, {"edge": 0, "dx": 0.01, "dy": 0.02, "dtheta": math.pi / 4})
    assert before[2] == pytest.approx(0.0) and after[2] == pytest.approx(math.pi / 4)
    assert after[0] - before[0] == pytest.approx(0.01)
    assert after[1] - before[1] == pytest.approx(0.02)
    _, a2 = grasp_poses(s[::-1].copy(), {"edge": 0, "dx": 0, "dy": 0, "dtheta": math.pi / 4})
    assert -math.pi <= a2[2] <= math.pi


@pytest.mark.parametrize("kind", SHAPES)
def test_targets_have_length_and_centre(kind):
    t = target_shape(kind, 0.44, centre=(0.4, 0.1), angle=0.3)
    assert t.shape == (16, 2)
    assert np.allclose(t.mean(axis=0), (0.4, 0.1))
    assert 0.40 < np.linalg.norm(np.diff(t, axis=0), axis=1).sum() <= 0.441


def test_short_closed_loop_reduces_error():
    # planner uses the same surrogate as the system's physics proxy is not available cheaply, so
    # run the real simulated rope and plan with the surrogate: feedback must still make progress
    rope = SimulatedRope(0.40, 0.05, 8.0, 0.2, seed=0, noise=0.001)
    tgt = target_shape("U", 0.40, centre=tuple(rope.state.mean(axis=0)))
    err0 = np.linalg.norm(rope.state - tgt, axis=1).mean()
    obs = rope.observe()
    for k in range(3):
        r = best_action(obs, tgt, rope.params, model=SUR, restarts=2, steps=25, seed=k)
        obs = rope.execute(r.action)
    err3 = np.linalg.norm(rope.state - tgt, axis=1).mean()
    assert err3 < 0.8 * err0, (err0, err3)
