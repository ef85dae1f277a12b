"""Analytical DLO model (shared/CONTRACT.md section 2) as a batched torch simulator.

Point masses ``mass / 16`` at the 16 nodes, axial springs of rest length ``length / 15``, bending
energy ``E_b = kb / 2 * sum(beta_i^2)`` over the 14 interior nodes (``beta_i`` the signed angle
between consecutive links, ``atan2(cross, dot)``), viscous damping ``-kd * v``. A gripper holds
both nodes of the grasped edge for the motion phase (1.0 s: the edge midpoint moves linearly by
(dx, dy), the edge rotates linearly by dtheta about its midpoint, CCW positive), then releases it
and the rope settles freely for 0.5 s. The result is the shape at the end of the settle phase.

Integrator: the system is stiff (grams of mass, stiff springs, overdamped), so each step is a
linearly implicit BDF2 step (backward Euler for the first step and right after the release):
``(M + h kd + h^2 K) v' = M v_hat + h f(x_hat)``, ``x' = x_hat + h v'`` with ``K`` the
Gauss-Newton stiffness (axial springs with their tension geometric term, bending ``kb g g^T``),
which is symmetric positive definite, so a step never blows up. The axial springs are stiff
(``AXIAL_STIFFNESS``) and treated implicitly, which keeps link strain far below 2 %. The held
nodes are eliminated from the linear system and given their prescribed velocities.
"""

from __future__ import annotations

import math

import scipy.linalg
import torch

N_NODES = 16
N_EDGES = N_NODES - 1
MOTION_TIME = 1.0  # s
SETTLE_TIME = 0.5  # s
DEFAULT_DT = 0.01  # s: 150 steps; halving it moves nodes by ~0.1 mm on average (first order)
AXIAL_STIFFNESS = 1.0e7  # N/m per link: "effectively inextensible"
PARAM_RANGES = {
    "kd": (1.0, 30.0),
    "kb": (0.05, 1.5),
    "length": (0.15, 0.50),
    "mass": (0.01, 0.10),
}
MAX_DISPLACEMENT = 0.10  # m
MAX_ROTATION = math.pi / 4  # rad
_EPS = 1e-12
_PENALTY = 1e9


def _perp(v: torch.Tensor) -> torch.Tensor:
    return torch.stack([-v[..., 1], v[..., 0]], dim=-1)


def bending_angles(shape: torch.Tensor) -> torch.Tensor:
    """Signed angles between consecutive links: (B, N, 2) m -> (B, N-2) rad, CCW positive."""
    d = shape[:, 1:] - shape[:, :-1]
    a, b = d[:, :-1], d[:, 1:]
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    dot = (a * b).sum(-1)
    return torch.atan2(cross, dot)


def bending_energy(shape: torch.Tensor, kb: torch.Tensor | float) -> torch.Tensor:
    """Bending energy kb/2 * sum(beta_i^2): (B, N, 2) m, kb (B,) N*m/rad -> (B,) J."""
    kb = torch.as_tensor(kb, dtype=shape.dtype, device=shape.device)
    return 0.5 * kb * (bending_angles(shape) ** 2).sum(-1)


def _bending_terms(shape: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """beta (B, N-2) and d beta / d(p_{i-1}, p_i, p_{i+1}) as (B, N-2, 3, 2)."""
    d = shape[:, 1:] - shape[:, :-1]
    a, b = d[:, :-1], d[:, 1:]
    beta = bending_angles(shape)
    ga = _perp(a) / (a * a).sum(-1, keepdim=True).clamp_min(_EPS)
    gb = _perp(b) / (b * b).sum(-1, keepdim=True).clamp_min(_EPS)
    grad = torch.stack([ga, -ga - gb, gb], dim=2)
    return beta, grad


def bending_forces(shape: torch.Tensor, kb: torch.Tensor | float) -> torch.Tensor:
    """Bending forces -grad E_b (closed form): (B, N, 2) m, kb (B,) N*m/rad -> (B, N, 2) N."""
    kb = torch.as_tensor(kb, dtype=shape.dtype, device=shape.device)
    if kb.ndim == 0:
        kb = kb.expand(shape.shape[0])
    beta, grad = _bending_terms(shape)
    contrib = -(kb[:, None] * beta)[..., None, None] * grad  # (B, N-2, 3, 2)
    f = torch.zeros_like(shape)
    f[:, :-2] += contrib[:, :, 0]
    f[:, 1:-1] += contrib[:, :, 1]
    f[:, 2:] += contrib[:, :, 2]
    return f


_BW = 5  # half bandwidth of the stiffness matrix in interleaved (x0, y0, x1, y1, ...) DOFs


class _Structure:
    """Index patterns that scatter local stiffness outer products into banded storage."""

    def __init__(self, n: int, device: torch.device):
        self.n = n
        ndof = 2 * n

        def pattern(width: int, starts: torch.Tensor):
            a, b = torch.triu_indices(width, width)
            i = starts[:, None] + a[None]  # (R, P) row DOF
            j = starts[:, None] + b[None]  # (R, P) column DOF, j >= i
            flat = (_BW - (j - i)) * ndof + j  # LAPACK upper band storage ab[u + i - j, j]
            return a, b, flat.reshape(-1).to(device)

        self.ax_a, self.ax_b, self.ax_flat = pattern(4, 2 * torch.arange(n - 1))
        self.bd_a, self.bd_b, self.bd_flat = pattern(6, 2 * torch.arange(n - 2))


def _forces_and_band(
    x: torch.Tensor, ks: float, kb: torch.Tensor, l0: torch.Tensor, st: _Structure
) -> tuple[torch.Tensor, torch.Tensor]:
    """Conservative forces (B, N, 2) N and Gauss-Newton stiffness K in band form (B, 6, 2N)."""
    bsz, n = x.shape[0], x.shape[1]
    d = x[:, 1:] - x[:, :-1]
    length = torch.linalg.norm(d, dim=-1).clamp_min(1e-9)
    u = d / length[..., None]
    nrm = _perp(u)
    stretch = length - l0[:, None]
    fs = ks * stretch[..., None] * u  # force on node j (towards j+1 when stretched)
    f = torch.zeros_like(x)
    f[:, :-1] += fs
    f[:, 1:] -= fs
    beta, grad = _bending_terms(x)
    contrib = -(kb[:, None] * beta)[..., None, None] * grad
    f[:, :-2] += contrib[:, :, 0]
    f[:, 1:-1] += contrib[:, :, 1]
    f[:, 2:] += contrib[:, :, 2]
    # axial: ks (u u^T + gamma n n^T) on [x_j, x_j+1] (gamma: tension geometric term, >= 0)
    gamma = (1.0 - l0[:, None] / length).clamp_min(0.0)
    wu = torch.cat([-u, u], dim=-1)  # (B, ne, 4)
    wn = torch.cat([-nrm, nrm], dim=-1)
    ax = ks * (
        wu[..., st.ax_a] * wu[..., st.ax_b]
        + gamma[..., None] * wn[..., st.ax_a] * wn[..., st.ax_b]
    )
    g = grad.reshape(bsz, n - 2, 6)
    bd = kb[:, None, None] * g[..., st.bd_a] * g[..., st.bd_b]
    band = torch.zeros(bsz, (_BW + 1) * 2 * n, dtype=x.dtype, device=x.device)
    band.index_add_(1, st.ax_flat, ax.reshape(bsz, -1))
    band.index_add_(1, st.bd_flat, bd.reshape(bsz, -1))
    return f, band.view(bsz, _BW + 1, 2 * n)


def _solve_banded(band: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """Solve B SPD banded systems at once as one block-diagonal band: (B, 6, D), (B, D) -> (B, D)."""
    bsz, rows, ndof = band.shape
    ab = band.permute(1, 0, 2).reshape(rows, bsz * ndof).numpy()
    sol = scipy.linalg.solveh_banded(ab, rhs.reshape(-1).numpy(), check_finite=False)
    return torch.from_numpy(sol).view(bsz, ndof)


def _project_lengths(
    x: torch.Tensor, l0: torch.Tensor, edge: torch.Tensor | None
) -> torch.Tensor:
    """Inextensibility projection: keep link directions, set lengths to l0 (B, N, 2) m.

    Anchored at the held nodes while held (they keep their prescribed positions), else at the
    centroid.
    """
    d = x[:, 1:] - x[:, :-1]
    u = d / torch.linalg.norm(d, dim=-1, keepdim=True).clamp_min(1e-12)
    p = torch.cat([torch.zeros_like(x[:, :1]), torch.cumsum(l0[:, None, None] * u, dim=1)], 1)
    if edge is None:
        return p - p.mean(1, keepdim=True) + x.mean(1, keepdim=True)
    ar = torch.arange(x.shape[0], device=x.device)
    k = torch.arange(x.shape[1], device=x.device)[None]
    anchor = torch.where(k <= edge[:, None], edge[:, None], edge[:, None] + 1)  # (B, N)
    off = x[ar[:, None], anchor] - p[ar[:, None], anchor]
    return p + off


def _held_targets(
    x0: torch.Tensor, edge: torch.Tensor, motion: torch.Tensor, s: float
) -> torch.Tensor:
    """Positions (B, 2, 2) of the two held nodes at motion fraction s in [0, 1]."""
    ar = torch.arange(x0.shape[0], device=x0.device)
    p = torch.stack([x0[ar, edge], x0[ar, edge + 1]], dim=1)
    mid = p.mean(dim=1, keepdim=True)
    th = s * motion[:, 2]
    c, sn = torch.cos(th), torch.sin(th)
    rel = p - mid
    rot = torch.stack(
        [c[:, None] * rel[..., 0] - sn[:, None] * rel[..., 1],
         sn[:, None] * rel[..., 0] + c[:, None] * rel[..., 1]],
        dim=-1,
    )
    return mid + s * motion[:, None, :2] + rot


def _check_inputs(shape, edge, motion, params):
    if not isinstance(shape, torch.Tensor) or shape.ndim != 3 or shape.shape[1:] != (N_NODES, 2):
        raise ValueError(f"shape must be a tensor (B, {N_NODES}, 2), got {getattr(shape, 'shape', None)}")
    bsz = shape.shape[0]
    if not isinstance(edge, torch.Tensor) or edge.shape != (bsz,):
        raise ValueError(f"edge must be a tensor ({bsz},), got {getattr(edge, 'shape', None)}")
    if edge.dtype.is_floating_point or bool(((edge < 0) | (edge > N_EDGES - 1)).any()):
        raise ValueError(f"edge must be integer in [0, {N_EDGES - 1}]")
    if not isinstance(motion, torch.Tensor) or motion.shape != (bsz, 3):
        raise ValueError(f"motion must be a tensor ({bsz}, 3), got {getattr(motion, 'shape', None)}")
    if not isinstance(params, torch.Tensor) or params.shape != (bsz, 4):
        raise ValueError(f"params must be a tensor ({bsz}, 4), got {getattr(params, 'shape', None)}")
    for name, t in (("shape", shape), ("motion", motion), ("params", params)):
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} must be finite")
    if bool((params <= 0).any()):
        raise ValueError("params must be positive (kd, kb, length, mass)")


def simulate(
    shape: torch.Tensor,
    edge: torch.Tensor,
    motion: torch.Tensor,
    params: torch.Tensor,
    *,
    dt: float | None = None,
    return_trajectory: bool = False,
    steps: tuple[int, int] | None = None,
):
    """Run the analytical model on a batch of actions.

    shape (B, 16, 2) m, edge (B,) long in [0, 14], motion (B, 3) [dx m, dy m, dtheta rad],
    params (B, 4) [kd N*s/m, kb N*m/rad, length m, mass kg] -> final shape (B, 16, 2) m after
    the 1.0 s motion and 0.5 s settle (``steps = (n_motion, n_settle)`` overrides ``dt``). With ``return_trajectory`` returns ``(final, traj)`` with
    traj (B, S + 1, 16, 2) m the state after every step (S steps) and the initial one. Computes
    in float64 without gradients; the result has the dtype of ``shape``.
    """
    _check_inputs(shape, edge, motion, params)
    dt = DEFAULT_DT if dt is None else float(dt)
    if not (0.0 < dt <= 0.1):
        raise ValueError(f"dt must be in (0, 0.1] s, got {dt}")
    out_dtype = shape.dtype
    dev = shape.device
    with torch.no_grad():
        x = shape.to(torch.float64).clone()
        motion = motion.to(torch.float64)
        params = params.to(torch.float64)
        edge = edge.long()
        bsz, n = x.shape[0], x.shape[1]
        kd, kb, length, mass = params.unbind(-1)
        m = (mass / n)[:, None]  # (B, 1) kg per DOF
        l0 = length / (n - 1)
        st = _Structure(n, dev)
        n_motion = max(1, int(round(MOTION_TIME / dt)))
        n_settle = max(1, int(round(SETTLE_TIME / dt)))
        if steps is not None:
            n_motion, n_settle = int(steps[0]), int(steps[1])
        dtm, dts = MOTION_TIME / n_motion, SETTLE_TIME / n_settle

        ar = torch.arange(bsz, device=dev)
        held_cols = (2 * edge[:, None] + torch.arange(4, device=dev)[None]).contiguous()
        x_init = x.clone()

        v = torch.zeros_like(x)
        x_prev, v_prev = x, v
        traj = [x.clone()] if return_trajectory else None
        first = True
        for step in range(n_motion + n_settle):
            in_motion = step < n_motion
            h_dt = dtm if in_motion else dts
            if step == n_motion:
                first = True  # restart the multistep method at the release
            if first:
                h = h_dt
                x_hat, v_hat = x, v
            else:
                h = 2.0 / 3.0 * h_dt
                x_hat = (4.0 * x - x_prev) / 3.0
                v_hat = (4.0 * v - v_prev) / 3.0
            f, band = _forces_and_band(x_hat, AXIAL_STIFFNESS, kb, l0, st)
            band = band * (h * h)
            band[:, _BW] += m + h * kd[:, None]
            rhs = (m[:, :, None] * v_hat + h * f).reshape(bsz, 2 * n)
            if in_motion:
                # held DOFs: a stiff penalty pins them to their prescribed velocities
                target = _held_targets(x_init, edge, motion, (step + 1) / n_motion)
                xh_held = torch.stack([x_hat[ar, edge], x_hat[ar, edge + 1]], dim=1)
                vh = ((target - xh_held) / h).reshape(bsz, 4)
                pen = _PENALTY * band[:, _BW].amax(dim=1, keepdim=True)  # (B, 1)
                band[:, _BW].scatter_add_(1, held_cols, pen.expand(-1, 4))
                rhs.scatter_add_(1, held_cols, pen * vh)
            v_new = _solve_banded(band, rhs).reshape(bsz, n, 2)
            x_new = x_hat + h * v_new
            x_new = _project_lengths(x_new, l0, edge if in_motion else None)
            if in_motion:  # exact held positions
                x_new[ar, edge] = target[:, 0]
                x_new[ar, edge + 1] = target[:, 1]
            v_new = (x_new - x_hat) / h
            x_prev, v_prev = x, v
            x, v = x_new, v_new
            first = False
            if traj is not None:
                traj.append(x.clone())
        final = x.to(out_dtype)
        if return_trajectory:
            return final, torch.stack(traj, dim=1).to(out_dtype)
        return final


def straight_shape(
    length: torch.Tensor | float, *, n: int = N_NODES, batch: int | None = None
) -> torch.Tensor:
    """Straight rope along +x from the origin: length (B,) m -> (B, n, 2) m."""
    length = torch.as_tensor(length, dtype=torch.float64)
    if length.ndim == 0:
        length = length.expand(1 if batch is None else batch)
    s = torch.linspace(0.0, 1.0, n, dtype=torch.float64)
    xs = length[:, None] * s[None]
    return torch.stack([xs, torch.zeros_like(xs)], dim=-1)
