import math

import pytest
import torch

from models.checkpoints import file_sha256
from models.dynamics import (
    DEFAULT_WEIGHTS,
    DynamicsConfig,
    build_dynamics,
    load_dynamics,
    save_checkpoint,
)

torch.set_num_threads(1)
TINY = DynamicsConfig(hidden=32, param_hidden=16, pred_layers=2)


def _batch(b: int = 5, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    shape = torch.cumsum(0.02 * torch.randn(b, 16, 2, generator=g), dim=1)
    shape[..., 0] += torch.linspace(0, 0.3, 16)
    edge = torch.randint(0, 15, (b,), generator=g)
    motion = torch.cat(
        [0.05 * torch.randn(b, 2, generator=g), 0.5 * torch.rand(b, 1, generator=g) - 0.25], 1
    )
    params = torch.tensor([[10.0, 0.5, 0.3, 0.05]]).repeat(b, 1) * (
        0.5 + torch.rand(b, 4, generator=g)
    )
    return shape, edge, motion, params


def _net(seed: int = 0):
    torch.manual_seed(seed)
    return build_dynamics(TINY)


def test_output_shape():
    net = _net()
    out = net(*_batch())
    assert out.shape == (5, 16, 2)
    assert torch.isfinite(out).all()


def test_translation_and_rotation_invariance():
    net = _net()
    shape, edge, motion, params = _batch()
    th = 1.1
    rot = torch.tensor([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    t = torch.tensor([0.4, -0.7])
    motion2 = motion.clone()
    motion2[:, :2] = motion[:, :2] @ rot.T
    out = net(shape, edge, motion, params)
    out2 = net(shape @ rot.T + t, edge, motion2, params)
    torch.testing.assert_close(out2, out @ rot.T + t, atol=2e-5, rtol=0)


def test_reversing_node_order_is_consistent():
    net = _net()
    shape, edge, motion, params = _batch()
    out = net(shape, edge, motion, params)
    out_rev = net(shape.flip(1), 14 - edge, motion, params)
    torch.testing.assert_close(out_rev.flip(1), out, atol=2e-5, rtol=0)


def test_gradients_flow_to_params_and_motion():
    net = _net()
    shape, edge, motion, params = _batch()
    motion.requires_grad_(True)
    params.requires_grad_(True)
    net(shape, edge, motion, params).square().sum().backward()
    assert motion.grad is not None and motion.grad.abs().sum() > 0
    assert params.grad[:, :2].abs().sum() > 0  # kd and kb


def test_save_load_round_trip(tmp_path):
    net = _net()
    path = tmp_path / "dyn.pt"
    manifest = save_checkpoint(path, net, {"note": "tiny"})
    assert manifest["weights_sha256"] == file_sha256(path)
    net2, m2 = load_dynamics(path)
    assert m2["note"] == "tiny" and m2["weights_sha256"] == manifest["weights_sha256"]
    batch = _batch()
    torch.testing.assert_close(net2(*batch), net.eval()(*batch))


def test_rejects_bad_shape():
    with pytest.raises(ValueError, match="shape"):
        _net()(
            torch.zeros(2, 5, 2),
            torch.zeros(2, dtype=torch.long),
            torch.zeros(2, 3),
            torch.ones(2, 4),
        )


@pytest.mark.usefixtures("shipped_weights")
def test_shipped_weights_match_manifest():
    net, manifest = load_dynamics()
    assert manifest["weights_sha256"] == file_sha256(DEFAULT_WEIGHTS)
    assert manifest["metrics"]["val_mean_mm"] > 0
    out = net(*_batch(3))
    assert out.shape == (3, 16, 2)


@pytest.mark.usefixtures("shipped_weights")
def test_shipped_weights_track_the_simulator():
    from workers.synth.dlo_data import generate_samples

    net, _ = load_dynamics()
    d = generate_samples(32, seed=4242, batch=32)
    inputs = [torch.as_tensor(d[k]) for k in ("init", "edge", "motion", "params")]
    with torch.no_grad():
        pred = net(*inputs)
    err = (pred - torch.as_tensor(d["final"])).norm(dim=-1).mean(-1)
    moved = (torch.as_tensor(d["final"]) - inputs[0]).norm(dim=-1).mean(-1)
    assert err.mean().item() < 2e-3
    assert err.mean().item() < 0.2 * moved.mean().item()


def test_load_rejects_weights_the_manifest_does_not_name(tmp_path):
    path = tmp_path / "dyn.pt"
    save_checkpoint(path, _net())
    save_checkpoint(tmp_path / "other.pt", build_dynamics(DynamicsConfig(hidden=16)))
    path.write_bytes((tmp_path / "other.pt").read_bytes())
    with pytest.raises(ValueError, match="sha256"):
        load_dynamics(path)
