"""Planning with the shipped neural dynamics model: folded search kernel, bounds, lookahead,
kb/kd recovery from 5 noisy actions, a short closed loop on the simulated rope."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from workers.planning.actions import best_action, heuristic_starts, validate_action
from workers.planning.estimation import estimate_params, random_probe_actions, split_ratio
from workers.planning.experiment import run_experiment
from workers.planning.fastsearch import NeuralSearch, adam_search, project
from workers.planning.model import (
    INT8_LAYERS,
    NeuralModel,
    load_planning_model,
    with_bf16_hidden_layers,
    with_int8_hidden_layers,
)
from workers.planning.simsystem import SimulatedRope
from workers.planning.targets import target_shape


@pytest.fixture(scope="module")
def neural():
    torch.set_num_threads(1)
    model, info = load_planning_model("neural")
    assert info["kind"] == "neural"
    return model


def _bent_rope(length=0.40, kd=8.0, kb=0.1, seed=0):
    rope = SimulatedRope(length, 0.05, kd, kb, seed=seed, noise=0.001)
    rope.execute({"edge": 3, "dx": 0.04, "dy": 0.06, "dtheta": 0.5})
    return rope


def test_folded_kernel_matches_network(neural):
    ks = NeuralSearch(neural.net)
    assert ks.check()
    assert neural.search_kernel() is not None
    rope = _bent_rope()
    B = 15
    x = torch.as_tensor(rope.state, dtype=torch.float32)[None].expand(B, 16, 2)
    edge = torch.arange(B)
    par = torch.tensor([[8.0, 0.1, 0.4, 0.05]]).expand(B, 4)
    tgt = torch.as_tensor(
        target_shape("S", 0.4, centre=tuple(rope.state.mean(0))), dtype=torch.float32
    )[None].expand(B, 16, 2)
    g = torch.Generator().manual_seed(0)
    mot = (torch.rand(B, 3, generator=g) * 2 - 1) * torch.tensor([0.07, 0.07, 0.7])
    ctx = ks.prepare(x, edge, par, tgt)
    err, grad = ks.loss_grad(ctx, mot)
    m = mot.clone().requires_grad_(True)
    ref = (neural(x, edge, m, par) - tgt).norm(dim=-1).mean(-1)
    ref.sum().backward()
    assert torch.allclose(err, ref.detach(), atol=1e-5)
    assert torch.allclose(grad, m.grad, atol=1e-4, rtol=1e-3)
    # the broken fold is detected (a test that can fail)
    ks.W2 = ks.W2 * 1.1
    assert not ks.check()


def _random_calls(seed, sizes=(1, 7, 300)):
    g = torch.Generator().manual_seed(seed)
    for b in sizes:
        shape = torch.cumsum(torch.rand(b, 16, 2, generator=g) * 0.03, 1)
        edge = torch.randint(0, 15, (b,), generator=g)
        motion = (torch.rand(b, 3, generator=g) * 2 - 1) * torch.tensor([0.1, 0.1, 0.7])
        par = torch.tensor([[8.0, 0.1, 0.4, 0.05]]).expand(b, 4)
        yield shape, edge, motion, par


def test_forward_only_calls_run_a_frozen_trace_with_the_same_outputs(neural):
    """Calls that need no gradient run a frozen TorchScript trace of the network (traced at
    batch 4): in float32 the module's outputs to the bit at other batch sizes and on grasps on
    either half (the canonical frame flips the node order there); a gradient wanted through the
    inputs uses the module itself; bad shapes are still refused."""
    fp32 = NeuralModel(neural.net, neural.manifest, dtype="float32")
    assert fp32.precision == "float32"
    for shape, edge, motion, par in _random_calls(3):
        with torch.no_grad():
            got = fp32(shape, edge, motion, par)
            want = fp32.net(shape, edge, motion, par)
        assert torch.equal(got, want)
    assert isinstance(fp32._frozen, torch.jit.ScriptModule)
    m = motion.clone().requires_grad_(True)
    out = fp32(shape, edge, m, par)
    assert out.requires_grad
    out.sum().backward()
    assert m.grad is not None and torch.isfinite(m.grad).all()
    with pytest.raises(ValueError, match="motion"):
        fp32(shape, edge, motion[:, :2], par)
    with pytest.raises(ValueError, match="shape must be"):
        fp32(shape[:, :8], edge, motion, par)


def _check_near_the_module(model, *, max_m, mean_m):
    """Calls without a gradient: float32 out, every node within max_m m of the float32
    module's, mean_m m on average, and not its outputs to the bit (it does run in the other
    precision). -> the last call's inputs."""
    dev = []
    for shape, edge, motion, par in _random_calls(5):
        with torch.no_grad():
            got = model(shape, edge, motion, par)
            want = model.net(shape, edge, motion, par)
        assert got.dtype == torch.float32 and got.shape == want.shape
        d = (got - want).norm(dim=-1)
        assert float(d.max()) < max_m
        dev.append(d.flatten())
        assert not torch.equal(got, want)
    assert float(torch.cat(dev).mean()) < mean_m
    return shape, edge, motion, par


def test_int8_forward_only_calls_stay_near_float32_do_not_depend_on_the_batch(neural):
    """dtype="int8" (auto's choice on x86 CPUs without native bfloat16): calls without a
    gradient multiply four hidden layers in int8 with the manifest's calibrated input ranges,
    within a few millimetres of the float32 module per node (0.35 mm on average here, 1.6 mm
    at most); a sample's prediction is the same alone as in any batch; a call with a gradient
    is the float32 module's, to the bit; the module itself is not touched."""
    from workers.hardware import cpu_has_int8_linear

    if not cpu_has_int8_linear():
        pytest.skip("no x86 int8 engine on this CPU")
    q8 = NeuralModel(neural.net, neural.manifest, dtype="int8")
    shape, edge, motion, par = _check_near_the_module(q8, max_m=4e-3, mean_m=6e-4)
    assert isinstance(q8._frozen, torch.jit.ScriptModule) and q8.precision == "int8"
    with torch.no_grad():
        batch = q8(shape, edge, motion, par)
        for i in (0, 17, 299):
            alone = q8(shape[i : i + 1], edge[i : i + 1], motion[i : i + 1], par[i : i + 1])
            assert float((alone[0] - batch[i]).abs().max()) < 1e-6
    m = motion.clone().requires_grad_(True)
    out = q8(shape, edge, m, par)
    assert out.requires_grad
    assert torch.equal(out.detach(), q8.net(shape, edge, motion, par))
    # the calibrated layers, in a copy; the module keeps its float32 Linear layers
    ranges = neural.manifest["int8"]["layers"]
    assert set(ranges) == set(INT8_LAYERS)
    quant = with_int8_hidden_layers(q8.net, ranges)
    fixed = {n for n, mod in quant.named_modules() if type(mod).__name__ == "_FixedRangeInt8Linear"}
    assert fixed == set(INT8_LAYERS)
    assert sum(isinstance(mod, torch.nn.Linear) for mod in q8.net.modules()) == 10
    with pytest.raises(ValueError, match="no Linear layers"):
        with_int8_hidden_layers(q8.net, {"no_such_block.0": [0.0, 1.0]})
    # weights without the calibration: int8 refused, auto never picks it
    bare = {k: v for k, v in neural.manifest.items() if k != "int8"}
    with pytest.raises(ValueError, match="int8 calibration"):
        NeuralModel(neural.net, bare, dtype="int8")
    assert NeuralModel(neural.net, bare).precision in ("float32", "bfloat16")
    # so the best action's prediction, made in the search's batch, is what a call alone makes
    rope = _bent_rope(0.44)
    obs = rope.observe()
    tgt = target_shape("S", 0.44, centre=tuple(rope.state.mean(0)))
    r = best_action(obs, tgt, rope.params, model=q8, steps=5)
    a = r.action
    with torch.no_grad():
        alone = q8(
            torch.as_tensor(obs, dtype=torch.float32)[None],
            torch.tensor([a["edge"]]),
            torch.tensor([[a["dx"], a["dy"], a["dtheta"]]]),
            torch.as_tensor(rope.params, dtype=torch.float32)[None],
        )[0]
    assert np.allclose(alone.numpy(), r.predicted, atol=1e-6)


def test_dynamics_precision_choices(monkeypatch):
    """auto: bfloat16 where the CPU has it natively, else int8 where torch's x86 int8 engine
    runs and the weights have an int8 calibration, else float32; an explicit choice is kept;
    anything else, or int8 without the calibration, is refused."""
    from workers import hardware

    for dt in ("float32", "bfloat16", "int8"):
        assert hardware.dynamics_precision(dt) == dt
    with pytest.raises(ValueError, match="dtype"):
        hardware.dynamics_precision("float16")
    with pytest.raises(ValueError, match="calibration"):
        hardware.dynamics_precision("int8", int8_calibrated=False)
    for bf16_cpu, int8_cpu, calibrated, want in (
        (True, True, True, "bfloat16"),
        (False, True, True, "int8"),
        (False, True, False, "float32"),
        (False, False, True, "float32"),
    ):
        monkeypatch.setattr(hardware, "cpu_has_native_bf16", lambda v=bf16_cpu: v)
        monkeypatch.setattr(hardware, "cpu_has_int8_linear", lambda v=int8_cpu: v)
        assert hardware.dynamics_precision("auto", int8_calibrated=calibrated) == want


def test_bfloat16_forward_only_calls_stay_near_float32_and_gradients_stay_float32(neural):
    """dtype="bfloat16" (auto's choice on CPUs with native bfloat16; emulated elsewhere, so
    this runs on any CPU): calls without a gradient multiply the hidden layers in bfloat16,
    within a millimetre of the float32 module per node (0.08 mm on average over held-out
    samples); a call with a gradient is the float32 module's, to the bit; the output layer
    and the module itself are not touched; a bad dtype is refused."""
    bf = NeuralModel(neural.net, neural.manifest, dtype="bfloat16")
    shape, edge, motion, par = _check_near_the_module(bf, max_m=1e-3, mean_m=3e-4)
    assert isinstance(bf._frozen, torch.jit.ScriptModule)
    assert all(p.dtype == torch.float32 for p in bf.net.parameters())
    m = motion.clone().requires_grad_(True)
    out = bf(shape, edge, m, par)
    assert out.requires_grad
    assert torch.equal(out.detach(), bf.net(shape, edge, motion, par))
    # every Linear but the output layer is replaced, in a copy
    half = with_bf16_hidden_layers(bf.net)
    kinds = [type(mod).__name__ for _, mod in half.named_modules()]
    assert kinds.count("_Bf16Linear") == 9 and kinds.count("Linear") == 1
    assert sum(isinstance(mod, torch.nn.Linear) for mod in bf.net.modules()) == 10
    with pytest.raises(ValueError, match="dtype"):
        NeuralModel(neural.net, dtype="float16")
    with pytest.raises(ValueError, match="dtype"):
        load_planning_model("auto", dtype="half")
    assert load_planning_model("neural", dtype="float32")[0].precision == "float32"


def test_projected_adam_stays_valid_and_improves(neural):
    ks = neural.search_kernel()
    rope = _bent_rope()
    tgt = target_shape("U", 0.4, centre=tuple(rope.state.mean(0)))
    sh = torch.as_tensor(rope.state, dtype=torch.float32)
    B = 15 * 3
    edge = torch.arange(15).repeat_interleave(3)
    ctx = ks.prepare(
        sh[None].expand(B, 16, 2),
        edge,
        torch.tensor([[8.0, 0.1, 0.4, 0.05]]).expand(B, 4),
        torch.as_tensor(tgt, dtype=torch.float32)[None].expand(B, 16, 2),
    )
    u0 = project(torch.randn(B, 3, generator=torch.Generator().manual_seed(0)) * 2)
    e0 = ks.error(ctx, ks.output(ctx, u0 * torch.tensor([0.1, 0.1, np.pi / 4]))[0])
    mot, e = adam_search(ks, ctx, u0, steps=30, lr=0.15, group=3)
    assert mot[:, :2].norm(dim=1).max() <= 0.1 + 1e-6
    assert mot[:, 2].abs().max() <= np.pi / 4 + 1e-6
    assert torch.all(e <= e0 + 1e-7) and e.mean() < 0.95 * e0.mean()


def test_heuristic_starts_are_valid_and_point_at_the_target():
    s = torch.zeros(2, 16, 2, dtype=torch.float64)
    s[..., 0] = torch.linspace(0, 0.3, 16)
    tgt = s[0] + torch.tensor([0.02, 0.03], dtype=torch.float64)
    u = heuristic_starts(s, tgt, 5, torch.Generator().manual_seed(0))
    assert u.shape == (2 * 15 * 5, 3)
    assert u[:, :2].norm(dim=1).max() <= 0.1 and u[:, 2].abs().max() <= np.pi / 4
    assert torch.allclose(u[0], torch.tensor([0.02, 0.03, 0.0], dtype=torch.float64))


@pytest.mark.parametrize("horizon", [1, 2])
def test_best_action_neural_bounds_and_horizon(neural, horizon):
    rope = _bent_rope(0.44)
    obs = rope.observe()
    tgt = target_shape("S", 0.44, centre=tuple(rope.state.mean(0)))
    r = best_action(obs, tgt, rope.params, model=neural, horizon=horizon, steps=25)
    validate_action(r.action)
    assert len(r.candidates) == 15
    for c in r.candidates:
        validate_action({k: c[k] for k in ("edge", "dx", "dy", "dtheta")})
    assert r.horizon == horizon and r.predicted.shape == (16, 2)
    # the reported prediction is the network's for the chosen action
    a = r.action
    pred = (
        neural(
            torch.as_tensor(obs, dtype=torch.float32)[None],
            torch.tensor([a["edge"]]),
            torch.tensor([[a["dx"], a["dy"], a["dtheta"]]]),
            torch.as_tensor(rope.params, dtype=torch.float32)[None],
        )[0]
        .detach()
        .numpy()
    )
    assert np.allclose(pred, r.predicted, atol=1e-5)
    err_now = np.linalg.norm(obs - tgt, axis=1).mean()
    assert r.predicted_error < err_now
    if horizon == 2:
        assert r.sequence_error <= r.predicted_error + 1e-9
        assert r.sequence_error < 0.9 * err_now


def test_estimation_recovers_ratio_with_neural_model(neural):
    rng = np.random.default_rng(11)
    errs = {"grid": [], "gradient": []}
    for _ in range(4):
        kd, kb, length = rng.uniform(1, 30), rng.uniform(0.05, 1.5), rng.uniform(0.3, 0.45)
        rope = SimulatedRope(length, 0.05, kd, kb, seed=int(rng.integers(1000)), noise=0.001)
        obs = []
        for a in random_probe_actions(5, rng):
            before = rope.observe()
            after = rope.execute(a)
            obs.append((before, a["edge"], np.array([a["dx"], a["dy"], a["dtheta"]]), after))
        for method in errs:
            est = estimate_params(obs, length=length, mass=0.05, model=neural, method=method)
            assert est.method == method
            kd_exact, kb_exact = split_ratio(kb / kd)  # what an exact ratio would give
            assert est.kd == pytest.approx(kd_exact, rel=0.35), (method, est, kd, kb)
            assert est.kb == pytest.approx(kb_exact, rel=0.35), (method, est, kd, kb)
            assert est.ratio == pytest.approx(est.kb / est.kd, rel=1e-6) or not (
                0.05 / 30 <= est.ratio <= 1.5
            )
            assert est.ratio_uncertainty > 0
            errs[method].append(abs(est.ratio / (kb / kd) - 1))
    for method, e in errs.items():
        assert np.median(e) < 0.10, (method, e)


def test_short_closed_loop_reduces_error(neural):
    res = run_experiment(
        lengths=(0.44,), shapes="U", steps=4, param_sets=("estimated",), model=neural, seed=1
    )
    run = res["runs"][0]
    assert len(run["errors"]) == 5
    assert run["errors"][-1] < 0.6 * run["errors"][0], run["errors"]
    assert abs(res["ropes"][0]["ratio_rel_error"]) < 0.25
    for a in run["actions"]:
        if a is not None:
            validate_action(a)
