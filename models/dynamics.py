"""Neural DLO dynamics model (deliverable 3.3.2): predicts the result of an action on a DLO.

Four blocks (action, physical parameters, DLO shape, prediction) work in a canonical frame of
the initial shape (models.shapes.canonical_frame): origin at the centroid, x along the principal
axis, and the node order reversed when the grasped edge lies on the second half (edge e -> 14-e),
so the prediction is invariant to translation and rotation by construction and uses the rope's
end-to-end symmetry. The action is expressed in that frame as well (displacement rotated,
dtheta unchanged, edge remapped) and, besides its raw numbers, as the displacement every node
would get if the gripper's rigid motion carried the whole rope. The parameter block (log kb/kd,
log kd, log kb, length, mass, normalised) conditions the fused shape/action features
multiplicatively, and the prediction block outputs the node displacements (residual on the
initial shape). Everything is differentiable w.r.t. params and motion (the planner descends
through it) and batched.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import nn

from models import checkpoints
from models.shapes import N_NODES, canonical_frame

SCALE = 0.1  # m: coordinates and displacements are fed to the network in decimetres
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "dynamics.pt"


@dataclass
class DynamicsConfig:
    """Sizes of the four blocks."""

    hidden: int = 256
    param_hidden: int = 128
    pred_layers: int = 3
    n_nodes: int = N_NODES
    extra: dict = field(default_factory=dict)


def _mlp(sizes: list[int], last_act: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or last_act:
            # in place: the same values (and gradients), one tensor fewer per layer (~5 % of a
            # batch-1024 forward on a 2-core Xeon)
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def normalise_params(params: torch.Tensor) -> torch.Tensor:
    """Physical parameters to network features: (B, 4) [kd, kb, length, mass] -> (B, 5)."""
    kd, kb, length, mass = params.clamp_min(1e-6).unbind(-1)
    log_ratio = torch.log(kb / kd)
    return torch.stack(
        [
            (log_ratio + 3.6) / 1.8,  # log(kb/kd) spans about [-6.4, 0.4]
            (torch.log(kd) - 1.7) / 1.0,
            (torch.log(kb) - -1.3) / 1.0,
            (length - 0.325) / 0.1,
            (mass - 0.055) / 0.026,
        ],
        dim=-1,
    )


class DynamicsNet(nn.Module):
    """shape (B,16,2) m, edge (B,), motion (B,3) [dx, dy m, dtheta], params (B,4) -> (B,16,2) m."""

    def __init__(self, config: DynamicsConfig):
        super().__init__()
        self.config = config
        n, h = config.n_nodes, config.hidden
        self.n_nodes = n
        self.shape_block = _mlp([2 * n, h, h])
        self.action_block = _mlp([(n - 1) + 3 + 2 * n + 4, h, h])
        self.param_block = _mlp([5, config.param_hidden, h], last_act=False)
        self.fuse = _mlp([2 * h, h])
        self.pred_block = _mlp([h] * config.pred_layers + [2 * n], last_act=False)

    def check_inputs(
        self, shape: torch.Tensor, edge: torch.Tensor, motion: torch.Tensor, params: torch.Tensor
    ) -> None:
        """Raise ValueError unless the inputs have `forward`'s shapes."""
        n = self.n_nodes
        if shape.ndim != 3 or shape.shape[1:] != (n, 2):
            raise ValueError(f"shape must be (B, {n}, 2), got {tuple(shape.shape)}")
        bsz = shape.shape[0]
        if edge.shape != (bsz,) or motion.shape != (bsz, 3) or params.shape != (bsz, 4):
            raise ValueError("edge (B,), motion (B, 3) and params (B, 4) must match shape (B, ...)")

    def forward(
        self, shape: torch.Tensor, edge: torch.Tensor, motion: torch.Tensor, params: torch.Tensor
    ) -> torch.Tensor:
        """Predicted final shape in the world frame: (B,16,2) m."""
        self.check_inputs(shape, edge, motion, params)
        n = self.n_nodes
        bsz = shape.shape[0]
        dtype = next(self.parameters()).dtype
        x = shape.to(dtype)
        motion = motion.to(dtype)
        params = params.to(dtype)
        edge = edge.long()
        with torch.no_grad():
            centroid, rot, flipped = canonical_frame(x.detach(), edge)
        xs = torch.where(flipped[:, None, None], x.flip(1), x)
        e = torch.where(flipped, (n - 2) - edge, edge)
        q = torch.einsum("bij,bnj->bni", rot, xs - centroid[:, None]) / SCALE  # (B, n, 2)
        d = torch.einsum("bij,bj->bi", rot, motion[:, :2]) / SCALE
        dth = motion[:, 2]
        ar = torch.arange(bsz, device=x.device)
        pa, pb = q[ar, e], q[ar, e + 1]
        mid = 0.5 * (pa + pb)
        link = pb - pa
        link = link / link.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        c, s = torch.cos(dth), torch.sin(dth)
        rel = q - mid[:, None]
        rigid = torch.stack(
            [
                (c[:, None] - 1) * rel[..., 0] - s[:, None] * rel[..., 1],
                s[:, None] * rel[..., 0] + (c[:, None] - 1) * rel[..., 1],
            ],
            -1,
        )
        rigid = rigid + d[:, None]
        onehot = torch.nn.functional.one_hot(e, n - 1).to(dtype)
        act = torch.cat(
            [onehot, d, (dth / (math.pi / 4))[:, None], rigid.reshape(bsz, -1), mid, link], dim=-1
        )
        hs = self.shape_block(q.reshape(bsz, -1))
        ha = self.action_block(act)
        hp = self.param_block(normalise_params(params))
        z = self.fuse(torch.cat([hs, ha], dim=-1)) * (1.0 + hp)
        disp = self.pred_block(z).view(bsz, n, 2) * SCALE  # canonical frame, m
        disp = torch.einsum("bji,bnj->bni", rot, disp)  # back to world axes (R^T)
        disp = torch.where(flipped[:, None, None], disp.flip(1), disp)
        return (x + disp).to(shape.dtype)


def build_dynamics(config: DynamicsConfig | None = None) -> DynamicsNet:
    """Build an untrained DynamicsNet from a config (default sizes when None)."""
    return DynamicsNet(config or DynamicsConfig())


def save_checkpoint(path: str | Path, net: DynamicsNet, manifest: dict | None = None) -> dict:
    """Write weights + config to path (.pt), the manifest with weights_sha256 beside it (.json)."""
    state = {k: v.detach().cpu() for k, v in net.state_dict().items()}
    return checkpoints.save_checkpoint(
        path, state, asdict(net.config), manifest=manifest, info={"model": "dynamics"}
    )


def load_dynamics(path: str | Path = DEFAULT_WEIGHTS) -> tuple[DynamicsNet, dict]:
    """Load a checkpoint -> (net in eval mode, manifest with the file's "weights_sha256")."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no dynamics weights at {path}")
    ckpt, manifest = checkpoints.load_checkpoint(path)
    net = build_dynamics(DynamicsConfig(**ckpt["config"]))
    net.load_state_dict(ckpt["state_dict"])
    net.eval()
    return net, manifest
