"""Multi-view refinement of 3D DLO instances from per-view corrected 2D centrelines.

After every view's projected centreline has been corrected in 2D (CNN, or any corrector), the
3D instances and the calibration are re-estimated so that views where the correction failed are
fixed by the views where it worked:

(a) a robust rigid alignment: one robot-frame rigid correction G of all instances (what a
    tracker calibration error does) and one camera-frame rigid correction D common to all views
    (what a hand-eye error of T_flange_camera does: x_cam_true = D @ x_cam_believed), found by
    IRLS Gauss-Newton on the point-to-curve distance (px, along the corrected curve's normal)
    between projected 3D centreline samples and the confident corrected 2D points of every view;
(b) a per-point 3D refinement: a smooth, bounded offset field (nodes every few mm along each
    instance, linear in between) with the same robust loss, views whose residuals stay far above
    the others (failed corrections) being left out. This removes the operator's per-touch error;
    a weak prior on the curve's own bending bridges stretches that no view observes;
(c) per-view pose corrections E_v (`estimate_views`): each view's own small rigid correction
    (what an error of the flange pose the robot reports for that image does, each image its
    own), fitted against the curves of a short per-point refinement under a gaussian prior,
    after which (b) runs again with them. G and D cannot take such errors.

Robust weights are Cauchy with a scale that shrinks over the iterations; correspondences are
re-found every iteration (nearest confident corrected point; matches past an end or across a
gap of the corrected line are dropped). When the data are too poor (too few matches, or an
implausibly large correction) the input is returned unchanged (`RefineResult.fallback` says why).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import linalg, sparse
from scipy.sparse.linalg import spsolve
from scipy.spatial import cKDTree

from models.polylines import resample_by_spacing
from workers.labeling.geometry import (
    Intrinsics,
    as_transform,
    invert_transform,
    make_transform,
    rotation_angle_deg,
    rotvec_to_matrix,
    transform_points,
)
from workers.labeling.pipeline import Instance3D
from workers.labeling.projection import fov_limits, monotonic_radius, project_camera_points
from workers.labeling.refine_options import DEFAULT_REFINE, RefineOptions
from workers.labeling.spline import smooth_polyline

# per view: (T_robot_camera (4,4), intr, {instance_id: (centreline_px (K,2), confidence (K,))
#            or a list of such runs})
Observation = tuple[np.ndarray, Intrinsics, Mapping[int, object]]

_FD_EPS = 1e-6  # m, finite-difference step of the projection derivative
_CURVE_SEP_PX = 1e7  # `_CurveIndex`: the distance between any two curves' points


@dataclass
class RefineResult:
    """Output of refine_instances.

    instances: refined Instance3D (same ids/order; dense centreline (N, 3) m robot frame).
    T_correction: (4, 4) robot-frame rigid correction applied to every instance before the
        per-point offsets (p_refined ~ T_correction @ p_input).
    T_camera_correction: (4, 4) camera-frame correction common to all views
        (x_cam_true ~ T_camera_correction @ x_cam_believed); identity if not estimated.
    T_robot_camera: refined camera poses, T_robot_camera_i @ inv(T_camera_correction).
    per_view_rms_px / per_view_rms_px_before: (V,) RMS of the inlier point-to-curve distances
        after / before (NaN for views without matches); per_view_inlier_fraction (V,);
    inlier_fraction: over all matches after refinement; view_used: (V,) bool, views used by the
        per-point refinement; max_offset_m: largest per-point 3D offset; fallback: None, or why
        the input was returned unchanged."""

    instances: list[Instance3D]
    T_correction: np.ndarray
    T_camera_correction: np.ndarray
    T_robot_camera: list[np.ndarray]
    per_view_rms_px: np.ndarray
    per_view_rms_px_before: np.ndarray
    per_view_inlier_fraction: np.ndarray
    inlier_fraction: float
    view_used: np.ndarray
    max_offset_m: float = 0.0
    n_matches: int = 0
    fallback: str | None = None
    stats: dict = field(default_factory=dict)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 3) x (N, 3) -> (N, 3) row-wise cross products a x b, i.e. -(b @ [a]x) per row: the
    derivative of b . (R a) with respect to a small rotation R of a (np.cross costs ~4x more
    on these short arrays)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], 1)


def _rotvec(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (3,) rotation vector (small-angle safe)."""
    th = np.radians(rotation_angle_deg(R))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    s = np.sin(th)
    return w * (th / s) if s > 1e-12 else w


class _Curve2D:
    """Confident corrected 2D points of one instance in one view, with their normals and
    tangents, for point-to-curve matching (`_CurveIndex`)."""

    def __init__(
        self, runs: list[tuple[np.ndarray, np.ndarray]], min_conf: float, intr: Intrinsics
    ) -> None:
        pts, nrm, tng, ends = [], [], [], []
        border = 8.0
        spacing = []
        for cl, conf in runs:
            cl = np.asarray(cl, float).reshape(-1, 2)
            conf = np.broadcast_to(np.asarray(conf, float).reshape(-1), (len(cl),))
            if len(cl) < 3:
                continue
            fin = np.all(np.isfinite(cl), 1) & np.isfinite(conf)
            t = np.gradient(cl, axis=0)
            tn = np.linalg.norm(t, axis=1, keepdims=True)
            t = t / np.maximum(tn, 1e-12)
            keep = fin & (conf >= min_conf) & (tn[:, 0] > 1e-9)
            if keep.sum() < 5:
                continue
            kept = cl[keep]
            for q in (kept[0], kept[-1]):  # a DLO end seen inside the image (not cut by it)
                if border <= q[0] <= intr.width - 1 - border and (
                    border <= q[1] <= intr.height - 1 - border
                ):
                    ends.append(q)
            pts.append(kept)
            tng.append(t[keep])
            nrm.append(np.stack([-t[keep, 1], t[keep, 0]], 1))
            spacing.append(np.median(np.linalg.norm(np.diff(cl, axis=0), axis=1)))
        self.ok = bool(pts)
        if self.ok:
            self.pts = np.concatenate(pts)
            self.nrm = np.concatenate(nrm)
            self.tng = np.concatenate(tng)
            self.tan_tol = max(1.5, 1.5 * float(np.median(spacing)))
            self.ends = np.array(ends).reshape(-1, 2)


def _as_runs(v: object) -> list[tuple[np.ndarray, np.ndarray]]:
    """Observation value -> list of (centreline (K, 2), confidence (K,)) runs."""
    if isinstance(v, tuple) and len(v) == 2 and np.asarray(v[0]).ndim == 2:
        return [(np.asarray(v[0], float), np.asarray(v[1], float))]
    return [(np.asarray(a, float), np.asarray(b, float)) for a, b in v]  # type: ignore[union-attr]


class _Views:
    """Per-view camera data and matching curves, in the form the solver needs."""

    def __init__(self, observations: Sequence[Observation], ids: list[int], min_conf: float):
        self.R_cr, self.t_cr, self.intr, self.curves = [], [], [], []
        for vi, obs in enumerate(observations):
            if len(obs) != 3:
                raise ValueError(f"observations[{vi}]: expected (T_robot_camera, intr, dict)")
            T, intr, det = obs
            T = as_transform(T, name=f"observations[{vi}].T_robot_camera")
            if not isinstance(intr, Intrinsics):
                raise ValueError(f"observations[{vi}].intr: expected Intrinsics")
            Tcr = invert_transform(T)
            self.R_cr.append(Tcr[:3, :3])
            self.t_cr.append(Tcr[:3, 3])
            self.intr.append(intr)
            cv = {}
            for iid in ids:
                if det is not None and iid in det and det[iid] is not None:
                    c = _Curve2D(_as_runs(det[iid]), min_conf, intr)
                    if c.ok:
                        cv[iid] = c
            self.curves.append(cv)
        self.n = len(observations)
        self._index: _CurveIndex | None = None

    def index(self) -> _CurveIndex:
        """Every curve of every view in one `_CurveIndex` (built on first use)."""
        if self._index is None:
            self._index = _CurveIndex(self.curves)
        return self._index

    def only(self, used: np.ndarray) -> _Views:
        """The same views with the curves of views not `used` removed. They share this one's
        `index`: a query matches its own curve only, and no view left out asks (its curves are
        gone), so the matches are those of an index of the remaining curves, without building
        one (a KD-tree of every curve, built up to four times per refinement)."""
        out = _Views.__new__(_Views)
        out.n, out.R_cr, out.t_cr, out.intr = self.n, self.R_cr, self.t_cr, self.intr
        out.curves = [c if used[vi] else {} for vi, c in enumerate(self.curves)]
        out._index = self.index()
        return out


def _project_with_grad(Pc: np.ndarray, intr: Intrinsics):
    """(N, 3) camera m -> uv (N, 2), d(uv)/d(Pc) (N, 2, 3) by forward differences, visible (N,)."""
    n = len(Pc)
    P4 = np.tile(Pc, (4, 1))
    for a in range(3):
        P4[(a + 1) * n : (a + 2) * n, a] += _FD_EPS
    uv4, _ = project_camera_points(P4, intr)
    uv = uv4[:n]
    J = np.stack([(uv4[(a + 1) * n : (a + 2) * n] - uv) / _FD_EPS for a in range(3)], axis=2)
    xmin, xmax, ymin, ymax = fov_limits(intr)
    z = Pc[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        xn, yn = Pc[:, 0] / z, Pc[:, 1] / z
        vis = (z > 0) & (xn >= xmin) & (xn <= xmax) & (yn >= ymin) & (yn <= ymax)
        vis &= np.hypot(xn, yn) < monotonic_radius(intr.dist_coeffs)
        vis &= (uv[:, 0] >= -0.5) & (uv[:, 0] <= intr.width - 0.5)
        vis &= (uv[:, 1] >= -0.5) & (uv[:, 1] <= intr.height - 0.5)
        vis &= np.all(np.isfinite(J.reshape(n, -1)), 1)
    return uv, J, vis


def _project_per_camera(Pc: np.ndarray, rows: Mapping[Intrinsics, list[np.ndarray]]):
    """`_project_with_grad` of (N, 3) camera points whose rows belong to different cameras,
    each camera's rows ({intr: [row index arrays]}) projected at once -> uv (N, 2), J (N, 2, 3),
    visible (N,) (rows of no camera: not visible)."""
    n = len(Pc)
    uv, J, vis = np.full((n, 2), np.nan), np.full((n, 2, 3), np.nan), np.zeros(n, bool)
    for intr, parts in rows.items():
        r = np.concatenate(parts)
        uv[r], J[r], vis[r] = _project_with_grad(Pc[r], intr)
    return uv, J, vis


def _cauchy(r: np.ndarray, scale: float) -> np.ndarray:
    return 1.0 / (1.0 + (r / scale) ** 2)


class _CurveIndex:
    """The confident corrected points of every (view, instance) curve in one KD-tree, so that
    one query per solver iteration matches the projected points of all views and instances
    (one per curve cost ~0.2 ms each in call overhead: 24 per iteration with 8 views and 3
    DLOs). Each curve's points get a third coordinate, the curve's number x `_CURVE_SEP_PX`,
    and so do the points queried against it: another curve lies >= 1e7 px away, beyond any
    gate, and the distance to the own curve is the 2D one."""

    def __init__(self, curves: Sequence[Mapping[int, _Curve2D]]) -> None:
        self.code = {}  # (view, instance id) -> curve number
        pts, nrm, tng, tol = [], [], [], []
        for vi, cv in enumerate(curves):
            for iid, c in cv.items():
                k = len(self.code)
                self.code[(vi, iid)] = k
                pts.append(np.column_stack([c.pts, np.full(len(c.pts), k * _CURVE_SEP_PX)]))
                nrm.append(c.nrm)
                tng.append(c.tng)
                tol.append(np.full(len(c.pts), c.tan_tol))
        self.n_pts = sum(len(p) for p in pts)
        if self.code:
            self.pts = np.concatenate(pts)
            self.nrm = np.concatenate(nrm)
            self.tng = np.concatenate(tng)
            self.tan_tol = np.concatenate(tol)
            self.tree = cKDTree(self.pts)

    def match(self, uv: np.ndarray, code: np.ndarray, gate_px: float):
        """(N, 2) px projected points, (N,) their curves' numbers -> (valid (N,) bool, normal
        residual (N,) px, normals (N, 2)): the nearest point of the own curve within gate_px,
        and no farther along its tangent than the curve's tan_tol."""
        q = np.column_stack([uv, code * _CURVE_SEP_PX])
        d, j = self.tree.query(q, k=1, distance_upper_bound=gate_px)
        valid = np.isfinite(d)
        j = np.minimum(j, self.n_pts - 1)
        e = uv - self.pts[j, :2]
        rn = np.einsum("ij,ij->i", e, self.nrm[j])
        rt = np.einsum("ij,ij->i", e, self.tng[j])
        valid &= np.abs(rt) <= self.tan_tol[j]
        return valid, rn, self.nrm[j]


def _residuals(views: _Views, pts: dict[int, np.ndarray], R_D, t_D, gate_px, *, grad=True):
    """Match projected points of every instance in every view.

    Returns a list of per-(view, instance) tuples
    (view, iid, idx (n,), r (n,) px, g_cam (n, 3) dr/dx_cam, y (n, 3) = R_cr X + t_cr).
    All views are projected (views of one camera together) and matched (`_CurveIndex`) at
    once; the per-(view, instance) results are the rows of each block."""
    index = views.index()
    blocks, ys, pcs = [], [], []  # (view, iid, first row, rows)
    by_camera: dict[Intrinsics, list[np.ndarray]] = {}  # each camera's views' rows
    row = 0
    for vi in range(views.n):
        keys = [k for k in views.curves[vi] if k in pts]
        if not keys:
            continue
        X = np.concatenate([pts[k] for k in keys])
        y = X @ views.R_cr[vi].T + views.t_cr[vi]
        ys.append(y)
        pcs.append(y @ R_D.T + t_D)
        by_camera.setdefault(views.intr[vi], []).append(np.arange(row, row + len(X)))
        for k in keys:
            blocks.append((vi, k, row, len(pts[k])))
            row += len(pts[k])
    if not blocks:
        return []
    y = np.concatenate(ys)
    uv, J, vis = _project_per_camera(np.concatenate(pcs), by_camera)
    code = np.empty(row)
    for vi, k, r0, n in blocks:
        code[r0 : r0 + n] = index.code[(vi, k)]
    gi = np.flatnonzero(vis)
    valid, rn, nrm = index.match(uv[gi], code[gi], gate_px)
    gi, rn, nrm = gi[valid], rn[valid], nrm[valid]
    g = np.einsum("ni,nij->nj", nrm, J[gi]) if grad else None
    yg = y[gi]
    starts = np.searchsorted(gi, [r0 for _, _, r0, _ in blocks] + [row])
    out = []
    for b, (vi, k, r0, _n) in enumerate(blocks):
        s0, s1 = starts[b], starts[b + 1]
        if s1 > s0:
            out.append(
                (vi, k, gi[s0:s1] - r0, rn[s0:s1], None if g is None else g[s0:s1], yg[s0:s1])
            )
    return out


def _view_rms(res, n_views: int, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-view RMS of inlier (|r| < 3 scale) residuals and inlier fraction."""
    rms = np.full(n_views, np.nan)
    frac = np.full(n_views, np.nan)
    for vi in range(n_views):
        r = np.concatenate([x[3] for x in res if x[0] == vi] or [np.zeros(0)])
        if r.size == 0:
            continue
        inl = np.abs(r) < 3 * scale
        frac[vi] = inl.mean()
        rms[vi] = float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float(np.abs(r).min())
    return rms, frac


def _table_weight(dz: np.ndarray, sigma: float) -> np.ndarray:
    """IRLS weight of the table prior: full below the table height, Cauchy above it (a DLO
    draped over another one is higher, never lower)."""
    return np.where(dz < 0, 1.0, _cauchy(dz, 2.0 * sigma))


def _solve_banded_arrow(H: sparse.spmatrix, b: np.ndarray, order: np.ndarray, n_band: int):
    """Solve H x = b for a symmetric positive definite H that, its unknowns taken in `order`,
    is banded in its first n_band unknowns and dense in the rest (the point offsets of the
    DLOs, node by node, and the camera correction): banded Cholesky and a Schur complement,
    ~10x faster than a general sparse LU. None when H is not positive definite."""
    Hp = H.tocsr()[order][:, order]
    A = Hp[:n_band, :n_band].tocoo()
    low = A.row >= A.col
    rows, cols, vals = A.row[low], A.col[low], A.data[low]
    bw = int((rows - cols).max(initial=0))
    ab = np.zeros((bw + 1, n_band))
    np.add.at(ab, (rows - cols, cols), vals)
    bp = np.asarray(b, float)[order]
    try:
        chol = linalg.cholesky_banded(ab, lower=True)
        if n_band == len(bp):
            xp = linalg.cho_solve_banded((chol, True), bp)
        else:
            B = Hp[:n_band, n_band:].toarray()
            C = Hp[n_band:, n_band:].toarray()
            Y = linalg.cho_solve_banded((chol, True), np.column_stack([bp[:n_band], B]))
            xc = np.linalg.solve(C - B.T @ Y[:, 1:], bp[n_band:] - B.T @ Y[:, 0])
            xp = np.concatenate([Y[:, 0] - Y[:, 1:] @ xc, xc])
    except np.linalg.LinAlgError:
        return None
    x = np.empty_like(xp)
    x[order] = xp
    return x


@dataclass
class _OffsetModel:
    """The unknowns of the per-point stage and their priors: per instance a smooth offset field
    (robot frame, m; nn nodes along it, its x, y and z blocks of nn unknowns each from col0),
    and, with estimate_camera, the camera correction D last (6: rotation vector, m)."""

    interp: dict[int, tuple[np.ndarray, np.ndarray]]  # sample i = (1 - fr) node i0 + fr i0 + 1
    W: dict[int, sparse.csr_matrix]  # (S, nn) node -> sample interpolation
    col0: dict[int, int]
    nns: dict[int, int]
    n_off: int  # unknowns of the offsets (the camera's follow)
    n_par: int
    order: np.ndarray  # the solver's order: node by node along each DLO, then the camera
    P: sparse.csc_matrix  # (n_par, n_par) every prior, bending included
    Pbend: sparse.csc_matrix  # the bending prior alone
    bend_at: np.ndarray  # (n_par,) the curve at the nodes the bending prior acts on
    anchor: np.ndarray  # (n_par,) the camera prior's zero, relative to the fit's start

    def offsets(self, k: int, x: np.ndarray) -> np.ndarray:
        """Unknowns (n_par,) -> instance k's sample offsets (S, 3) m."""
        c, nn = self.col0[k], self.nns[k]
        return np.column_stack([self.W[k] @ x[c + j * nn : c + (j + 1) * nn] for j in range(3)])

    def camera(self, x: np.ndarray, R_D0: np.ndarray, t_D0: np.ndarray):
        """Unknowns (n_par,) -> the camera correction (R_D (3, 3), t_D (3,) m)."""
        n = self.n_off
        return rotvec_to_matrix(x[n : n + 3]) @ R_D0, t_D0 + x[n + 3 : n + 6]


def _instance_nodes(X0: np.ndarray, o: RefineOptions):
    """One instance's offset field: samples (S, 3) m -> (i0 (S,), fr (S,)), W (S, nn), its
    per-axis prior (nn, nn), bending prior (nn, nn), and the curve at the nodes (3 x (nn,))."""
    S = len(X0)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(X0, axis=0), axis=1))])
    L = s[-1]
    nn = max(int(np.ceil(L / o.node_spacing_m)), 1) + 1
    h = L / (nn - 1) if L > 0 else 1.0
    pos = s / h
    i0 = np.clip(np.floor(pos).astype(int), 0, nn - 2)
    fr = pos - i0
    W = sparse.csr_matrix(
        (
            np.concatenate([1 - fr, fr]),
            (np.concatenate([np.arange(S)] * 2), np.concatenate([i0, i0 + 1])),
        ),
        shape=(S, nn),
    )
    P1 = sparse.identity(nn) / o.offset_sigma_m**2
    PB = sparse.csr_matrix((nn, nn))
    if nn > 2:
        D2 = sparse.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(nn - 2, nn))
        P1 = P1 + (D2.T @ D2) / o.smooth_sigma_m**2
        if o.bend_sigma_m is not None:
            PB = (D2.T @ D2) / o.bend_sigma_m**2
    at = np.linspace(0.0, L, nn)
    return (i0, fr), W, P1, PB, [np.interp(at, s, X0[:, j]) for j in range(3)]


def _offset_model(rig: dict[int, np.ndarray], R_D0, t_D0, o: RefineOptions) -> _OffsetModel:
    """The per-point stage's unknowns for instances rig ({iid: (S, 3) m}) and camera
    correction (R_D0, t_D0) as the rigid stage left it (`_OffsetModel`)."""
    interp, W, col0, nns = {}, {}, {}, {}
    priors, bends, bend_at = [], [], []
    n_par = 0
    for k, X0 in rig.items():
        interp[k], W[k], P1, PB, at = _instance_nodes(X0, o)
        priors += [P1, P1, P1]
        bends += [PB, PB, PB]
        bend_at += at
        col0[k], nns[k] = n_par, P1.shape[0]
        n_par += 3 * nns[k]
    n_off = n_par
    blocks = [col0[k] + np.add.outer(np.arange(nns[k]), np.arange(3) * nns[k]).ravel() for k in rig]
    if o.estimate_camera:
        blocks.append(np.arange(n_off, n_off + 6))
        sig = [1 / np.radians(o.camera_sigma_deg)] * 3 + [1 / o.camera_sigma_m] * 3
        priors.append(sparse.diags(np.array(sig) ** 2))
        bends.append(sparse.csr_matrix((6, 6)))  # (the camera has no bending)
        bend_at.append(np.zeros(6))
        n_par += 6
    Pbend = sparse.block_diag(bends).tocsc()
    # the camera prior is on the whole correction D (zero = the calibration as believed), not on
    # its change from the rigid fit: with a converging trajectory, moving every camera along its
    # axis and scaling the scene look alike in the images, and a prior on the change alone lets
    # the rigid fit's D (pushed by the operator's touch errors) stay and scale the DLOs
    anchor = np.zeros(n_par)
    if o.estimate_camera:
        anchor[n_off:] = np.concatenate([_rotvec(R_D0), t_D0])
    return _OffsetModel(
        interp,
        W,
        col0,
        nns,
        n_off,
        n_par,
        np.concatenate(blocks),
        (sparse.block_diag(priors) + Pbend).tocsc(),
        Pbend,
        np.concatenate(bend_at),
        anchor,
    )


class _Rows:
    """The per-point stage's Jacobian rows as COO triplets (one sparse matrix an iteration)."""

    def __init__(self, model: _OffsetModel) -> None:
        self.model = model
        self.r, self.c, self.v, self.n = [], [], [], 0

    def add(self, k: int, idx: np.ndarray, gX: np.ndarray, cam: np.ndarray | None = None):
        """Rows for samples idx (n,) of instance k with dr/dX_robot gX (n, 3); cam: the
        rows' camera-correction derivatives (n, 6) or None."""
        m = self.model
        i0, fr = m.interp[k][0][idx], m.interp[k][1][idx]
        n = len(idx)
        rows = self.n + np.arange(n)
        for j in range(3):
            base = m.col0[k] + j * m.nns[k] + i0
            self.r += [rows, rows]
            self.c += [base, base + 1]
            self.v += [gX[:, j] * (1 - fr), gX[:, j] * fr]
        if cam is not None:
            self.r.append(np.repeat(rows, 6))
            self.c.append(np.tile(m.n_off + np.arange(6), n))
            self.v.append(cam.ravel())
        self.n += n

    def matrix(self) -> sparse.csr_matrix:
        return sparse.coo_matrix(
            (np.concatenate(self.v), (np.concatenate(self.r), np.concatenate(self.c))),
            shape=(self.n, self.model.n_par),
        ).tocsr()


def _curve_rows(jac, rr, ww, res, views, *, R_D, sc, estimate_camera):
    """Append the point-to-curve matches `res` (`_residuals`) as rows: residual px, Cauchy
    weight at scale sc px, dr/dX_robot and (estimate_camera) dr/dD."""
    for vi, k, idx, r, g, y in res:
        gX = g @ (R_D @ views.R_cr[vi])  # (n, 3) dr/dX_robot
        cam = np.concatenate([_cross(y @ R_D.T, g), g], 1) if estimate_camera else None
        jac.add(k, idx, gX, cam)
        rr.append(r)
        ww.append(_cauchy(r, sc))


def _end_rows(jac, rr, ww, views, view_used, *, cur, R_D, t_D, sc, o: RefineOptions):
    """Append rows pulling the 3D ends (cur: {iid: (S, 3) m}) to the DLO ends seen inside the
    image (2 rows an end, px): every (view, instance) with seen ends projected at once (per
    camera), each end matched to the nearest seen end within end_gate_px."""
    ends = [
        (vi, k, curve)
        for vi in range(views.n)
        if view_used[vi]
        for k, curve in views.curves[vi].items()
        if k in cur and len(curve.ends)
    ]
    if not ends:
        return
    Pc = np.concatenate(
        [
            (cur[k][[0, len(cur[k]) - 1]] @ views.R_cr[vi].T + views.t_cr[vi]) @ R_D.T + t_D
            for vi, k, _ in ends
        ]
    )
    cams: dict[Intrinsics, list[np.ndarray]] = {}
    for b, (vi, _, _) in enumerate(ends):
        cams.setdefault(views.intr[vi], []).append(np.array([2 * b, 2 * b + 1]))
    uv, J, vis = _project_per_camera(Pc, cams)
    for b, (vi, k, curve) in enumerate(ends):
        S = len(cur[k])
        for e, si in ((0, 0), (1, S - 1)):
            q = 2 * b + e
            if not vis[q]:
                continue
            dd = np.linalg.norm(curve.ends - uv[q], axis=1)
            j = int(np.argmin(dd))
            if dd[j] > o.end_gate_px:
                continue
            r2 = uv[q] - curve.ends[j]
            gX = J[q] @ (R_D @ views.R_cr[vi])  # (2, 3)
            jac.add(k, np.array([si, si]), gX)  # no camera term
            rr.append(r2)
            ww.append(np.full(2, o.end_weight) * _cauchy(np.linalg.norm(r2), 2 * sc))


def _table_rows(jac, rr, ww, cur, diam, *, table_z: float, table_sigma_m: float):
    """Append the table prior's rows: each sample's height (m) above the table plus its
    instance's radius, in units of table_sigma_m (like a 1 px data residual)."""
    for k in cur:
        z0 = table_z + diam[k] / 2.0
        dz = cur[k][:, 2] - z0
        rt = dz / table_sigma_m
        gz = np.zeros((len(dz), 3))
        gz[:, 2] = 1.0 / table_sigma_m
        jac.add(k, np.arange(len(dz)), gz)
        rr.append(rt)
        ww.append(_table_weight(dz, table_sigma_m))


def _point_step(
    model: _OffsetModel,
    views,
    sub_views,
    view_used,
    cur,
    *,
    x,
    R_D,
    t_D,
    diam,
    sc,
    o: RefineOptions,
):
    """One IRLS Gauss-Newton step of the per-point stage from unknowns x (n_par,) with the
    curves cur ({iid: (S, 3) m}) and camera correction (R_D, t_D) they give, at Cauchy scale
    sc px -> the step (n_par,), or None when there is nothing to fit or it is not finite."""
    res = _residuals(sub_views, cur, R_D, t_D, o.fine_gate_px)
    if sum(len(x_[3]) for x_ in res) < o.min_matches:
        return None
    jac, rr, ww = _Rows(model), [], []
    _curve_rows(jac, rr, ww, res, views, R_D=R_D, sc=sc, estimate_camera=o.estimate_camera)
    _end_rows(jac, rr, ww, views, view_used, cur=cur, R_D=R_D, t_D=t_D, sc=sc, o=o)
    if o.table_z is not None:
        _table_rows(jac, rr, ww, cur, diam, table_z=o.table_z, table_sigma_m=o.table_sigma_m)
    if not rr:  # no match, no end and no table (min_matches=0): nothing to fit
        return None
    r = np.concatenate(rr)
    w = np.concatenate(ww)
    A = jac.matrix()
    Hm = (A.T @ A.multiply(w[:, None]) + model.P).tocsc()
    bm = A.T @ (w * r) + model.P @ (x + model.anchor) + model.Pbend @ model.bend_at
    d = _solve_banded_arrow(Hm, -bm, model.order, model.n_off)
    if d is None:
        d = spsolve(Hm, -bm)
    return d if np.all(np.isfinite(d)) else None


def _refine_points(views, view_used, rig, diam, *, R_D, t_D, o: RefineOptions, iterations: int):
    """Joint IRLS of the per-instance smooth offset fields (robot frame, m) and, optionally
    (estimate_camera), the camera correction D, over the views `view_used` (V,) bool: rig
    ({iid: (S, 3) m} rigidly corrected samples), diam ({iid: m}) -> ({iid: (S, 3) m} offsets,
    each at most max_offset_m, R_D (3, 3), t_D (3,) m)."""
    model = _offset_model(rig, R_D, t_D, o)
    sub_views = views.only(view_used)
    R_D0, t_D0 = R_D, t_D
    x = np.zeros(model.n_par)
    for it in range(iterations):
        cur = {k: rig[k] + model.offsets(k, x) for k in rig}
        if o.estimate_camera:
            R_D, t_D = model.camera(x, R_D0, t_D0)
        sc = max(o.scale_px, 3.0 * o.scale_px / (1 + it))
        d = _point_step(
            model, views, sub_views, view_used, cur, x=x, R_D=R_D, t_D=t_D, diam=diam, sc=sc, o=o
        )
        if d is None:
            break
        x = x + d
        if np.max(np.abs(d)) < 1e-6:
            break
    if o.estimate_camera:
        R_D, t_D = model.camera(x, R_D0, t_D0)
    out = {}
    for k in rig:
        ok_ = model.offsets(k, x)
        norm = np.linalg.norm(ok_, axis=1, keepdims=True)
        out[k] = ok_ * np.minimum(1.0, o.max_offset_m / np.maximum(norm, 1e-12))
    return out, R_D, t_D


def _beyond_bounds(points, centre, R_G, t_G, *, R_D, t_D, R_cr, t_cr, max_translation_m):
    """Whether a rigid fit is implausible: together, the instance correction G (about `centre`)
    and the camera correction D move one of `points` (N, 3) by more than max_translation_m in
    the camera frame of some view (R_cr, t_cr: robot -> camera of each). The images see only
    this net motion, so it alone is judged: G and D are nearly interchangeable (the instances
    turned about the scene and every camera turned back show the same views), a shift along
    the viewing rays barely shows either, and a rotation about the long axis of a single,
    nearly straight DLO is barely observed and barely matters (measurements:
    docs/MEASUREMENTS.md)."""
    g = (points - centre) @ R_G.T + centre + t_G
    for R, t in zip(R_cr, t_cr, strict=True):
        before = points @ R.T + t
        after = (g @ R.T + t) @ R_D.T + t_D
        if float(np.linalg.norm(after - before, axis=1).max(initial=0.0)) > max_translation_m:
            return True
    return False


@dataclass
class _Rigid:
    """The rigid corrections: G (robot frame, X -> R_G (X - centre) + centre + t_G, m) and D
    (camera frame, x_cam_true = R_D x_cam + t_D, m)."""

    centre: np.ndarray  # (3,) m
    R_G: np.ndarray = field(default_factory=lambda: np.eye(3))
    t_G: np.ndarray = field(default_factory=lambda: np.zeros(3))
    R_D: np.ndarray = field(default_factory=lambda: np.eye(3))
    t_D: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def params(self, n_par: int) -> np.ndarray:
        """(n_par,) rotation vectors and translations of G (and D), as the prior sees them."""
        return np.concatenate([_rotvec(self.R_G), self.t_G, _rotvec(self.R_D), self.t_D])[:n_par]

    def transform(self) -> np.ndarray:
        """(4, 4) G as a plain robot-frame transform: X -> R_G (X - centre) + centre + t_G."""
        return make_transform(self.R_G, self.centre - self.R_G @ self.centre + self.t_G)

    def moved(self, pts: np.ndarray) -> np.ndarray:
        """(N, 3) m -> (N, 3) m, G applied."""
        return (pts - self.centre) @ self.R_G.T + self.centre + self.t_G


def _rigid_normal_equations(views, sub, rig: _Rigid, res, sc, *, n_par, estimate_camera):
    """The data terms of the rigid stage: matches res (`_residuals`) of the samples sub
    ({iid: (S, 3) m}) -> (H (n_par, n_par), b (n_par,)) at Cauchy scale sc px."""
    H, b = np.zeros((n_par, n_par)), np.zeros(n_par)
    if not res:
        return H, b
    # every match's Jacobian row, all (view, instance) blocks stacked
    a = np.concatenate([sub[iid][idx] for _, iid, idx, *_ in res]) - rig.centre
    a = a @ rig.R_G.T  # rotated offsets from the centre
    # dr/dX_robot: the camera derivative through dx_cam / dX_robot = R_D R_cr
    gM = np.concatenate([g @ (rig.R_D @ views.R_cr[vi]) for vi, _, _, _, g, _ in res])
    cols = [_cross(a, gM), gM]  # dr/d omega_G, dr/d t_G
    if estimate_camera:
        g = np.concatenate([x[4] for x in res])
        bvec = np.concatenate([x[5] for x in res]) @ rig.R_D.T
        cols += [_cross(bvec, g), g]
    J = np.concatenate(cols, 1)
    r = np.concatenate([x[3] for x in res])
    w = _cauchy(r, sc)
    return J.T @ (J * w[:, None]), J.T @ (w * r)


def _rigid_table_terms(H, b, sub, cur, insts, *, rig: _Rigid, n_par, o: RefineOptions):
    """Add the table prior's terms to the rigid stage's H (n_par, n_par) and b (n_par,) in
    place: each sample's height (m) above the table plus its instance's radius."""
    for inst in insts:
        a = (sub[inst.id] - rig.centre) @ rig.R_G.T
        dz = cur[inst.id][:, 2] - (o.table_z + inst.diameter_m / 2.0)
        J = np.zeros((len(a), n_par))
        J[:, 0:2] = np.column_stack([a[:, 1], -a[:, 0]])
        J[:, 5] = 1.0
        J /= o.table_sigma_m
        w = _table_weight(dz, o.table_sigma_m)
        H += J.T @ (J * w[:, None])
        b += J.T @ (w * dz / o.table_sigma_m)


def _fit_rigid(views, sub, insts, rig: _Rigid, scales, *, prior, o: RefineOptions) -> _Rigid:
    """IRLS Gauss-Newton of the rigid corrections G (robot frame, about `centre`) and D (camera
    frame) over the robust point-to-curve residuals of the samples sub ({iid: (S, 3) m}), one
    iteration per Cauchy scale in `scales` (px); the prior (n_par,) is on the whole
    corrections (zero = the calibration as believed)."""
    n_par = len(prior)
    R_G, t_G, R_D, t_D = rig.R_G, rig.t_G, rig.R_D, rig.t_D
    for sc in scales:
        rig = _Rigid(rig.centre, R_G, t_G, R_D, t_D)
        cur = {k: rig.moved(v) for k, v in sub.items()}
        res = _residuals(views, cur, R_D, t_D, o.gate_px)
        if sum(len(x[3]) for x in res) < o.min_matches:
            break
        H = np.diag(prior.copy())
        b = prior * rig.params(n_par)
        if res:
            Hd, bd = _rigid_normal_equations(
                views, sub, rig, res, sc, n_par=n_par, estimate_camera=o.estimate_camera
            )
            H += Hd
            b += bd
        if o.table_z is not None:
            _rigid_table_terms(H, b, sub, cur, insts, rig=rig, n_par=n_par, o=o)
        try:
            d = -np.linalg.solve(H, b)
        except np.linalg.LinAlgError:
            break
        R_G = rotvec_to_matrix(d[0:3]) @ R_G
        t_G = t_G + d[3:6]
        if o.estimate_camera:
            R_D = rotvec_to_matrix(d[6:9]) @ R_D
            t_D = t_D + d[9:12]
        if np.linalg.norm(d) < 1e-7:
            break
    return _Rigid(rig.centre, R_G, t_G, R_D, t_D)


def _rigid_prior(o: RefineOptions) -> np.ndarray:
    """(12,) or (6,) (without estimate_camera) inverse variances of the rigid stage's prior on
    G's rotation vector (rad), translation (m), then D's."""
    sig = (
        [1 / np.radians(o.instance_sigma_deg)] * 3
        + [1 / o.instance_sigma_m] * 3
        + [1 / np.radians(o.camera_sigma_deg)] * 3
        + [1 / o.camera_sigma_m] * 3
    )
    return np.array(sig)[: 12 if o.estimate_camera else 6] ** 2


def _agreeing_views(views, sub, rig: _Rigid, o: RefineOptions) -> np.ndarray:
    """(V,) bool: views whose median residual after the rigid fit is not far above the
    others' (a failed correction stays far off)."""
    cur = {k: rig.moved(v) for k, v in sub.items()}
    res = _residuals(views, cur, rig.R_D, rig.t_D, o.gate_px, grad=False)
    med = np.full(views.n, np.nan)
    for vi in range(views.n):
        r = np.concatenate([x[3] for x in res if x[0] == vi] or [np.zeros(0)])
        if r.size >= 10:
            med[vi] = np.median(np.abs(r))
    gmed = np.nanmedian(med) if np.any(np.isfinite(med)) else np.nan
    return np.isfinite(med) & (med <= max(o.view_outlier_factor * gmed, 2.0 * o.scale_px))


@dataclass
class _RigidStage:
    """Stage (a)'s outcome: the corrections, the views that agree with them ((V,) bool), the
    views' residual RMS before any correction ((V,) px), or why the input stands."""

    rig: _Rigid
    view_used: np.ndarray
    rms_before: np.ndarray
    fallback: str | None = None


def _rigid_stage(views, insts, base, o: RefineOptions) -> _RigidStage:
    """(a) G and D fitted on every view, then again on the agreeing views only (failed views
    pull coherently, all their DLOs mislocked the same way, enough to bias D along the
    scene-scale ambiguity): base ({iid: (S, 3) m} dense samples) -> `_RigidStage`."""
    allp = np.concatenate(list(base.values()))
    rig = _Rigid(allp.mean(0))
    stride = max(1, int(round(o.rigid_sample_spacing_m / o.sample_spacing_m)))
    sub = {k: v[::stride] for k, v in base.items()}
    res0 = _residuals(views, sub, rig.R_D, rig.t_D, o.gate_px, grad=False)
    rms_before, _ = _view_rms(res0, views.n, max(o.scale_px, 3.0))
    n0 = sum(len(x[3]) for x in res0)
    if n0 < o.min_matches:
        fallback = f"too few matches ({n0} < {o.min_matches})"
        return _RigidStage(rig, np.zeros(views.n, bool), rms_before, fallback)
    scales = np.geomspace(10.0, o.scale_px, max(o.rigid_iterations - 2, 1))
    scales = np.concatenate([scales, [o.scale_px] * (o.rigid_iterations - len(scales))])
    prior = _rigid_prior(o)
    rig = _fit_rigid(views, sub, insts, rig, scales, prior=prior, o=o)
    view_used = _agreeing_views(views, sub, rig, o)
    if not view_used.all() and view_used.sum() >= 2:
        refit = [o.scale_px] * max(o.rigid_iterations // 2, 1)
        rig = _fit_rigid(views.only(view_used), sub, insts, rig, refit, prior=prior, o=o)
        view_used = _agreeing_views(views, sub, rig, o)
    if _beyond_bounds(
        allp,
        rig.centre,
        rig.R_G,
        rig.t_G,
        R_D=rig.R_D,
        t_D=rig.t_D,
        R_cr=views.R_cr,
        t_cr=views.t_cr,
        max_translation_m=o.max_translation_m,
    ):
        fallback = "rigid correction beyond the allowed bounds"
        return _RigidStage(rig, view_used, rms_before, fallback)
    return _RigidStage(rig, view_used, rms_before)


def _fit_views(views, cur, R_D, t_D, scales, *, o: RefineOptions):
    """Per-view rigid corrections E_v of the camera poses, each in its own believed camera
    frame before D (x_cam = D (E_v (R_cr X + t_cr))): IRLS Gauss-Newton of each view's 6
    parameters over its robust point-to-curve residuals against the curves `cur` ({iid: (S, 3)
    m}), one iteration per Cauchy scale in `scales` (px), a gaussian prior of view_sigma_deg /
    view_sigma_m on each E_v (zero = the pose as believed: directions the view does not
    observe, such as along a single straight DLO, stay put). Views with fewer than min_matches
    matches keep their pose. Updates views.R_cr / views.t_cr in place; returns the (V,) E_v as
    (R (3, 3), t (3,)) pairs."""
    V = views.n
    R0, t0 = list(views.R_cr), list(views.t_cr)
    E = [(np.eye(3), np.zeros(3)) for _ in range(V)]
    prior = np.array([1 / np.radians(o.view_sigma_deg)] * 3 + [1 / o.view_sigma_m] * 3) ** 2
    for sc in scales:
        res = _residuals(views, cur, R_D, t_D, o.fine_gate_px)
        H = np.zeros((V, 6, 6))
        b = np.zeros((V, 6))
        n = np.zeros(V, int)
        for vi, _k, _idx, r, g, y in res:
            gR = g @ R_D  # (n, 3) dr/dy, y = R_cr X + t_cr (the believed camera frame)
            J = np.concatenate([_cross(y, gR), gR], 1)
            w = _cauchy(r, sc)
            H[vi] += J.T @ (J * w[:, None])
            b[vi] += J.T @ (w * r)
            n[vi] += len(r)
        for vi in np.flatnonzero(n >= o.min_matches):
            th = np.concatenate([_rotvec(E[vi][0]), E[vi][1]])
            try:
                d = -np.linalg.solve(H[vi] + np.diag(prior), b[vi] + prior * th)
            except np.linalg.LinAlgError:
                continue
            dR = rotvec_to_matrix(d[:3])
            E[vi] = (dR @ E[vi][0], dR @ E[vi][1] + d[3:])
            views.R_cr[vi] = E[vi][0] @ R0[vi]
            views.t_cr[vi] = E[vi][0] @ t0[vi] + E[vi][1]
    return E


def _view_scales(o: RefineOptions) -> np.ndarray:
    """(4,) px, the Cauchy scales of the per-view pose fit (3 px -> scale_px)."""
    return np.geomspace(3.0, o.scale_px, 4)


def refine_view_pose(
    observation: Observation,
    instances: Sequence[Instance3D],
    options: RefineOptions = DEFAULT_REFINE,
) -> tuple[np.ndarray, float]:
    """One view's own pose correction (`_fit_views`) against fixed 3D instances (already
    refined): observation (T_robot_camera, intr, {instance id: (centreline px, confidence) or
    runs}) -> (corrected T_robot_camera (4, 4), the 90th percentile of how far it moves the
    instances' matched projections, px; 0.0 and the pose unchanged with fewer than
    min_matches matches). Uses options' matching and view_sigma_* fields."""
    o = options
    insts = list(instances)
    views = _Views([observation], [int(i.id) for i in insts], o.min_confidence)
    cur = {
        i.id: resample_by_spacing(np.asarray(i.centreline_robot, float), o.sample_spacing_m)
        for i in insts
    }
    eye = np.eye(3)
    before = _residuals(views, cur, eye, np.zeros(3), o.fine_gate_px, grad=False)
    if sum(len(x[3]) for x in before) < o.min_matches:
        return as_transform(observation[0]).copy(), 0.0
    _fit_views(views, cur, eye, np.zeros(3), _view_scales(o), o=o)
    T = invert_transform(make_transform(views.R_cr[0], views.t_cr[0]))
    T0 = as_transform(observation[0])
    intr = observation[1]
    moved = []
    for _, iid, idx, *_ in before:
        X = cur[iid][idx]
        a, _ = project_camera_points(transform_points(invert_transform(T0), X), intr)
        b, _ = project_camera_points(transform_points(invert_transform(T), X), intr)
        moved.append(np.linalg.norm(a - b, axis=1))
    return T, float(np.percentile(np.concatenate(moved), 90))


def _checked_instances(instances: Sequence[Instance3D]) -> list[Instance3D]:
    """The instances as a list; ValueError for repeated ids or a centreline that is not a
    finite (N >= 2, 3) array."""
    insts = list(instances)
    ids = [int(i.id) for i in insts]
    if len(set(ids)) != len(ids):
        raise ValueError("instances: ids must be unique")
    for inst in insts:
        C = np.asarray(inst.centreline_robot, float)
        if C.ndim != 2 or C.shape[1] != 3 or len(C) < 2 or not np.all(np.isfinite(C)):
            raise ValueError(f"instances[{inst.id}].centreline_robot: expected finite (N>=2, 3)")
    return insts


def _unchanged(insts, views: _Views, reason: str, rms_before=None) -> RefineResult:
    """The input as a RefineResult (a fallback): instances and poses as given, `reason`."""
    V = views.n
    eye = np.eye(4)
    nan = np.full(V, np.nan)
    rms = nan if rms_before is None else rms_before
    return RefineResult(
        [
            Instance3D(i.id, np.asarray(i.centreline_robot, float).copy(), i.diameter_m)
            for i in insts
        ],
        eye.copy(),
        eye.copy(),
        [
            invert_transform(make_transform(R, t))
            for R, t in zip(views.R_cr, views.t_cr, strict=True)
        ],
        rms,
        rms,
        nan,
        float("nan"),
        np.zeros(V, bool),
        0.0,
        0,
        reason,
    )


def dense_centreline(centreline_robot: np.ndarray, spacing_m: float) -> np.ndarray:
    """(N, 3) m centreline points -> (S, 3) m samples every spacing_m along a 3D interpolating
    spline through them (a straight line for N <= 2): the curve the refinement starts from,
    and the one the 3D view draws as the labelling's centreline."""
    C = np.asarray(centreline_robot, float)
    dense = smooth_polyline(C, spacing_px=spacing_m) if len(C) > 2 else C
    return resample_by_spacing(dense, spacing_m)


def _dense_samples(insts, spacing_m: float) -> dict[int, np.ndarray]:
    """{iid: (S, 3) m} samples every spacing_m along a 3D interpolating spline through each
    instance's (N, 3) m centreline points (`dense_centreline`)."""
    return {inst.id: dense_centreline(inst.centreline_robot, spacing_m) for inst in insts}


def _point_stage(views, stage: _RigidStage, rig, diam, o: RefineOptions):
    """(b), with (c) first where estimate_views: rig ({iid: (S, 3) m} rigidly corrected
    samples) -> (offsets {iid: (S, 3) m}, R_D, t_D, the (V,) E_v (R, t) pairs). The E_v are
    fitted against the curves of a short per-point refinement (the touches' errors mostly
    gone; a full one also bends the curves towards the poses' errors, and the views' fits
    then leave more of them), then the offsets again, with them, from the rigid fit's D;
    views left out as failed keep their poses."""
    R_D, t_D, used = stage.rig.R_D, stage.rig.t_D, stage.view_used
    E = [(np.eye(3), np.zeros(3))] * views.n
    if not o.refine_points:
        return {k: np.zeros_like(v) for k, v in rig.items()}, R_D, t_D, E
    if o.estimate_views:
        pre, R_Dp, t_Dp = _refine_points(
            views, used, rig, diam, R_D=R_D, t_D=t_D, o=o, iterations=o.view_point_iterations
        )
        cur = {k: rig[k] + pre[k] for k in rig}
        E = _fit_views(views.only(used), cur, R_Dp, t_Dp, _view_scales(o), o=o)
    offsets, R_D, t_D = _refine_points(
        views, used, rig, diam, R_D=R_D, t_D=t_D, o=o, iterations=o.point_iterations
    )
    return offsets, R_D, t_D, E


def _output_instances(insts, rig, offsets, T_G: np.ndarray, refine_points: bool):
    """The refined Instance3D: the rigidly corrected samples rig plus their offsets ({iid:
    (S, 3) m}), or without refine_points the input centrelines moved by G (T_G (4, 4))."""
    out = []
    for inst in insts:
        if refine_points:
            C = rig[inst.id] + offsets[inst.id]
        else:
            C = transform_points(T_G, np.asarray(inst.centreline_robot, float))
        out.append(Instance3D(inst.id, C, inst.diameter_m))
    return out


def _refined_result(
    views,
    insts,
    out_insts,
    stage: _RigidStage,
    T_G,
    *,
    offsets,
    R_D,
    t_D,
    E,
    o: RefineOptions,
    t_start: float,
) -> RefineResult:
    """The refined instances' RefineResult: residuals after, refined poses, the stats."""
    scale = max(o.scale_px, 3.0)
    final = {
        inst.id: np.asarray(c.centreline_robot) for inst, c in zip(insts, out_insts, strict=True)
    }
    res = _residuals(views, final, R_D, t_D, o.gate_px, grad=False)
    rms_after, frac = _view_rms(res, views.n, scale)
    rall = np.concatenate([x[3] for x in res] or [np.zeros(0)])
    inl = float(np.mean(np.abs(rall) < 3 * scale)) if rall.size else float("nan")
    T_D = make_transform(R_D, t_D)
    iD = invert_transform(T_D)
    poses = [
        invert_transform(make_transform(R, t)) @ iD
        for R, t in zip(views.R_cr, views.t_cr, strict=True)
    ]
    maxoff = max(
        (float(np.linalg.norm(o_, axis=1).max()) for o_ in offsets.values() if len(o_)), default=0.0
    )
    rig = stage.rig
    return RefineResult(
        out_insts,
        T_G,
        T_D,
        poses,
        rms_after,
        stage.rms_before,
        frac,
        inl,
        stage.view_used,
        maxoff,
        int(rall.size),
        None,
        {
            "rigid_rotation_deg": rotation_angle_deg(rig.R_G),
            "rigid_translation_m": float(
                np.linalg.norm(T_G[:3, 3] - (rig.centre - rig.R_G @ rig.centre))
            ),
            "camera_rotation_deg": rotation_angle_deg(R_D),
            "camera_translation_m": float(np.linalg.norm(t_D)),
            "view_rotation_deg": [rotation_angle_deg(R) for R, _ in E],
            "view_translation_m": [float(np.linalg.norm(t)) for _, t in E],
            "refine_ms": 1000 * (time.perf_counter() - t_start),
        },
    )


def refine_instances(
    observations: Sequence[Observation],
    instances: Sequence[Instance3D],
    options: RefineOptions = DEFAULT_REFINE,
) -> RefineResult:
    """Re-estimate the 3D instances (and a common camera correction) from corrected 2D lines.

    observations: per view (T_robot_camera (4, 4), intr, {instance_id: (centreline_px (K, 2),
    confidence (K,)) or a list of such runs}); points with confidence < min_confidence are not
    used. instances: Instance3D with (N, 3) m robot-frame centrelines. Returns a RefineResult
    whose instances are dense (sample_spacing_m) refined centrelines. The stages (module
    docstring): dense samples -> (a) rigid G and D (`_rigid_stage`; the input stands when they
    move some point by more than max_translation_m as a camera sees it) -> (c) per-view poses
    and (b) per-point offsets (`_point_stage`) -> the residuals after (`_refined_result`)."""
    o = options
    insts = _checked_instances(instances)
    t_start = time.perf_counter()
    views = _Views(observations, [int(i.id) for i in insts], o.min_confidence)
    if not insts or views.n == 0:
        return _unchanged(insts, views, "no instances or no views")
    base = _dense_samples(insts, o.sample_spacing_m)
    stage = _rigid_stage(views, insts, base, o)
    if stage.fallback is not None:
        return _unchanged(insts, views, stage.fallback, stage.rms_before)
    T_G = stage.rig.transform()
    rig = {k: transform_points(T_G, v) for k, v in base.items()}
    diam = {i.id: i.diameter_m for i in insts}
    offsets, R_D, t_D, E = _point_stage(views, stage, rig, diam, o)
    out_insts = _output_instances(insts, rig, offsets, T_G, o.refine_points)
    return _refined_result(
        views,
        insts,
        out_insts,
        stage,
        T_G,
        offsets=offsets,
        R_D=R_D,
        t_D=t_D,
        E=E,
        o=o,
        t_start=t_start,
    )
