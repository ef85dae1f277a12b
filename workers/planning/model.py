"""The `Model` protocol the planners code to, and the models that plug into it.

A model is any callable `(shape (B,16,2) m, edge (B,) long, motion (B,3) [dx,dy,dtheta],
params (B,4) [kd,kb,length,mass]) -> final shape (B,16,2) m`. Differentiable models (the neural
dynamics network, the surrogate below) let the planners follow gradients; a model whose output
carries no gradient (the analytical simulator) gets derivative-free search instead.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from models.shapes import N_NODES
from workers.hardware import dynamics_precision


@runtime_checkable
class Model(Protocol):
    """(shape (B,16,2), edge (B,), motion (B,3), params (B,4)) -> (B,16,2) final shape, m."""

    def __call__(
        self, shape: torch.Tensor, edge: torch.Tensor, motion: torch.Tensor, params: torch.Tensor
    ) -> torch.Tensor: ...


def is_differentiable(model: Model) -> bool:
    """True when the model's output carries a gradient w.r.t. motion and params."""
    flag = getattr(model, "differentiable", None)
    if flag is not None:
        return bool(flag)
    shape = torch.zeros(1, N_NODES, 2)
    shape[0, :, 0] = torch.linspace(0, 0.3, N_NODES)
    motion = torch.tensor([[0.02, 0.01, 0.1]], requires_grad=True)
    params = torch.tensor([[10.0, 0.5, 0.3, 0.05]], requires_grad=True)
    try:
        out = model(shape, torch.tensor([7]), motion, params)
    except Exception:  # noqa: BLE001 - a model that cannot take grads is simply not differentiable
        return False
    return bool(getattr(out, "requires_grad", False))


class SimulatorModel:
    """The analytical simulator (models.simulator.simulate) as a Model; no gradients."""

    differentiable = False

    def __init__(self, *, dt: float | None = None) -> None:
        """Wrap models.simulator.simulate with an optional step dt s."""
        from models.simulator import simulate

        self._simulate = simulate
        self.dt = dt

    def __call__(self, shape, edge, motion, params):  # noqa: D102 - see Model
        dtype = shape.dtype
        out = self._simulate(
            shape.detach().to(torch.float64),
            edge.long(),
            motion.detach().to(torch.float64),
            params.detach().to(torch.float64),
            dt=self.dt,
        )
        return out.to(dtype)


class _Bf16Linear(torch.nn.Module):
    """A Linear layer that multiplies in bfloat16 (inputs and weights rounded to it; oneDNN sums
    the products in float32) and returns float32, its bias added in float32."""

    def __init__(self, lin: torch.nn.Linear) -> None:
        super().__init__()
        self.register_buffer("weight", lin.weight.detach().to(torch.bfloat16))
        bias = None if lin.bias is None else lin.bias.detach().float().clone()
        self.bias = None if bias is None else torch.nn.Parameter(bias, requires_grad=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # noqa: D102
        y = torch.nn.functional.linear(x.to(torch.bfloat16), self.weight).float()
        return y if self.bias is None else y + self.bias


def with_bf16_hidden_layers(net: torch.nn.Module) -> torch.nn.Module:
    """A copy of `net` whose Linear layers, all but the last (the output's), multiply in
    bfloat16 (`_Bf16Linear`); everything else (the canonical frame, the output layer, the
    residual on the initial shape) stays in the network's float32."""
    import copy

    out = copy.deepcopy(net)
    linears = [name for name, m in out.named_modules() if isinstance(m, torch.nn.Linear)]
    for name in linears[:-1]:
        parent_name, _, child = name.rpartition(".")
        parent = out.get_submodule(parent_name) if parent_name else out
        setattr(parent, child, _Bf16Linear(getattr(parent, child)))
    return out.eval()


# The dynamics network's Linear layers that int8 costs least (each alone in int8, the held-out
# error from 0.5815 mm: shape_block.2 0.583, param_block.2 0.584, action_block.2 0.608, fuse.0
# 0.621; the layers on the network's inputs and the prediction block's cost more:
# action_block.0 1.11, pred_block.0 0.79, shape_block.0 0.67). Together they hold 64 % of its
# multiplications. Their inputs are ReLU outputs: a range [0, hi] calibrates each.
INT8_LAYERS = ("shape_block.2", "action_block.2", "param_block.2", "fuse.0")


class _FixedRangeInt8Linear(torch.nn.Module):
    """A Linear layer in int8 (torch's dynamic quantization: weights per output channel, sums in
    int32, outputs in float32) whose activations always get one calibrated scale: the inputs are
    clamped to [lo, hi] and one row holding lo and hi is appended, so the range torch measures
    per call is always [lo, hi]. A sample's output then does not depend on its batch."""

    def __init__(self, quantized: torch.nn.Module, lo: float, hi: float) -> None:
        super().__init__()
        self.quantized = quantized
        self.lo, self.hi = float(lo), float(hi)
        anchor = torch.full((1, quantized.in_features), self.hi)
        anchor[0, 0] = self.lo
        self.register_buffer("anchor", anchor)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # noqa: D102
        x = x.clamp(self.lo, self.hi)
        return self.quantized(torch.cat([x, self.anchor]))[:-1]


def int8_input_ranges(
    net: torch.nn.Module, inputs: tuple, layers: tuple[str, ...] = INT8_LAYERS
) -> dict[str, tuple[float, float]]:
    """The float32 network's input range (min, max) at each of `layers` over one call on
    `inputs` (the calibration of `with_int8_hidden_layers`)."""
    seen: dict[str, tuple[float, float]] = {}
    hooks = []
    for name, mod in net.named_modules():
        if name in layers:

            def record(_mod, args, _out, name=name) -> None:
                seen[name] = (float(args[0].min()), float(args[0].max()))

            hooks.append(mod.register_forward_hook(record))
    try:
        with torch.no_grad():
            net(*inputs)
    finally:
        for h in hooks:
            h.remove()
    missing = [n for n in layers if n not in seen]
    if missing:
        raise ValueError(f"layers: {missing} are not layers of this network")
    return seen


def with_int8_hidden_layers(
    net: torch.nn.Module, ranges: dict[str, list[float] | tuple[float, float]]
) -> torch.nn.Module:
    """A copy of `net` whose Linear layers named in `ranges` multiply in int8, each with its
    calibrated input range [lo, hi] (`_FixedRangeInt8Linear`; the manifest's "int8" section,
    `workers.training.calibrate_dynamics_int8`); everything else stays in the network's
    float32. ValueError where a name is no Linear layer of it (another architecture)."""
    import copy
    import warnings

    linears = {n for n, m in net.named_modules() if isinstance(m, torch.nn.Linear)}
    unknown = [n for n in ranges if n not in linears]
    if unknown or not ranges:
        raise ValueError(f"ranges: {unknown or 'none'} are no Linear layers of this network")
    qconfig = torch.ao.quantization.per_channel_dynamic_qconfig
    with warnings.catch_warnings():  # (torch 2.13 marks eager quantization deprecated; pinned)
        warnings.simplefilter("ignore")
        out = torch.ao.quantization.quantize_dynamic(
            copy.deepcopy(net).eval(), {n: qconfig for n in ranges}, dtype=torch.qint8
        )
    for name, (lo, hi) in ranges.items():
        parent_name, _, child = name.rpartition(".")
        parent = out.get_submodule(parent_name) if parent_name else out
        setattr(parent, child, _FixedRangeInt8Linear(getattr(parent, child), lo, hi))
    return out.eval()


class NeuralModel:
    """The shipped dynamics network (models.dynamics.load_dynamics) as a Model.

    dtype ("auto", "float32", "bfloat16", "int8"; `workers.hardware.dynamics_precision`): the
    precision of calls that need no gradient (`precision`). bfloat16 (auto: where the CPU has it
    natively) multiplies the hidden layers in bfloat16 (`with_bf16_hidden_layers`; its speed and
    error: docs/MEASUREMENTS.md). int8 (auto:
    elsewhere, where torch's x86 int8 engine runs and the manifest has an int8 calibration)
    multiplies four hidden layers in int8 with calibrated activation ranges
    (`with_int8_hidden_layers`; the same output whatever the batch): figures in the manifest's
    "int8" section. Calls with a gradient (the planners' descent, the estimation's) always run
    the float32 module."""

    differentiable = True

    def __init__(
        self, net: torch.nn.Module, manifest: dict | None = None, *, dtype: str = "auto"
    ) -> None:
        """Wrap a loaded dynamics network and its manifest; dtype: see the class."""
        self.manifest = manifest or {}
        self.int8_ranges = (self.manifest.get("int8") or {}).get("layers")
        self.precision = dynamics_precision(dtype, int8_calibrated=bool(self.int8_ranges))
        self.net = net.eval()
        for p in self.net.parameters():
            p.requires_grad_(False)

    def __call__(self, shape, edge, motion, params):  # noqa: D102 - see Model
        dtype = next(self.net.parameters()).dtype
        args = (shape.to(dtype), edge.long(), motion.to(dtype), params.to(dtype))
        if torch.is_grad_enabled() and any(a.requires_grad for a in args):
            return self.net(*args)  # a gradient through the network: the module itself
        run = self._forward_only()
        if not isinstance(run, torch.jit.ScriptModule):
            return run(*args)  # (a module checks its inputs itself)
        self.net.check_inputs(*args)
        with torch.jit.optimized_execution(False):
            return run(*args)

    def _forward_only(self):
        """The network for calls that need no gradient: a frozen TorchScript trace of it (its
        modules' Python dispatch gone: 6-13 % faster a batch of 1024 on an AMX Xeon; in float32
        the same outputs to the bit, tested), its hidden layers in bfloat16 or int8 where
        `precision` says so, made on first use; the module itself (in float32, `precision`
        then says so) where it cannot be traced or quantized (another architecture, a torch
        without TorchScript)."""
        if getattr(self, "_frozen", None) is None:
            self._frozen = self.net
            if hasattr(self.net, "check_inputs"):
                import warnings

                n = int(getattr(self.net, "n_nodes", N_NODES))
                dtype = next(self.net.parameters()).dtype
                example = (
                    torch.zeros((4, n, 2), dtype=dtype).add_(torch.linspace(0, 0.3, n)[:, None]),
                    torch.zeros(4, dtype=torch.long),
                    torch.zeros((4, 3), dtype=dtype),
                    torch.tensor([[5.0, 0.5, 0.3, 0.05]] * 4, dtype=dtype),
                )
                try:
                    base = {
                        "bfloat16": with_bf16_hidden_layers,
                        "int8": lambda net: with_int8_hidden_layers(net, self.int8_ranges),
                    }.get(self.precision, lambda net: net)(self.net)
                    # torch 2.13 marks torch.jit.trace deprecated (torch is pinned)
                    with warnings.catch_warnings(), torch.no_grad():
                        warnings.simplefilter("ignore")
                        traced = torch.jit.trace(base, example, check_trace=False)
                        self._frozen = torch.jit.freeze(traced.eval())
                except Exception:  # noqa: BLE001 - pragma: no cover - the module then
                    self._frozen = self.net
                    self.precision = "float32"
        return self._frozen

    def __getstate__(self) -> dict:
        """Picklable: everything but the frozen trace (made again on first use)."""
        state = dict(self.__dict__)
        state.pop("_frozen", None)
        return state

    def search_kernel(self):
        """The network folded for motion search (workers.planning.fastsearch.NeuralSearch), or None
        when the folded form does not reproduce this network (the planner then uses autograd)."""
        if not hasattr(self, "_kernel"):
            from workers.planning.fastsearch import NeuralSearch

            try:
                k = NeuralSearch(self.net)
                self._kernel = k if k.check() else None
            except (ValueError, AttributeError, TypeError, IndexError, RuntimeError):
                self._kernel = None
        return self._kernel


class SurrogateModel:
    """A cheap differentiable stand-in (position-based rope): for tests and for planning without
    shipped weights. Not physics-accurate; it depends on params only through kb/kd like the rope.
    """

    differentiable = True

    def __init__(self, *, substeps: int = 12, settle: int = 6, length_iters: int = 2) -> None:
        """Substeps of the motion phase, relaxation steps of the settle phase, length passes."""
        self.substeps, self.settle, self.length_iters = substeps, settle, length_iters

    def _lengths(self, x: torch.Tensor, l0: torch.Tensor) -> torch.Tensor:
        """Jacobi passes pulling every link toward its rest length l0 (B,) m."""
        for _ in range(self.length_iters):
            d = x[:, 1:] - x[:, :-1]
            n = d.norm(dim=-1, keepdim=True).clamp_min(1e-9)
            corr = 0.5 * (n - l0[:, None, None]) * d / n
            x = (
                x
                + torch.nn.functional.pad(corr, (0, 0, 0, 1))
                - torch.nn.functional.pad(corr, (0, 0, 1, 0))
            )
        return x

    def __call__(self, shape, edge, motion, params):  # noqa: D102 - see Model
        x = shape
        B = x.shape[0]
        edge = edge.long()
        ratio = params[:, 1] / params[:, 0]
        # smoothing gain per step: stiffer (larger kb/kd) ropes relax faster
        alpha = (0.45 * ratio / (ratio + 0.02))[:, None, None]
        l0 = params[:, 2] / (N_NODES - 1)
        ar = torch.arange(B, device=x.device)
        p0, p1 = x[ar, edge], x[ar, edge + 1]
        mid = 0.5 * (p0 + p1)
        rel = torch.stack([p0 - mid, p1 - mid], dim=1)
        node = torch.arange(N_NODES, device=x.device)[None]
        held_mask = ((node == edge[:, None]) | (node == edge[:, None] + 1))[..., None]
        for k in range(self.substeps + self.settle):
            if k < self.substeps:
                s = (k + 1) / self.substeps
                th = s * motion[:, 2]
                c, sn = torch.cos(th), torch.sin(th)
                r = torch.stack(
                    [
                        c[:, None] * rel[..., 0] - sn[:, None] * rel[..., 1],
                        sn[:, None] * rel[..., 0] + c[:, None] * rel[..., 1],
                    ],
                    dim=-1,
                )
                tgt = mid[:, None] + s * motion[:, None, :2] + r
            lap = torch.nn.functional.pad(0.5 * (x[:, :-2] + x[:, 2:]) - x[:, 1:-1], (0, 0, 1, 1))
            x = self._lengths(x + alpha * lap, l0)
            if k < self.substeps:
                pinned = torch.zeros_like(x)
                pinned[ar, edge] = tgt[:, 0]
                pinned[ar, edge + 1] = tgt[:, 1]
                x = torch.where(held_mask, pinned, x)
        return x


def load_planning_model(kind: str = "auto", *, dtype: str = "auto") -> tuple[Model, dict]:
    """kind "neural" | "simulator" | "surrogate" | "auto" (neural if its weights load, else the
    simulator) -> (model, info dict with "kind" and the manifest when neural). dtype: the
    neural model's precision without gradients (`NeuralModel`)."""
    if kind not in ("auto", "neural", "simulator", "surrogate"):
        raise ValueError(f"kind: unknown model kind {kind!r}")
    dynamics_precision(dtype)  # a bad dtype is refused, never a fall-back to the simulator
    if kind in ("auto", "neural"):
        try:
            from models.dynamics import load_dynamics

            net, manifest = load_dynamics()
        except Exception as exc:  # noqa: BLE001 - fall back when no weights are shipped
            if kind == "neural":
                raise
            return SimulatorModel(), {"kind": "simulator", "neural_error": repr(exc)}
        model = NeuralModel(net, manifest, dtype=dtype)  # (int8 without its calibration: refused)
        return model, {"kind": "neural", "manifest": manifest}
    if kind == "simulator":
        return SimulatorModel(), {"kind": "simulator"}
    return SurrogateModel(), {"kind": "surrogate"}
