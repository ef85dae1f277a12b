"""Synthetic DLO-WSL scenes: DLOs on a table, eye-in-hand views, GT masks, tracker keypoints."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from workers.labeling.geometry import (
    Intrinsics,
    invert_transform,
    make_transform,
    rotvec_to_matrix,
    transform_points,
)
from workers.labeling.trajectory import TrajectoryPose, ellipsoid_trajectory
from workers.synth.scene_render import raster_tube, table_texture

TEX_RES_M = 0.0008  # table texture resolution, m / px
TEX_SIZE_M = 1.4


@dataclass
class SceneDLO:
    """One DLO: dense true centreline (N, 3) m robot frame (1 mm spacing), diameter m, colour
    RGB, and the operator's touched points in the tracker frame (K, 3) m."""

    id: int
    centreline_robot: np.ndarray
    diameter_m: float
    color_rgb: tuple[int, int, int]
    keypoints_tracker: np.ndarray
    keypoints_robot_true: np.ndarray


@dataclass
class View:
    """A rendered view: RGB (H, W, 3) uint8 and per-DLO visible GT masks (n_dlos, H, W) bool."""

    rgb: np.ndarray
    masks: np.ndarray


def random_rotation(rng: np.random.Generator, angle_deg: float) -> np.ndarray:
    """(3, 3) rotation by angle_deg about a uniformly random axis."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return rotvec_to_matrix(axis * np.radians(angle_deg))


def perturb_transform(
    rng: np.random.Generator, T: np.ndarray, rot_deg: float, trans_m: float
) -> np.ndarray:
    """T @ dT with dT a rotation of exactly rot_deg (random axis) and a translation of trans_m."""
    if rot_deg == 0 and trans_m == 0:
        return T.copy()
    d = rng.normal(size=3)
    d = d / np.linalg.norm(d) * trans_m
    return make_transform(random_rotation(rng, rot_deg), np.zeros(3)) @ T + np.pad(
        d.reshape(3, 1), ((0, 1), (3, 0))
    )  # rotate about the robot origin, then shift


@dataclass
class Scene:
    """A synthetic labelling scene (all transforms (4, 4), SI units)."""

    seed: int
    intrinsics: Intrinsics
    T_flange_camera: np.ndarray
    T_flange_camera_believed: np.ndarray
    T_robot_tracker: np.ndarray
    T_robot_tracker_believed: np.ndarray
    dlos: list[SceneDLO]
    poses: list[TrajectoryPose]
    table_z: float = 0.0
    light: dict = field(default_factory=dict)
    _texture: np.ndarray | None = field(default=None, repr=False)
    _tex_origin: np.ndarray | None = field(default=None, repr=False)
    _undist: np.ndarray | None = field(default=None, repr=False)
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def n_views(self) -> int:
        """Number of views."""
        return len(self.poses)

    def T_robot_camera(self, i: int) -> np.ndarray:
        """True camera pose of view i."""
        return self.poses[i].T_robot_camera

    def T_robot_flange(self, i: int) -> np.ndarray:
        """Flange pose of view i (what the robot reports)."""
        return self.poses[i].T_robot_flange

    def T_robot_camera_believed(self, i: int) -> np.ndarray:
        """Camera pose the labeller computes: T_robot_flange @ believed T_flange_camera."""
        return self.poses[i].T_robot_flange @ self.T_flange_camera_believed

    def centreline_believed(self, k: int) -> np.ndarray:
        """(K, 3) robot m: DLO k's keypoints through the believed tracker calibration, lowered
        by diameter/2 (what the labeller would use as centreline)."""
        dlo = self.dlos[k]
        P = transform_points(self.T_robot_tracker_believed, dlo.keypoints_tracker)
        P[:, 2] -= dlo.diameter_m / 2
        return P

    def render(self, i: int) -> View:
        """Render view i (cached): RGB image and z-buffered visible GT masks."""
        if i not in self._cache:
            if len(self._cache) > 4:
                self._cache.pop(next(iter(self._cache)))
            self._cache[i] = _render_view(self, i)
        return self._cache[i]

    def image(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of view i."""
        return self.render(i).rgb

    def gt_masks(self, i: int) -> np.ndarray:
        """(n_dlos, H, W) bool visible masks of view i."""
        return self.render(i).masks

    def image_png(self, i: int) -> bytes:
        """PNG bytes of view i."""
        ok, buf = cv2.imencode(".png", cv2.cvtColor(self.image(i), cv2.COLOR_RGB2BGR))
        assert ok
        return buf.tobytes()


def _random_curve(
    rng: np.random.Generator, length: float, start: np.ndarray, heading: float, step: float = 0.001
) -> np.ndarray:
    """Smooth planar curve (N, 2) m of given length, curvature bounded (< 12 1/m)."""
    n = int(round(length / step)) + 1
    s = np.linspace(0, length, n)
    kappa = np.zeros(n)
    for _ in range(3):
        kappa += rng.uniform(-6, 6) * np.sin(
            2 * np.pi * s / rng.uniform(0.1, 0.5) + rng.uniform(0, 6.3)
        )
    kappa = np.clip(kappa, -12, 12)
    theta = heading + np.concatenate([[0.0], np.cumsum(kappa[:-1] * np.diff(s))])
    xy = start + np.concatenate(
        [
            [[0.0, 0.0]],
            np.cumsum(
                np.stack([np.cos(theta[:-1]), np.sin(theta[:-1])], 1) * np.diff(s)[:, None], 0
            ),
        ]
    )
    return xy


def _drape(
    xy: np.ndarray, diameter: float, placed: list[tuple[np.ndarray, float]], table_z: float
) -> np.ndarray:
    """Heights (N,) of a new DLO draped over already placed ones (smooth bumps)."""
    base = table_z + diameter / 2
    z = np.full(len(xy), base)
    if not placed:
        return z
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    excess = np.zeros(len(xy))
    for P, d in placed:
        from scipy.spatial import cKDTree

        dist, j = cKDTree(P[:, :2]).query(xy, k=1)
        need = dist < (d + diameter) / 2 + 0.002
        req = P[j, 2] + (d + diameter) / 2 - base
        excess = np.maximum(excess, np.where(need, req, 0.0))
    idx = np.flatnonzero(excess > 0)
    if idx.size == 0:
        return z
    w = 0.015
    bump = np.max(
        excess[idx][None, :] * np.exp(-(((s[:, None] - s[idx][None, :]) / w) ** 2)), axis=1
    )
    return z + bump


def make_scene(  # noqa: PLR0913 - a scene generator's knobs, each keyword-only with a default
    seed: int,
    *,
    n_dlos: int | None = None,
    n_views: int = 12,
    image_size: tuple[int, int] = (960, 540),
    diameter_range: tuple[float, float] = (0.003, 0.012),
    length_range: tuple[float, float] = (0.2, 0.6),
    operator_error_m: float = 0.0,
    calib_error: tuple[float, float] = (0.0, 0.0),
    perturb_hand_eye: bool = False,
    keypoint_spacing_m: float = 0.02,
    distance_range: tuple[float, float] = (0.35, 0.6),
    distortion: bool = True,
    table_z: float = 0.0,
    pose_error: tuple[float, float] = (0.0, 0.0),
) -> Scene:
    """Random scene: 1-4 DLOs on the table (may cross), ellipsoidal eye-in-hand views, operator
    keypoints every keypoint_spacing_m with isotropic gaussian error, believed calibrations off by
    calib_error = (rot deg, trans m), and every view's flange pose as the robot reports it off
    the true one by pose_error = (rot deg, trans m), each view its own (random axis and
    direction, in the flange frame; drawn from a stream of their own, so a scene without them is
    the scene it was)."""
    if n_views < 1:
        raise ValueError("n_views: must be >= 1")
    rng = np.random.default_rng(seed)
    W, H = image_size
    f = rng.uniform(680, 820) * W / 960
    dist = (
        (
            rng.uniform(-0.15, 0.05),
            rng.uniform(-0.05, 0.1),
            rng.uniform(-1e-3, 1e-3),
            rng.uniform(-1e-3, 1e-3),
            0.0,
        )
        if distortion
        else (0.0,) * 5
    )
    intr = Intrinsics(
        W,
        H,
        f,
        f * rng.uniform(0.995, 1.005),
        (W - 1) / 2 + rng.uniform(-8, 8),
        (H - 1) / 2 + rng.uniform(-8, 8),
        dist,
    )
    T_fc = make_transform(
        random_rotation(rng, rng.uniform(1, 5))
        @ rotvec_to_matrix([0, 0, rng.uniform(-np.pi, np.pi)]),
        [rng.uniform(-0.04, 0.04), rng.uniform(-0.04, 0.04), rng.uniform(0.03, 0.1)],
    )
    T_rt = make_transform(
        rotvec_to_matrix([0, 0, rng.uniform(-np.pi, np.pi)])
        @ random_rotation(rng, rng.uniform(0, 10)),
        [rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), rng.uniform(0.5, 2.0)],
    )
    T_rt_bel = perturb_transform(rng, T_rt, calib_error[0], calib_error[1])
    T_fc_bel = (
        perturb_transform(rng, T_fc, calib_error[0], calib_error[1])
        if perturb_hand_eye
        else T_fc.copy()
    )
    centre = np.array([rng.uniform(0.4, 0.6), rng.uniform(-0.1, 0.1)])
    n = int(rng.integers(1, 5)) if n_dlos is None else int(n_dlos)
    placed: list[tuple[np.ndarray, float]] = []
    dlos = []
    for k in range(n):
        L = rng.uniform(*length_range)
        d = rng.uniform(*diameter_range)
        heading = rng.uniform(-np.pi, np.pi)
        mid = centre + rng.uniform(-0.06, 0.06, 2)
        xy = _random_curve(rng, L, np.zeros(2), heading)
        xy = xy - xy.mean(0) + mid
        z = _drape(xy, d, placed, table_z)
        P = np.column_stack([xy, z])
        placed.append((P, d))
        col = tuple(int(x) for x in rng.uniform(20, 235, 3))
        # operator touches the top every keypoint_spacing_m (ends included)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
        m = max(int(np.ceil(s[-1] / keypoint_spacing_m)), 1)
        sk = np.linspace(0, s[-1], m + 1)
        kp = np.stack([np.interp(sk, s, P[:, j]) for j in range(3)], 1)
        kp[:, 2] += d / 2
        kp_noisy = kp + rng.normal(0, operator_error_m, kp.shape) if operator_error_m > 0 else kp
        kp_tracker = transform_points(invert_transform(T_rt), kp_noisy)
        dlos.append(SceneDLO(k + 1, P, d, col, kp_tracker, kp))
    R = rng.uniform(*distance_range)
    axes = np.array([R, R, R]) * rng.uniform(0.95, 1.05, 3)
    zen0 = rng.uniform(0.0, 0.25)
    az0 = rng.uniform(-np.pi, np.pi)
    poses = ellipsoid_trajectory(
        np.array([centre[0], centre[1], table_z]),
        axes,
        (zen0, zen0 + rng.uniform(0.2, 0.5)),
        (az0, az0 + rng.uniform(np.pi, 2 * np.pi)),
        n_views,
        T_flange_camera=T_fc,
    )
    if pose_error[0] or pose_error[1]:
        prng = np.random.default_rng([seed, 7])
        reported = []
        for p in poses:
            d = prng.normal(size=3)
            dT = make_transform(
                random_rotation(prng, pose_error[0]), d / np.linalg.norm(d) * pose_error[1]
            )
            reported.append(TrajectoryPose(p.T_robot_camera, p.T_robot_flange @ dT))
        poses = reported
    light = {
        "dir": rng.normal(size=2),
        "ambient": rng.uniform(0.35, 0.5),
        "spec": rng.uniform(0.2, 0.5),
        "noise": rng.uniform(1.5, 4.0),
        "blur": rng.uniform(0.4, 0.9),
        "shadow": rng.uniform(0.2, 0.4),
        "grad": rng.uniform(-0.25, 0.25, 3),
    }
    light["dir"] /= np.linalg.norm(light["dir"])
    tex = table_texture(rng, int(TEX_SIZE_M / TEX_RES_M), TEX_RES_M)
    scene = Scene(
        seed,
        intr,
        T_fc,
        T_fc_bel,
        T_rt,
        T_rt_bel,
        dlos,
        poses,
        table_z,
        light,
        tex,
        centre - TEX_SIZE_M / 2,
    )
    return scene


def _undistorted_grid(intr: Intrinsics) -> np.ndarray:
    """(H*W, 2) normalised undistorted coords of every raw pixel centre."""
    v, u = np.mgrid[0 : intr.height, 0 : intr.width]
    pts = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64).reshape(-1, 1, 2)
    if np.any(intr.dist != 0):
        und = cv2.undistortPoints(
            pts,
            intr.K,
            intr.dist,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-7),
        )
        return und.reshape(-1, 2)
    p = pts.reshape(-1, 2)
    return np.stack([(p[:, 0] - intr.cx) / intr.fx, (p[:, 1] - intr.cy) / intr.fy], 1)


def _render_view(scene: Scene, i: int) -> View:
    intr = scene.intrinsics
    H, W = intr.height, intr.width
    if scene._undist is None:
        g = _undistorted_grid(intr)
        scene._undist = (np.ascontiguousarray(g[:, 0]), np.ascontiguousarray(g[:, 1]))
    rng = np.random.default_rng([scene.seed, i, 7])
    T_cr = invert_transform(scene.T_robot_camera(i))
    # table: homography from normalised image coords to table (x, y) at z = table_z
    Hn = np.column_stack([T_cr[:3, 0], T_cr[:3, 1], T_cr[:3, 2] * scene.table_z + T_cr[:3, 3]])
    Hinv = np.linalg.inv(Hn)
    xu0, xu1 = scene._undist
    q = [Hinv[j, 0] * xu0 + Hinv[j, 1] * xu1 + Hinv[j, 2] for j in range(3)]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = q[0] / q[2]
        Y = q[1] / q[2]
    hit = q[2] > 0  # ray hits the plane in front of the camera (sign: camera above table)
    mapx = ((X - scene._tex_origin[0]) / TEX_RES_M).astype(np.float32)
    mapy = ((Y - scene._tex_origin[1]) / TEX_RES_M).astype(np.float32)
    mapx[~hit] = -1e6
    img = cv2.remap(
        scene._texture,
        mapx.reshape(H, W),
        mapy.reshape(H, W),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(90, 90, 90),
    ).astype(np.float32)
    L = scene.light
    xx = (np.arange(W, dtype=np.float32) / W - 0.5)[None, :]
    yy = (np.arange(H, dtype=np.float32) / H - 0.5)[:, None]
    shade = (1.0 + L["grad"][0] * xx + L["grad"][1] * yy - L["grad"][2] * (xx**2 + yy**2)).astype(
        np.float32
    )
    # DLO rasters, far first
    rasters = []
    for k, dlo in enumerate(scene.dlos):
        Cc = transform_points(T_cr, dlo.centreline_robot)
        for r in raster_tube(Cc, dlo.diameter_m / 2, intr.K, intr.dist, (H, W)):
            rasters.append((k, r))
    # shadows on the table
    if rasters:
        sh = np.zeros((H, W), np.float32)
        for _, r in rasters:
            sh[r.pix_v, r.pix_u] = np.maximum(sh[r.pix_v, r.pix_u], r.coverage)
        off = L["dir"] * 4
        M = np.float32([[1, 0, -off[0]], [0, 1, -off[1]]])
        sh = cv2.GaussianBlur(cv2.warpAffine(sh, M, (W, H)), (0, 0), 3)
        img *= (1 - L["shadow"] * sh)[..., None]
    img *= shade[..., None]
    n = len(scene.dlos)
    zbuf = np.full((H, W), np.inf, np.float32)
    owner = np.full((H, W), -1, np.int16)
    ldir = L["dir"]
    for k, r in sorted(rasters, key=lambda kr: -float(np.median(kr[1].depth))):
        col = np.array(scene.dlos[k].color_rgb, np.float32)
        nz = np.sqrt(np.clip(1 - r.sigma**2, 0, 1))
        lam = np.clip(0.6 * nz + 0.5 * r.sigma * ldir[0], 0, 1)
        spec = L["spec"] * np.exp(-(((r.sigma + 0.35 * ldir[0]) / 0.18) ** 2)) * 255
        c = col[None, :] * (L["ambient"] + (1 - L["ambient"]) * lam)[:, None] + spec[:, None]
        # stripes along some DLOs (braided look) for texture
        if scene.dlos[k].id % 2 == 0:
            c *= (0.9 + 0.1 * np.sin(r.along * 0.9))[:, None]
        front = r.depth < zbuf[r.pix_v, r.pix_u]
        a = (r.coverage * front)[:, None]
        img[r.pix_v, r.pix_u] = img[r.pix_v, r.pix_u] * (1 - a) + c * a
        cov_ok = front & (r.coverage >= 0.5)
        zbuf[r.pix_v[front], r.pix_u[front]] = np.where(
            r.coverage[front] >= 0.5, r.depth[front], zbuf[r.pix_v[front], r.pix_u[front]]
        )
        owner[r.pix_v[cov_ok], r.pix_u[cov_ok]] = k
    masks = np.stack([owner == k for k in range(n)]) if n else np.zeros((0, H, W), bool)
    img = cv2.GaussianBlur(img, (0, 0), L["blur"])
    img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(L["noise"])
    rgb = np.clip(img, 0, 255).astype(np.uint8)
    return View(rgb, masks)


def make_single_image(seed: int, **kwargs) -> tuple[np.ndarray, np.ndarray, Scene]:
    """One rendered view (rgb, masks, scene) of a 1-view scene."""
    sc = make_scene(seed, n_views=1, **kwargs)
    v = sc.render(0)
    return v.rgb, v.masks, sc
