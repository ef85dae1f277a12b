"""Analytical DLO model (docs/CONTRACT.md section 2) as a batched torch simulator.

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

import scipy.linalg
import scipy.linalg.lapack
import torch

from models.shapes import N_EDGES, N_NODES

MOTION_TIME = 1.0  # s
SETTLE_TIME = 0.5  # s
DEFAULT_DT = 0.01  # s: 150 steps; halving it moves nodes by ~0.1 mm on average (first order)
AXIAL_STIFFNESS = 1.0e7  # N/m per link: "effectively inextensible"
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


def _sh(t: torch.Tensor, left: int, right: int) -> torch.Tensor:
    """Zero-pad the last dim (shifts node-indexed terms onto the node axis)."""
    return torch.nn.functional.pad(t, (left, right))


def _forces_and_band(
    x: torch.Tensor, ks: float, kb: torch.Tensor, l0: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Conservative forces (B, N, 2) N and Gauss-Newton stiffness K in band form (B, 2N, 6).

    Band layout: ``band[b, j, 5 - k] = K[j - k, j]`` (LAPACK upper storage, transposed), built
    from the 2x2 node blocks of K (block-pentadiagonal: links couple neighbours, bending nodes at
    distance 2), component by component on contiguous (B, nodes) arrays for speed.
    """
    bsz, n = x.shape[0], x.shape[1]
    px, py = x[..., 0].contiguous(), x[..., 1].contiguous()
    dx, dy = px[:, 1:] - px[:, :-1], py[:, 1:] - py[:, :-1]  # links (B, n-1)
    ll2 = dx * dx + dy * dy
    length = ll2.sqrt().clamp_min(1e-9)
    ux, uy = dx / length, dy / length
    fsm = ks * (length - l0[:, None])  # tension (N)
    # bending: beta_i between links i-1 (a) and i (b); grads g0 (node i-1), g1 (i), g2 (i+1)
    ax_, ay_, bx_, by_ = dx[:, :-1], dy[:, :-1], dx[:, 1:], dy[:, 1:]
    beta = torch.atan2(ax_ * by_ - ay_ * bx_, ax_ * bx_ + ay_ * by_)
    ia = 1.0 / ll2[:, :-1].clamp_min(_EPS)
    ib = 1.0 / ll2[:, 1:].clamp_min(_EPS)
    g0x, g0y = -ay_ * ia, ax_ * ia  # perp(a) / |a|^2
    g2x, g2y = -by_ * ib, bx_ * ib  # perp(b) / |b|^2
    g1x, g1y = -g0x - g2x, -g0y - g2y
    kbc = kb[:, None]
    kbeta = kbc * beta
    fx = _sh(fsm * ux, 0, 1) - _sh(fsm * ux, 1, 0)
    fx = fx - _sh(kbeta * g0x, 0, 2) - _sh(kbeta * g1x, 1, 1) - _sh(kbeta * g2x, 2, 0)
    fy = _sh(fsm * uy, 0, 1) - _sh(fsm * uy, 1, 0)
    fy = fy - _sh(kbeta * g0y, 0, 2) - _sh(kbeta * g1y, 1, 1) - _sh(kbeta * g2y, 2, 0)
    f = torch.stack([fx, fy], dim=-1)
    # axial blocks S = ks (u u^T + gamma n n^T), n = perp(u), gamma >= 0 the tension term
    gamma = (1.0 - l0[:, None] / length).clamp_min(0.0)
    sxx = ks * (ux * ux + gamma * uy * uy)
    syy = ks * (uy * uy + gamma * ux * ux)
    sxy = ks * (1.0 - gamma) * ux * uy

    def trio(a0, a1, a2):  # bending terms of nodes i-1, i, i+1 onto node axis
        return kbc * (_sh(a0, 0, 2) + _sh(a1, 1, 1) + _sh(a2, 2, 0))

    d0xx = _sh(sxx, 0, 1) + _sh(sxx, 1, 0) + trio(g0x * g0x, g1x * g1x, g2x * g2x)
    d0yy = _sh(syy, 0, 1) + _sh(syy, 1, 0) + trio(g0y * g0y, g1y * g1y, g2y * g2y)
    d0xy = _sh(sxy, 0, 1) + _sh(sxy, 1, 0) + trio(g0x * g0y, g1x * g1y, g2x * g2y)

    def duo(a0, a1):  # K[a, a+1] bending terms for a = 0..n-2
        return kbc * (_sh(a0, 0, 1) + _sh(a1, 1, 0))

    d1xx = -sxx + duo(g0x * g1x, g1x * g2x)
    d1yy = -syy + duo(g0y * g1y, g1y * g2y)
    d1xy = -sxy + duo(g0x * g1y, g1x * g2y)  # x of node a, y of node a+1
    d1yx = -sxy + duo(g0y * g1x, g1y * g2x)
    d2xx, d2yy = kbc * g0x * g2x, kbc * g0y * g2y
    d2xy, d2yx = kbc * g0x * g2y, kbc * g0y * g2x
    z = torch.zeros_like(px)
    cols = [  # column 2a (x of node a): rows 5-k for k = 5..0; then column 2a+1
        z,
        _sh(d2xx, 2, 0),
        _sh(d2yx, 2, 0),
        _sh(d1xx, 1, 0),
        _sh(d1yx, 1, 0),
        d0xx,
        _sh(d2xy, 2, 0),
        _sh(d2yy, 2, 0),
        _sh(d1xy, 1, 0),
        _sh(d1yy, 1, 0),
        d0xy,
        d0yy,
    ]
    band = torch.stack(cols, dim=-1).view(bsz, 2 * n, _BW + 1)
    return f, band


def _solve_banded(band: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """Solve B SPD banded systems as one block-diagonal band: (B, D, 6), (B, D) -> (B, D)."""
    bsz, ndof, rows = band.shape
    ab = band.reshape(bsz * ndof, rows).numpy().T  # Fortran-ordered (6, B*D) upper storage
    _, sol, info = scipy.linalg.lapack.dpbsv(ab, rhs.reshape(-1).numpy())
    if info != 0:
        raise RuntimeError(f"banded solve failed (info={info})")
    return torch.from_numpy(sol).view(bsz, ndof)


def _project_lengths(x: torch.Tensor, l0: torch.Tensor, edge: torch.Tensor | None) -> torch.Tensor:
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
        [
            c[:, None] * rel[..., 0] - sn[:, None] * rel[..., 1],
            sn[:, None] * rel[..., 0] + c[:, None] * rel[..., 1],
        ],
        dim=-1,
    )
    return mid + s * motion[:, None, :2] + rot


def _check_inputs(shape, edge, motion, params):
    if not isinstance(shape, torch.Tensor) or shape.ndim != 3 or shape.shape[1:] != (N_NODES, 2):
        raise ValueError(
            f"shape must be a tensor (B, {N_NODES}, 2), got {getattr(shape, 'shape', None)}"
        )
    bsz = shape.shape[0]
    if not isinstance(edge, torch.Tensor) or edge.shape != (bsz,):
        raise ValueError(f"edge must be a tensor ({bsz},), got {getattr(edge, 'shape', None)}")
    if edge.dtype.is_floating_point or bool(((edge < 0) | (edge > N_EDGES - 1)).any()):
        raise ValueError(f"edge must be integer in [0, {N_EDGES - 1}]")
    if not isinstance(motion, torch.Tensor) or motion.shape != (bsz, 3):
        raise ValueError(
            f"motion must be a tensor ({bsz}, 3), got {getattr(motion, 'shape', None)}"
        )
    if not isinstance(params, torch.Tensor) or params.shape != (bsz, 4):
        raise ValueError(
            f"params must be a tensor ({bsz}, 4), got {getattr(params, 'shape', None)}"
        )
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
    the 1.0 s motion and 0.5 s settle (``steps = (n_motion, n_settle)`` overrides ``dt``).
    With ``return_trajectory`` returns ``(final, traj)`` with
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
            f, band = _forces_and_band(x_hat, AXIAL_STIFFNESS, kb, l0)
            band = band * (h * h)
            band[:, :, _BW] += m + h * kd[:, None]
            rhs = (m[:, :, None] * v_hat + h * f).reshape(bsz, 2 * n)
            if in_motion:
                # held DOFs: a stiff penalty pins them to their prescribed velocities
                target = _held_targets(x_init, edge, motion, (step + 1) / n_motion)
                xh_held = torch.stack([x_hat[ar, edge], x_hat[ar, edge + 1]], dim=1)
                vh = ((target - xh_held) / h).reshape(bsz, 4)
                pen = _PENALTY * band[:, :, _BW].amax(dim=1, keepdim=True)  # (B, 1)
                band[:, :, _BW].scatter_add_(1, held_cols, pen.expand(-1, 4))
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
            assert traj is not None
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
