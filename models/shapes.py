"""DLO shape helpers: canonical frame, shape error (arc length and resampling: models.polylines).

A DLO shape is an ordered polyline of nodes on the table plane, ``(N, 2)`` metres; the planning
model uses ``N_NODES = 16`` nodes (docs/CONTRACT.md section 2). numpy and torch inputs are both
accepted where noted; torch versions keep gradients.
"""

from __future__ import annotations

import math

import numpy as np
import torch

# The planning model's fixed sizes and ranges (docs/CONTRACT.md section 2), in one place for the
# simulator, the network, perception and the planners.
N_NODES = 16  # nodes of a DLO shape
N_EDGES = N_NODES - 1  # graspable edges (links)
PARAM_RANGES = {  # the ranges the model is valid for: N*s/m, N*m/rad, m, kg
    "kd": (1.0, 30.0),
    "kb": (0.05, 1.5),
    "length": (0.15, 0.50),
    "mass": (0.01, 0.10),
}
KD_RANGE = PARAM_RANGES["kd"]
KB_RANGE = PARAM_RANGES["kb"]
MAX_DISPLACEMENT = 0.10  # m: an action moves the grasped edge's midpoint at most this far
MAX_ROTATION = math.pi / 4  # rad: and turns it at most this much


def shape_error(a: np.ndarray | torch.Tensor, b: np.ndarray | torch.Tensor):
    """Mean distance between corresponding nodes: (..., N, 2) m x2 -> (...,) m (numpy/torch)."""
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return torch.linalg.norm(torch.as_tensor(a) - torch.as_tensor(b), dim=-1).mean(-1)
    out = np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=-1).mean(-1)
    return float(out) if np.ndim(out) == 0 else out


def principal_angle(shapes: torch.Tensor) -> torch.Tensor:
    """Direction of the principal axis (PCA of the nodes), sign-free: (B, N, 2) m -> (B,) rad."""
    c = shapes - shapes.mean(dim=1, keepdim=True)
    sxx = (c[..., 0] ** 2).mean(1)
    syy = (c[..., 1] ** 2).mean(1)
    sxy = (c[..., 0] * c[..., 1]).mean(1)
    return 0.5 * torch.atan2(2.0 * sxy, sxx - syy)


def canonical_frame(
    shapes: torch.Tensor, edge: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Canonical frame: shapes (B, N, 2) m -> (centroid (B, 2) m, R (B, 2, 2), flipped (B,) bool).

    ``flipped`` says the node order is reversed in the canonical frame (edge e -> N-2-e): with an
    ``edge`` it is ``edge > (N-2)/2`` (the grasp lies on the first half), else never. The
    principal axis (PCA) is then signed so that it points from the (reordered) first node to the
    last, and ``R`` rotates world vectors into the canonical frame: ``q = R @ (p - centroid)``.
    """
    if shapes.ndim != 3 or shapes.shape[-1] != 2:
        raise ValueError(f"shapes must have shape (B, N, 2), got {tuple(shapes.shape)}")
    n = shapes.shape[1]
    centroid = shapes.mean(dim=1)
    if edge is None:
        flipped = torch.zeros(shapes.shape[0], dtype=torch.bool, device=shapes.device)
    else:
        flipped = edge > (n - 2) // 2
    ang = principal_angle(shapes)
    axis = torch.stack([torch.cos(ang), torch.sin(ang)], dim=-1)
    end_to_end = shapes[:, -1] - shapes[:, 0]
    end_to_end = torch.where(flipped[:, None], -end_to_end, end_to_end)
    sign = torch.where((axis * end_to_end).sum(-1) < 0, -1.0, 1.0).to(shapes.dtype)
    ang = ang + torch.where(sign < 0, torch.pi, 0.0).to(shapes.dtype)
    c, s = torch.cos(ang), torch.sin(ang)
    rotation = torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], dim=-2)
    return centroid, rotation, flipped
