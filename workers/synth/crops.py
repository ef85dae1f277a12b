"""Synthetic training crops with known centreline column for the column corrector.

Two sources: (1) procedural patches: random curved tube-shaded DLOs (width 2-20 px) over random
backgrounds with clutter, distractor lines and other DLOs nearby / crossing, blur, noise, JPEG,
lighting and colour jitter; (2) GNN_DMLO synthetic renders (MIT) with projected 3D centrelines.
Each crop is cut with the same `extract_crops` as inference around a point on the DLO shifted
sideways by a known offset and with a known tangent error; label = true centreline column.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from models.corrector import CorrectorConfig
from models.polylines import polyline_tangents, resample_by_spacing
from workers.labeling.correction import extract_crops

GNN_K = np.array([[525.0, 0, 340.0], [0, 525.0, 230.0], [0, 0, 1]])


@dataclass
class CropBatch:
    """crops (N, S, S, 3) uint8, label column (N,) crop px, width_crop (N,) crop px, source (N,) int
    (0 procedural, 1 GNN_DMLO, 2 synth scenes), px_per_col (N,) source-image px per crop column."""

    crops: np.ndarray
    label: np.ndarray
    width_crop: np.ndarray
    source: np.ndarray
    px_per_col: np.ndarray


# ----------------------------------------------------------------------------- procedural


def _noise_field(rng: np.random.Generator, h: int, w: int, scale: float) -> np.ndarray:
    sh, sw = max(2, int(h / scale)), max(2, int(w / scale))
    small = rng.standard_normal((sh, sw)).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def _background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    kind = rng.choice(
        ["flat", "noise", "board", "dark", "stripes", "clutter"],
        p=[0.12, 0.25, 0.18, 0.15, 0.1, 0.2],
    )
    base = rng.uniform(0, 255, 3).astype(np.float32)
    if kind == "board":
        base = rng.uniform(170, 255) + rng.uniform(-15, 15, 3)
    elif kind == "dark":
        base = rng.uniform(0, 50) + rng.uniform(-8, 8, 3)
    img = np.empty((h, w, 3), np.float32)
    img[:] = base
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    g = rng.uniform(-1, 1, 2) * rng.uniform(0, 60) / max(h, w)
    img += (g[0] * (xx - w / 2) + g[1] * (yy - h / 2))[..., None]
    if kind in ("noise", "clutter", "board"):
        for _ in range(rng.integers(1, 4)):
            sc = float(np.exp(rng.uniform(np.log(2), np.log(60))))
            amp = rng.uniform(3, 35 if kind != "board" else 10)
            f = _noise_field(rng, h, w, sc)
            col = rng.uniform(0.3, 1.0, 3) if rng.random() < 0.5 else np.ones(3)
            img += amp * f[..., None] * col
    if kind == "stripes":
        th = rng.uniform(0, np.pi)
        per = rng.uniform(3, 40)
        ph = (np.cos(th) * xx + np.sin(th) * yy) / per * 2 * np.pi
        ph += 2.0 * _noise_field(rng, h, w, 20)
        img += rng.uniform(5, 40) * np.sin(ph)[..., None] * rng.uniform(0.5, 1, 3)
    if kind == "clutter" or rng.random() < 0.3:
        for _ in range(rng.integers(1, 8)):
            col = tuple(float(c) for c in rng.uniform(0, 255, 3))
            c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            r = rng.random()
            if r < 0.4:
                ax = (int(rng.integers(3, max(4, w // 3))), int(rng.integers(3, max(4, h // 3))))
                cv2.ellipse(img, c, ax, float(rng.uniform(0, 180)), 0, 360, col, -1, cv2.LINE_AA)
            elif r < 0.7:
                p2 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
                cv2.rectangle(img, c, p2, col, -1)
            else:  # straight distractor lines (edges, text strokes, tape)
                p2 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
                cv2.line(img, c, p2, col, int(rng.integers(1, 4)), cv2.LINE_AA)
    return img


def _random_curve(
    rng: np.random.Generator,
    p0: np.ndarray,
    theta: float,
    length: float,
    curv_max: float,
    *,
    step: float = 0.5,
) -> np.ndarray:
    """Curve through p0 with direction theta at p0, arc length 2*length, smooth random curvature."""
    n = int(length / step)
    s = np.arange(-n, n + 1) * step
    k0 = rng.uniform(-curv_max, curv_max)
    k1 = rng.uniform(-curv_max, curv_max) / max(length, 1)
    kn = curv_max * 0.5 * np.interp(s, np.linspace(-length, length, 6), rng.uniform(-1, 1, 6))
    kappa = k0 + k1 * s + kn
    ang = np.cumsum(kappa) * step
    ang -= ang[n]
    ang += theta
    d = np.stack([np.cos(ang), np.sin(ang)], axis=1) * step
    pts = np.cumsum(d, axis=0)
    pts -= pts[n]
    return pts + p0


def _draw_tube(
    rng: np.random.Generator,
    img: np.ndarray,
    curve: np.ndarray,
    width: float,
    *,
    shadow: bool = True,
) -> None:
    """Tube-shaded DLO of `width` px along `curve` (N, 2) drawn into img (H, W, 3) float."""
    h, w = img.shape[:2]
    r = width / 2.0
    lo = np.floor(curve.min(0) - r - 3).astype(int).clip(0, [w - 1, h - 1])
    hi = np.ceil(curve.max(0) + r + 3).astype(int).clip(0, [w - 1, h - 1])
    if (hi <= lo).any():
        return
    keep = ((curve >= -r - 4) & (curve <= np.array([w, h]) + r + 4)).all(axis=1)
    if keep.sum() < 2:
        return
    k0, k1 = np.flatnonzero(keep)[[0, -1]]
    curve = curve[k0 : k1 + 1]
    band = np.zeros((h, w), np.uint8)
    cv2.polylines(
        band,
        [np.round(curve * 4).astype(np.int32)],
        False,
        1,
        int(np.ceil(width)) + 5,
        cv2.LINE_8,
        shift=2,
    )
    yy, xx = np.nonzero(band)
    if len(yy) == 0:
        return
    q = np.stack([xx, yy], axis=1).astype(np.float64)
    tree = cKDTree(curve)
    dist, idx = tree.query(q, distance_upper_bound=r + 2.0)
    m = np.isfinite(dist)
    if not m.any():
        return
    q, idx = q[m], idx[m]
    tg = polyline_tangents(curve)[idx]
    rel = q - curve[idx]
    sd = rel[:, 0] * tg[:, 1] - rel[:, 1] * tg[:, 0]  # signed distance (px)
    along = np.abs(rel[:, 0] * tg[:, 0] + rel[:, 1] * tg[:, 1])
    ad = np.hypot(np.abs(sd), np.maximum(along - 0.5, 0))
    alpha = np.clip(r + 0.5 - ad, 0, 1)
    yi, xi = yy[m], xx[m]
    if shadow and rng.random() < 0.65:
        if rng.random() < 0.6:  # soft contact shadow right beside the DLO (real photos)
            off = rng.uniform(-1, 1, 2) * rng.uniform(0.05, 0.5) * width
        else:
            off = rng.uniform(-1, 1, 2) * rng.uniform(0, 1.2) * width
        sh = np.zeros((h, w), np.float32)
        pts = np.round((curve + off) * 4).astype(np.int32)
        cv2.polylines(sh, [pts], False, 1.0, max(1, int(round(width))), cv2.LINE_AA, shift=2)
        sh = cv2.GaussianBlur(sh, (0, 0), rng.uniform(0.8, 0.4 * width + 1.5))
        img *= (1 - rng.uniform(0.2, 0.6) * sh)[..., None]
    x = np.clip(sd / max(r, 0.5), -1, 1)
    nz = np.sqrt(np.clip(1 - x**2, 0, 1))
    lx = rng.uniform(-0.8, 0.8)
    lz = np.sqrt(1 - lx**2)
    albedo = rng.uniform(0, 255, 3)
    if rng.random() < 0.15:  # grey/black/white cables are common
        albedo = np.full(3, rng.uniform(0, 255))
    flat = rng.random() < 0.2
    amb = rng.uniform(0.3, 0.7)
    diffuse = np.clip(lx * x + lz * nz, 0, 1)
    shade = amb + (1 - amb) * diffuse if not flat else np.full_like(x, 1.0)
    if rng.random() < 0.3:  # darker rim / outline
        shade = shade * (1 - rng.uniform(0.2, 0.6) * np.abs(x) ** rng.uniform(2, 6))
    col = shade[:, None] * albedo[None, :]
    if rng.random() < 0.3:  # surface texture noise (braid, dirt, JPEG-like blotches)
        col = col * (1 + rng.uniform(0.03, 0.15) * rng.standard_normal((len(col), 1)))
    if rng.random() < 0.6:  # specular highlight
        hx = 2 * diffuse * nz - lz  # reflection z-component towards viewer
        spec = rng.uniform(40, 200) * np.clip(hx, 0, 1) ** rng.uniform(8, 60)
        col += spec[:, None]
    if rng.random() < 0.15:  # stripes / braid texture along the cable
        s_idx = idx.astype(np.float64) * 0.5
        per = rng.uniform(2, 15)
        col *= (1 - 0.25 * (np.sin(s_idx / per * 2 * np.pi + sd) > 0))[:, None]
    a = alpha[:, None]
    img[yi, xi] = img[yi, xi] * (1 - a) + col * a


def _photometric(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """float image -> uint8 with blur, noise, gains, gamma, JPEG."""
    if rng.random() < 0.6:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.3))
    img = img * rng.uniform(0.6, 1.3) * rng.uniform(0.85, 1.15, 3) + rng.uniform(-30, 30)
    img = np.clip(img, 0, 255)
    if rng.random() < 0.3:
        img = 255.0 * (img / 255.0) ** rng.uniform(0.6, 1.6)
    if rng.random() < 0.7:
        img = img + rng.normal(0, rng.uniform(1, 9), img.shape)
    out = np.clip(img, 0, 255).astype(np.uint8)
    if rng.random() < 0.5:
        ok, enc = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(35, 95))])
        if ok:
            out = cv2.imdecode(enc, cv2.IMREAD_UNCHANGED)
    return out


def _label_column(
    curve: np.ndarray,
    centre_idx: int,
    q: np.ndarray,
    n: np.ndarray,
    t: np.ndarray,
    *,
    win: float,
    crop: int,
) -> float | None:
    """Crop column where `curve` crosses the crop centre row (nearest crossing to centre_idx)."""
    rel = curve - q
    along = rel @ t
    sgn = np.sign(along)
    cross = np.flatnonzero(sgn[:-1] * sgn[1:] <= 0)
    if len(cross) == 0:
        return None
    i = cross[np.argmin(np.abs(cross - centre_idx))]
    a0, a1 = along[i], along[i + 1]
    f = 0.0 if a1 == a0 else a0 / (a0 - a1)
    p = curve[i] + f * (curve[i + 1] - curve[i])
    col = ((p - q) @ n) * crop / win + (crop - 1) / 2.0
    return float(col)


def _other_dlos(
    rng: np.random.Generator,
    c0: np.ndarray,
    theta: float,
    *,
    size: int,
    width: float,
    win: float,
    scale: float,
) -> list[tuple[np.ndarray, float]]:
    """0-3 other DLOs around the main one (centre c0 px, heading theta rad) on a size x size px
    canvas: parallel neighbours, crossings, random -> [(curve (K, 2) px, width px)]."""
    P, f = size, scale
    others = []
    for _ in range(int(rng.choice([0, 1, 2, 3], p=[0.3, 0.35, 0.25, 0.1]))):
        w2 = (
            f * float(np.exp(rng.uniform(np.log(2.0), np.log(20.0))))
            if rng.random() < 0.5
            else width * rng.uniform(0.7, 1.3)
        )
        mode = rng.random()
        nrm = np.array([np.sin(theta), -np.cos(theta)])
        if mode < 0.45:  # parallel neighbour at a gap
            gap = rng.uniform(0.3, 3.0) * width + rng.uniform(0, 0.3) * win
            p = c0 + rng.choice([-1, 1]) * (width / 2 + w2 / 2 + gap) * nrm
            th = theta + rng.normal(0, 0.2)
        elif mode < 0.75:  # crossing
            p = c0 + rng.uniform(-0.5, 0.5) * win * np.array([np.cos(theta), np.sin(theta)])
            th = theta + rng.uniform(0.4, np.pi - 0.4)
        else:
            p = rng.uniform(0, P, 2)
            th = rng.uniform(0, 2 * np.pi)
        others.append((_random_curve(rng, p, th, P, min(0.5 / w2, 3.0 / win) * rng.random()), w2))
    return others


def procedural_crops(
    rng: np.random.Generator,
    n: int,
    *,
    config: CorrectorConfig | None = None,
    max_offset_frac: float = 0.35,
    max_angle_deg: float = 15.0,
    neg_frac: float = 0.0,
) -> CropBatch:
    """n procedural crops (see module doc). Offsets up to +-max_offset_frac * window (px);
    a fraction neg_frac are 'beyond the end' crops (label -1: no centreline on the centre row)."""
    cfg = config or CorrectorConfig()
    S = cfg.crop_size
    crops = np.empty((n, S, S, 3), np.uint8)
    labels = np.empty(n, np.float32)
    wcrop = np.empty(n, np.float32)
    ppc = np.empty(n, np.float32)
    k = 0
    while k < n:
        width = float(np.exp(rng.uniform(np.log(2.0), np.log(20.0))))
        w_est = width * float(np.exp(rng.normal(0, 0.18)))
        win = float(cfg.window_px(w_est))
        ppc_k = win / S
        # render directly at the resolution the crop samples (inference uses a pyramid level there)
        f = min(1.0, 1.5 * S / win)
        width, w_est, win = width * f, w_est * f, win * f
        P = int(np.ceil(win * 1.45)) + 6
        img = _background(rng, P, P)
        c0 = np.array([(P - 1) / 2, (P - 1) / 2]) + rng.uniform(-2, 2, 2)
        theta = rng.uniform(0, 2 * np.pi)
        curv = min(0.5 / width, 3.0 / win) * rng.uniform(0, 1) ** 2 * 1.5
        main = _random_curve(rng, c0, theta, P, curv)
        centre_idx = (len(main) - 1) // 2
        negative = rng.random() < neg_frac
        if negative:  # the DLO ends before the crop centre row: target 'no centreline here'
            gap = rng.uniform(0.5 * width + 2.0, 0.45 * win)
            main = main[: max(centre_idx - int(gap / 0.5), 2)]
        others = _other_dlos(rng, c0, theta, size=P, width=width, win=win, scale=f)
        order = list(range(len(others) + 1))
        rng.shuffle(order)
        for o in order:
            if o == len(others):
                _draw_tube(rng, img, main, width)
            else:
                _draw_tube(rng, img, others[o][0], others[o][1])
        u8 = _photometric(rng, img)
        t_true = polyline_tangents(main)[min(centre_idx, len(main) - 1)]
        ang = np.deg2rad(rng.uniform(-max_angle_deg, max_angle_deg))
        ca, sa = np.cos(ang), np.sin(ang)
        t = np.array([ca * t_true[0] - sa * t_true[1], sa * t_true[0] + ca * t_true[1]])
        if rng.random() < 0.5:
            t = -t
        nvec = np.array([t[1], -t[0]])
        off = rng.uniform(-max_offset_frac, max_offset_frac) * win
        if rng.random() < 0.3:
            off *= 0.3
        if negative:
            q = c0 + off * nvec
            lab = -1.0
        else:
            q = main[centre_idx] + off * nvec + rng.uniform(-0.1, 0.1) * win * t
            lab = _label_column(main, centre_idx, q, nvec, t, win=win, crop=S)
            if lab is None or not (1.0 <= lab <= S - 2.0):
                continue
        crops[k] = extract_crops(u8, q[None], t[None], np.array([win]), crop_size=S)[0]
        labels[k] = lab
        wcrop[k] = width * S / win
        ppc[k] = ppc_k
        k += 1
    return CropBatch(crops, labels, wcrop, np.zeros(n, np.int64), ppc)


# ----------------------------------------------------------------------------- GNN_DMLO renders


def load_gnn_dmlo(root: Path) -> list[dict]:
    """Converted GNN_DMLO synthetic renders -> [{image, curves: [(K, 2) px], widths}]."""
    out = []
    for cp in sorted(Path(root).glob("*_color.png")):
        stem = cp.name[: -len("_color.png")]
        img = cv2.cvtColor(cv2.imread(str(cp), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        lab = cv2.imread(str(cp.parent / f"{stem}_instances.png"), cv2.IMREAD_UNCHANGED)
        pose = np.loadtxt(cp.parent / f"{stem}_pose.txt")
        curves3d = json.loads((cp.parent / f"{stem}_curves3d.json").read_text())
        T_cw = np.linalg.inv(pose)
        fg = lab != lab.max()
        dt = cv2.distanceTransform(fg.astype(np.uint8), cv2.DIST_L2, 5)
        curves, widths = [], []
        for pts in curves3d.values():
            p = np.asarray(pts, float)
            pc = (T_cw[:3, :3] @ p.T + T_cw[:3, 3:4]).T
            if (pc[:, 2] <= 0).any():
                continue
            uv = (GNN_K @ pc.T).T
            uv = uv[:, :2] / uv[:, 2:3]
            dense = resample_by_spacing(uv, 0.5)
            inside = (
                (dense[:, 0] >= 0)
                & (dense[:, 0] < img.shape[1] - 1)
                & (dense[:, 1] >= 0)
                & (dense[:, 1] < img.shape[0] - 1)
            )
            if inside.sum() < 20:
                continue
            ui = np.round(dense[inside]).astype(int)
            wv = 2 * dt[ui[:, 1], ui[:, 0]]
            wv = wv[wv > 0]
            if len(wv) < 10:
                continue
            curves.append(dense)
            widths.append(float(np.median(wv)))
        out.append({"image": img, "curves": curves, "widths": widths})
    return out


def render_crops(
    rng: np.random.Generator,
    scenes: list[dict],
    n: int,
    *,
    config: CorrectorConfig | None = None,
    max_offset_frac: float = 0.35,
    max_angle_deg: float = 15.0,
    source_id: int = 1,
) -> CropBatch:
    """n crops from rendered scenes ({image, curves (K,2) px dense, widths}) with photometric
    augmentation of each crop's neighbourhood."""
    cfg = config or CorrectorConfig()
    S = cfg.crop_size
    crops = np.empty((n, S, S, 3), np.uint8)
    labels = np.empty(n, np.float32)
    wcrop = np.empty(n, np.float32)
    ppc = np.empty(n, np.float32)
    k = 0
    items = [(i, j) for i, sc in enumerate(scenes) for j in range(len(sc["curves"]))]
    if not items:
        raise ValueError("scenes: no usable curves")
    while k < n:
        i, j = items[int(rng.integers(len(items)))]
        sc = scenes[i]
        curve, width = sc["curves"][j], sc["widths"][j]
        img0 = sc["image"]
        ci = int(rng.integers(10, len(curve) - 10))
        w_est = width * float(np.exp(rng.normal(0, 0.18)))
        win = float(cfg.window_px(w_est))
        t_true = polyline_tangents(curve)[ci]
        ang = np.deg2rad(rng.uniform(-max_angle_deg, max_angle_deg))
        ca, sa = np.cos(ang), np.sin(ang)
        t = np.array([ca * t_true[0] - sa * t_true[1], sa * t_true[0] + ca * t_true[1]])
        if rng.random() < 0.5:
            t = -t
        nvec = np.array([t[1], -t[0]])
        off = rng.uniform(-max_offset_frac, max_offset_frac) * win
        q = curve[ci] + off * nvec
        lab = _label_column(curve, ci, q, nvec, t, win=win, crop=S)
        if lab is None or not (1.0 <= lab <= S - 2.0):
            continue
        # local patch, augmented like the procedural crops
        P = int(np.ceil(win * 0.8)) + 4
        x0, y0 = int(max(q[0] - P, 0)), int(max(q[1] - P, 0))
        x1, y1 = int(min(q[0] + P + 1, img0.shape[1])), int(min(q[1] + P + 1, img0.shape[0]))
        if x1 - x0 < 8 or y1 - y0 < 8:
            continue
        patch = _photometric(rng, img0[y0:y1, x0:x1].astype(np.float32))
        crops[k] = extract_crops(
            patch, (q - [x0, y0])[None], t[None], np.array([win]), crop_size=S
        )[0]
        labels[k] = lab
        wcrop[k] = width * S / win
        ppc[k] = win / S
        k += 1
    return CropBatch(crops, labels, wcrop, np.full(n, source_id, np.int64), ppc)


def concat(batches: list[CropBatch]) -> CropBatch:
    """Concatenate crop batches."""
    return CropBatch(
        *(
            np.concatenate([getattr(b, f) for b in batches])
            for f in ("crops", "label", "width_crop", "source", "px_per_col")
        )
    )


# ----------------------------------------------------------------------------- synthetic scenes


def scene_views(
    seeds: list[int],
    *,
    n_views: int = 2,
    min_run: int = 40,
    visible_only: bool = False,
    **scene_kwargs,
) -> list[dict]:
    """Views of workers.synth.scene scenes -> [{image, curves: [(K, 2) px, 0.5 px apart], widths,
    masks: [(H, W) bool visible GT], dlo: [index]}] with true projected centrelines.
    visible_only keeps only centreline runs on the DLO's visible mask (for benchmarks)."""
    from workers.labeling.projection import project_visible
    from workers.synth.scene import make_scene

    out = []
    for seed in seeds:
        sc = make_scene(int(seed), n_views=n_views, **scene_kwargs)
        intr = sc.intrinsics
        fx = float(getattr(intr, "fx", 700.0))
        for i in range(sc.n_views):
            view = sc.render(i)
            masks = np.asarray(view.masks)
            curves, widths, dl = [], [], []
            for k, dlo in enumerate(sc.dlos):
                uv, z, runs = project_visible(dlo.centreline_robot, sc.T_robot_camera(i), intr)
                for run in runs:
                    if len(run) < min_run:
                        continue
                    p = uv[run]
                    w = fx * dlo.diameter_m / float(np.median(z[run]))
                    if visible_only:
                        ui = np.round(p).astype(int)
                        ui[:, 0] = ui[:, 0].clip(0, masks.shape[2] - 1)
                        ui[:, 1] = ui[:, 1].clip(0, masks.shape[1] - 1)
                        vis = cv2.dilate(masks[k].astype(np.uint8), np.ones((3, 3), np.uint8))
                        on = vis[ui[:, 1], ui[:, 0]] > 0
                        from workers.labeling.projection import runs_from_mask

                        sub = [r for r in runs_from_mask(on) if len(r) >= min_run // 2]
                    else:
                        sub = [np.arange(len(p))]
                    for r in sub:
                        d = resample_by_spacing(p[r], 0.5)
                        if len(d) >= 30:
                            curves.append(d)
                            widths.append(w)
                            dl.append(k)
            out.append(
                {"image": view.rgb, "curves": curves, "widths": widths, "masks": masks, "dlo": dl}
            )
    return out
