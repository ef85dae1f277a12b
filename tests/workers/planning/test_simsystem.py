"""The simulated system the experiment runs on: a rope configured apart from the model the
network learned (time step, discretisation, friction) and seen through the real perception on
rendered masks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.simulator import bending_angles, simulate
from workers.planning.simsystem import (
    APART,
    MIRROR,
    RopeConfig,
    SimulatedRope,
    _simulate_apart,
    camera_above,
    render_mask,
    step_ropes,
    straight_rope,
)

ACTION = {"edge": 4, "dx": 0.04, "dy": 0.05, "dtheta": 0.6}
PARAMS = np.array([[6.0, 0.8, 0.3, 0.05]])  # a stiff rope: it straightens when let go


def _links(x: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(x, axis=0), axis=1)


def test_the_apart_integrator_is_the_models_on_its_own_rope():
    """With 16 nodes and no friction the apart integrator is models.simulator, step for step
    (so the differences below are the configuration's, not a second integrator's)."""
    cfg = RopeConfig(dt=0.01)
    x = torch.as_tensor(straight_rope(0.3, cfg)[None])
    motion = torch.tensor([[ACTION["dx"], ACTION["dy"], ACTION["dtheta"]]], dtype=torch.float64)
    p = torch.as_tensor(PARAMS)
    ref = simulate(x, torch.tensor([ACTION["edge"]]), motion, p, dt=0.01)
    mine = _simulate_apart(x, torch.tensor([ACTION["edge"]]), motion, p, cfg)
    assert torch.allclose(mine, ref, atol=1e-9)


def test_discretisation_and_friction_move_the_rope_differently_from_the_model():
    mirror = step_ropes(straight_rope(0.3, MIRROR)[None], [ACTION], PARAMS, MIRROR)[0]
    out = {}
    for cfg in (RopeConfig(dt=0.01, nodes_per_link=2), RopeConfig(dt=0.01, friction=0.5)):
        x = step_ropes(straight_rope(0.3, cfg)[None], [ACTION], PARAMS, cfg)[0]
        assert x.shape == (cfg.n_nodes, 2)
        assert np.allclose(_links(x), 0.3 / (cfg.n_nodes - 1), rtol=1e-3)  # inextensible
        out[cfg.nodes_per_link] = x[:: cfg.nodes_per_link]
        assert np.linalg.norm(out[cfg.nodes_per_link] - mirror, axis=1).mean() > 5e-4, cfg
    # friction holds a stiff rope's bend against its straightening after the release
    bend = {k: float((bending_angles(torch.as_tensor(v[None])) ** 2).sum()) for k, v in
            {"none": mirror, "friction": out[1]}.items()}  # fmt: skip
    assert bend["friction"] > 1.1 * bend["none"], bend


def test_the_cell_sees_the_rope_through_a_rendered_mask():
    rope = SimulatedRope(0.3, 0.05, 8.0, 0.3, config=APART, centre=(0.45, 0.0))
    mask = render_mask(rope.rope, rope.camera)
    assert mask.shape == (480, 640) and 0.003 * mask.size < mask.sum() < 0.02 * mask.size
    seen = rope.observe()
    err = np.linalg.norm(seen - rope.state, axis=1)
    assert 1e-4 < err.mean() < 0.006, err  # a perception's error, not zero, not noise-free
    assert np.linalg.norm(seen[0] - rope.state[0]) < 0.01  # node 0 kept
    # turned half round by two actions: node 0 is still the rope's node 0
    rope.config = RopeConfig(dt=0.01, perception="mask")
    for _ in range(2):
        seen = rope.execute({"edge": 7, "dx": 0.0, "dy": 0.0, "dtheta": 0.7})
    assert np.linalg.norm(seen[0] - rope.state[0]) < 0.02
    assert camera_above((0.45, 0.0))["T_robot_camera"][2, 3] == pytest.approx(1.0)


def test_the_default_rope_is_the_models_own_with_noise():
    rope = SimulatedRope(0.3, 0.05, 8.0, 0.3, seed=0, noise=0.0)
    assert rope.config.mirror and rope.config.perception == "noise"
    assert np.array_equal(rope.observe(), rope.state)
    assert not APART.mirror
    with pytest.raises(ValueError, match="perception"):
        RopeConfig(perception="photo")
