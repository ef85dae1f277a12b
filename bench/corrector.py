"""Benchmark of the CNN centreline corrector vs spline-only masks from shifted clicks.

Protocol (seeded): per DLO instance, 8-12 clicks (at least one per 50 px) along its true
centreline, ALL shifted 4 px to one
side of that DLO plus 1.5 px gaussian jitter; width = true mask area / centreline length.
spline-only: spline through the clicks drawn at that width; cnn: the corrector's output drawn with
its width; perfect: the true centreline drawn at that width (upper bound of the mask model).
Datasets: cables_dataset (simple + hard), mBEST S1-S3 (real photos, evaluation only; DLOs >= 5 px
wide), workers.synth.scene views and procedural scenes (unseen seeds), and `toy_renders`: another
project's cable renders (semantic_segmentation_toy, stone / grass / paper textures, research use,
evaluation only), whose one semantic mask per image is split into instances by colour
(`split_by_colour`; the image with two red cables is left out). Reports mean instance IoU
per dataset. The cables_dataset GT masks are offset ~1 px (mostly +x) from the cables in the photos
(a 1 px shift of a 7 px band alone costs ~0.2 IoU); `cables_dataset_registered` re-registers each
image's masks by a content-based search (`register_masks`) as a secondary figure.

Checks of the ground truth itself, independent of it and of the corrector:
`*_to_image_centre_px` (the median distance from the ground-truth and the corrected centrelines
to the DLO centre the photo shows, `image_centre_offsets`), `*_to_photo_edges_px` (the same to
the middle of the DLO's two edges in the photo, `photo_edge_offsets`), `iou_photo` (each true
centreline moved onto that middle, `photo_centreline`, drawn at the true width) and
`gt_to_photo_edges_after_affine_px` (what is left after the best affine map of each image,
`affine_residuals`). What they measured: docs/MEASUREMENTS.md.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import shortest_path

from models.polylines import polyline_tangents, resample_by_spacing
from workers.labeling.correction import load_default_corrector
from workers.labeling.masks import polyline_mask_2d
from workers.labeling.spline import CLICK_SIGMA_PX, label_spline


def peerdata_dir() -> Path:
    """Folder of the shared peer data (env DLOLAB_PEERDATA or ../shared/peerdata from the repo)."""
    env = os.environ.get("DLOLAB_PEERDATA")
    if env:
        return Path(env)
    return (Path(__file__).resolve().parents[1] / "../shared/peerdata").resolve()


def draw_mask(
    uv_px: np.ndarray, width_px: float | np.ndarray, shape: tuple[int, int]
) -> np.ndarray:
    """(K, 2) px centreline + width px -> (H, W) bool mask (pixel centres within width/2)."""
    return polyline_mask_2d(uv_px, width_px, shape)


def spline(points_px: np.ndarray, *, sigma_px: float | None = None) -> np.ndarray:
    """(M, 2) clicks -> (K, 2) dense spline (~1 px): the labelling pipeline's own (interpolating;
    approximating with sigma_px, the clicks' expected noise)."""
    return np.asarray(label_spline(points_px, spacing_px=1.0, sigma_px=sigma_px))


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two bool masks."""
    u = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / u) if u else 1.0


# ----------------------------------------------------------------------------- skeletons


def _zhang_suen(mask: np.ndarray) -> np.ndarray:
    """Zhang-Suen thinning of a bool mask -> bool skeleton."""
    img = np.pad(mask.astype(np.uint8), 1)
    while True:
        changed = False
        for step in (0, 1):
            p = img
            n = [
                np.roll(np.roll(p, dy, 0), dx, 1)
                for dy, dx in ((1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1), (0, 1), (1, 1))
            ]
            # neighbours P2..P9 clockwise from north: roll(+1,0) brings the pixel above down
            P2, P3, P4, P5, P6, P7, P8, P9 = n[0], n[1], n[2], n[3], n[4], n[5], n[6], n[7]
            B = sum(n)
            seq = [P2, P3, P4, P5, P6, P7, P8, P9, P2]
            A = sum(((seq[i] == 0) & (seq[i + 1] == 1)).astype(np.uint8) for i in range(8))
            if step == 0:
                c = (P2 * P4 * P6 == 0) & (P4 * P6 * P8 == 0)
            else:
                c = (P2 * P4 * P8 == 0) & (P2 * P6 * P8 == 0)
            rm = (p == 1) & (B >= 2) & (B <= 6) & (A == 1) & c
            if rm.any():
                img = img.copy()
                img[rm] = 0
                changed = True
        if not changed:
            break
    return img[1:-1, 1:-1].astype(bool)


def _crossing_number(skel: np.ndarray) -> np.ndarray:
    """Bool skeleton -> (H, W) number of 0->1 transitions around each pixel's 8-neighbourhood."""
    p = np.pad(skel.astype(np.int8), 1)
    seq = [
        np.roll(np.roll(p, dy, 0), dx, 1)[1:-1, 1:-1]
        for dy, dx in ((1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0))
    ]
    return sum(((seq[i] == 0) & (seq[i + 1] == 1)).astype(np.int8) for i in range(8))


def _longest_path(skel: np.ndarray) -> np.ndarray:
    """Bool skeleton (one component) -> (K, 2) px (u, v) ordered longest geodesic path."""
    vv, uu = np.nonzero(skel)
    n = len(vv)
    if n < 2:
        return np.stack([uu, vv], 1).astype(float)
    index = -np.ones(skel.shape, np.int64)
    index[vv, uu] = np.arange(n)
    rows, cols, wts = [], [], []
    h, w = skel.shape
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        v2, u2 = vv + dy, uu + dx
        ok = (v2 >= 0) & (v2 < h) & (u2 >= 0) & (u2 < w)
        j = np.full(n, -1)
        j[ok] = index[v2[ok], u2[ok]]
        m = j >= 0
        rows.append(np.flatnonzero(m))
        cols.append(j[m])
        wts.append(np.full(m.sum(), np.hypot(dy, dx)))
    r, c, wt = np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)
    g = coo_matrix((wt, (r, c)), shape=(n, n)).tocsr()
    d0 = shortest_path(g, directed=False, indices=0)
    d0[~np.isfinite(d0)] = -1
    a = int(np.argmax(d0))
    da, pred = shortest_path(g, directed=False, indices=a, return_predecessors=True)
    da[~np.isfinite(da)] = -1
    b = int(np.argmax(da))
    path = [b]
    while path[-1] != a and pred[path[-1]] >= 0:
        path.append(int(pred[path[-1]]))
    return np.stack([uu[path], vv[path]], 1).astype(float)


def centreline_pieces(mask: np.ndarray, *, min_len_px: float = 15.0) -> list[np.ndarray]:
    """Bool instance mask -> ordered centreline pieces [(K, 2) px], one per connected part."""
    lab, n = ndimage.label(mask, structure=np.ones((3, 3)))
    out = []
    objs = ndimage.find_objects(lab)
    for k in range(1, n + 1):
        sl = objs[k - 1]
        sub = lab[sl] == k
        if sub.sum() < 20:
            continue
        sub = cv2.morphologyEx(sub.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) > 0
        sk = _zhang_suen(sub)
        # split at junctions (crossings of the DLO with itself, skeleton spurs): each branch is a
        # simple curve; pixels within ~0.6 width of a junction are dropped
        junction = sk & (_crossing_number(sk) >= 3)
        if junction.any():
            dt = ndimage.distance_transform_edt(sub)
            w_est = 2.0 * float(np.median(dt[sk])) if sk.any() else 4.0
            rad = max(2, int(round(0.6 * w_est)))
            disc = (np.hypot(*np.mgrid[-rad : rad + 1, -rad : rad + 1]) <= rad).astype(np.uint8)
            sk = sk & ~(cv2.dilate(junction.astype(np.uint8), disc) > 0)
        sl2, n2 = ndimage.label(sk, structure=np.ones((3, 3)))
        for j in range(1, n2 + 1):
            p = _longest_path(sl2 == j)
            if len(p) < 2:
                continue
            p = p + [sl[1].start, sl[0].start]
            p = resample_by_spacing(p, 1.0)
            if len(p) >= 2 and np.linalg.norm(np.diff(p, axis=0), axis=1).sum() >= min_len_px:
                # light smoothing of the pixel staircase
                k_ = np.ones(5) / 5
                if len(p) > 7:
                    p = np.stack(
                        [
                            np.convolve(np.pad(p[:, i], 2, mode="edge"), k_, "valid")
                            for i in range(2)
                        ],
                        1,
                    )
                out.append(p)
    return out


# ----------------------------------------------------------------------------- datasets


def register_masks(
    image: np.ndarray, mask_all: np.ndarray, *, max_px: float = 2.0, step_px: float = 0.5
) -> tuple[float, float]:
    """Image (H, W, 3), union GT mask (H, W) -> (dx, dy) px shift of the mask that maximises the
    mean colour contrast (vs a 31 px median background) inside it. The cables_dataset masks sit
    ~1 px left of the cables in their photos; this measures that, independent of any corrector."""
    im = image.astype(np.float32)
    bg = cv2.medianBlur(image, 31).astype(np.float32)
    d = np.linalg.norm(im - bg, axis=2)
    m = mask_all.astype(np.float32)
    best = (-1.0, 0.0, 0.0)
    for dy in np.arange(-max_px, max_px + 1e-9, step_px):
        for dx in np.arange(-max_px, max_px + 1e-9, step_px):
            ms = ndimage.shift(m, (dy, dx), order=1)
            sc = float((d * ms).sum() / max(ms.sum(), 1.0))
            if sc > best[0]:
                best = (sc, float(dx), float(dy))
    return best[1], best[2]


def contrast_map(image: np.ndarray, *, background_px: int = 31) -> np.ndarray:
    """Image (H, W, 3) uint8 -> (H, W) float32 colour distance from a median-filtered
    background: high on a DLO, ~0 on the table around it."""
    bg = cv2.medianBlur(image, background_px).astype(np.float32)
    return np.linalg.norm(image.astype(np.float32) - bg, axis=2)


def _normals(uv: np.ndarray) -> np.ndarray:
    """A centreline's (K, 2) px unit normals (K, 2): its tangents turned by -90 degrees."""
    tg = polyline_tangents(np.asarray(uv, float))
    return np.stack([tg[:, 1], -tg[:, 0]], 1)


def _across(values: np.ndarray, uv: np.ndarray, offs: np.ndarray) -> np.ndarray:
    """(H, W, C) values sampled (bilinear) across a centreline (K, 2) px, along its normals at
    the offsets (S,) px -> (K, S, C)."""
    nrm = _normals(uv)
    pts = uv[:, None, :] + offs[None, :, None] * nrm[:, None, :]
    at = [pts[..., 1].ravel(), pts[..., 0].ravel()]
    return np.stack(
        [
            ndimage.map_coordinates(values[..., c], at, order=1, mode="nearest")
            for c in range(values.shape[2])
        ],
        -1,
    ).reshape(*pts.shape[:2], values.shape[2])


def image_centre_offsets(
    contrast: np.ndarray, centreline_px: np.ndarray, width_px: float, *, step_px: float = 0.25
) -> np.ndarray:
    """Signed distances (K,) px along the normal from each point of a centreline to the centre
    of the DLO as the photo shows it: the centroid of `contrast_map` across a +-width window
    (its minimum there subtracted). Independent of any ground truth and of the corrector; NaN
    where the window shows no contrast. Meaningful within about half a width of the DLO."""
    uv = np.asarray(centreline_px, float)
    if len(uv) < 2:
        return np.full(len(uv), np.nan)
    offs = np.arange(-width_px, width_px + 1e-9, step_px)
    prof = _across(contrast[..., None], uv, offs)[..., 0]
    prof = prof - prof.min(axis=1, keepdims=True)
    tot = prof.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(tot > 1e-6, (prof * offs).sum(axis=1) / tot, np.nan)


def photo_edge_offsets(
    image: np.ndarray, centreline_px: np.ndarray, width_px: float, *, step_px: float = 0.25
) -> np.ndarray:
    """Signed distances (K,) px along the normal from each point of a centreline to the middle
    of the DLO's two edges in the photo: on each side the strongest colour step across the
    normal within half a width of where a DLO of width_px centred there has its edge (sub-pixel:
    the step's centroid within 1.5 px of its peak). Unlike `image_centre_offsets` it does not
    lean towards a DLO's shaded side or its cast shadow (their contrast is the highest, its
    edge is not).
    Independent of any ground truth and of the corrector; NaN where a side shows no step
    (under 6 grey levels a px)."""
    uv = np.asarray(centreline_px, float)
    if len(uv) < 2:
        return np.full(len(uv), np.nan)
    half = width_px / 2
    offs = np.arange(-2 * half, 2 * half + 1e-9, step_px)
    prof = _across(np.asarray(image, np.float32), uv, offs)
    step = np.linalg.norm(np.gradient(prof, step_px, axis=1), axis=2)  # (K, S) levels / px
    n1 = max(int(round(1.5 / step_px)), 1)
    edges = []
    for side in (-1.0, 1.0):
        win = np.abs(offs - side * half) <= half
        idx = np.flatnonzero(win)
        sw = step[:, idx]
        peak = sw.max(axis=1)
        # the step's centroid within 1.5 px of the middle of its top (within 90 % of its
        # peak): an anti-aliased or blurred edge's own position, where the peak sample alone
        # sits at one end of a flat top
        top = sw >= 0.9 * peak[:, None]
        j = idx[0] + np.round((top * np.arange(len(idx))).sum(1) / top.sum(1)).astype(int)
        near = np.clip(j[:, None] + np.arange(-n1, n1 + 1)[None, :], 0, len(offs) - 1)
        wts = np.take_along_axis(step, near, axis=1)
        at = (wts * offs[near]).sum(1) / np.maximum(wts.sum(1), 1e-9)
        edges.append(np.where(peak >= 6.0, at, np.nan))
    return (edges[0] + edges[1]) / 2


def photo_centreline(
    centreline_px: np.ndarray, edge_offsets: np.ndarray, *, smooth_pts: int = 9
) -> np.ndarray:
    """A centreline (K, 2) px and its `photo_edge_offsets` (K,) -> the centreline moved along
    its normals onto the middle of the photo's two edges (NaN offsets interpolated from their
    neighbours, then a running mean over smooth_pts points): the DLO where the photo shows it.
    Unchanged where fewer than two offsets are known."""
    uv = np.asarray(centreline_px, float)
    d = np.asarray(edge_offsets, float)
    ok = np.isfinite(d)
    if ok.sum() < 2:
        return uv.copy()
    k = np.arange(len(d))
    d = ndimage.uniform_filter1d(np.interp(k, k[ok], d[ok]), smooth_pts, mode="nearest")
    return uv + d[:, None] * _normals(uv)


def affine_residuals(
    centrelines_px: list[np.ndarray], edge_offsets: list[np.ndarray], shape: tuple[int, int]
) -> np.ndarray:
    """One image's centrelines [(K, 2) px] and their `photo_edge_offsets` [(K,)] -> what is
    left of the offsets (M,) after the best affine map of the image (robust least squares of
    the offsets' normal components; known offsets only). What no registration of a
    ground truth to its photo (a shift, a scale, a shear) explains: its local errors."""
    pts, nrm, off = [], [], []
    for uv, d in zip(centrelines_px, edge_offsets, strict=True):
        if len(uv) < 2:
            continue
        ok = np.isfinite(d)
        pts.append(np.asarray(uv, float)[ok])
        nrm.append(_normals(uv)[ok])
        off.append(np.asarray(d, float)[ok])
    if not off or sum(len(o) for o in off) < 12:
        return np.zeros(0)
    p, n, d = np.concatenate(pts), np.concatenate(nrm), np.concatenate(off)
    q = (p - [shape[1] / 2, shape[0] / 2]) / 100.0
    x = np.column_stack([n, n[:, :1] * q, n[:, 1:] * q])  # n . (A q + b)
    w = np.ones(len(d))
    for _ in range(10):  # iteratively reweighted: a far-off stretch does not pull the map
        beta = np.linalg.lstsq(x * w[:, None], d * w, rcond=None)[0]
        r = d - x @ beta
        w = 1.0 / np.sqrt(np.maximum(np.abs(r), 0.3))
    return r


def load_cables(root: Path, *, register: bool = False) -> list[dict]:
    """cables_dataset samples -> [{image, instances: [{mask, pieces}]}]; register=True shifts the
    GT masks by `register_masks` first (secondary figure, see module doc)."""
    out = []
    for sub in ("cable_dataset_simple", "cable_dataset_hard"):
        for jp in sorted((root / sub).glob("*.jpg")):
            img = cv2.cvtColor(cv2.imread(str(jp)), cv2.COLOR_BGR2RGB)
            lines = (jp.with_suffix(".txt")).read_text().strip().splitlines()
            inst = []
            shift = (0.0, 0.0)
            if register:
                m_all = cv2.imread(str(jp.parent / f"{jp.stem}_mask_all.png"), cv2.IMREAD_GRAYSCALE)
                shift = register_masks(img, m_all > 127)
            for m, line in enumerate(lines):
                v = [float(x) for x in line.split()]
                k = int(v[0])
                pts = np.array(v[1 : 1 + 2 * k]).reshape(k, 2)
                mp = jp.parent / f"{jp.stem}_mask_{m}.png"
                if not mp.is_file() or k < 2:
                    continue
                mask = cv2.imread(str(mp), cv2.IMREAD_GRAYSCALE) > 127
                if shift != (0.0, 0.0):
                    mask = ndimage.shift(mask.astype(np.float32), shift[::-1], order=1) >= 0.5
                    pts = pts + np.array(shift)
                # the txt polyline is a simplified control polygon (up to ~2 px off the cable:
                # 'perfect' IoU ~0.73 with it); the mask skeleton is the true centreline (~0.93)
                inst.append(
                    {"mask": mask, "pieces": centreline_pieces(mask), "polyline": spline(pts)}
                )
            out.append(
                {"name": f"{sub}/{jp.stem}", "image": img, "instances": inst, "gt_shift_px": shift}
            )
    return out


def load_mbest(root: Path) -> list[dict]:
    """mBEST S1-S3 samples -> [{image, instances: [{mask, pieces}]}] (skeleton centrelines)."""
    out = []
    for s in ("S1", "S2", "S3"):
        for jp in sorted((root / s / "images").glob("img*.jpg"), key=lambda p: int(p.stem[3:])):
            img = cv2.cvtColor(cv2.imread(str(jp)), cv2.COLOR_BGR2RGB)
            lab = cv2.imread(str(root / s / "labels_png" / f"{jp.stem}.png"), cv2.IMREAD_UNCHANGED)
            inst = []
            for k in range(1, int(lab.max()) + 1):
                mask = lab == k
                if mask.sum() < 50:
                    continue
                inst.append({"mask": mask, "pieces": centreline_pieces(mask)})
            out.append({"name": f"{s}/{jp.stem}", "image": img, "instances": inst})
    return out


def split_by_colour(
    image: np.ndarray, mask: np.ndarray, *, min_separation: float = 40.0, vote_px: int = 9
) -> list[np.ndarray] | None:
    """A semantic mask of two DLOs of different colours -> their two instance masks, or None
    where their colours do not tell them apart. The mask's pixels are split in two by their
    chroma (CIELAB a*, b*; 2-means from the ends of the chroma's main axis, deterministic), and
    each pixel then takes the label most of its vote_px x vote_px neighbourhood has (a specular
    highlight on a cable has little chroma). None where a part holds under a tenth of the
    pixels or the parts' mean chroma lie under min_separation apart (two DLOs of one colour,
    or one DLO split by its shading). Parts under 300 px are dropped."""
    m = np.asarray(mask, bool)
    lab = cv2.cvtColor(np.asarray(image, np.uint8), cv2.COLOR_RGB2LAB).astype(np.float64)
    ab = lab[..., 1:][m] - 128.0
    if len(ab) < 600:
        return None
    mean = ab.mean(0)
    axis = np.linalg.svd(ab - mean, full_matrices=False)[2][0]
    t = (ab - mean) @ axis
    centres = np.stack(
        [ab[t <= np.percentile(t, 5)].mean(0), ab[t >= np.percentile(t, 95)].mean(0)]
    )
    for _ in range(30):
        lbl = np.linalg.norm(ab[:, None, :] - centres[None], axis=2).argmin(1)
        if (lbl == 0).all() or (lbl == 1).all():
            return None
        new = np.stack([ab[lbl == k].mean(0) for k in (0, 1)])
        if np.allclose(new, centres):
            break
        centres = new
    full = np.full(m.shape, -1)
    full[m] = lbl
    votes = [
        cv2.boxFilter((full == k).astype(np.float32), -1, (vote_px, vote_px), normalize=False)
        for k in (0, 1)
    ]
    voted = np.where(m, np.argmax(np.stack(votes), 0), -1)
    v = voted[m]
    if min((v == 0).mean(), (v == 1).mean()) < 0.1:  # one colour and its highlights
        return None
    if np.linalg.norm(ab[v == 0].mean(0) - ab[v == 1].mean(0)) < min_separation:
        return None
    out = []
    for k in (0, 1):
        part, n = ndimage.label(voted == k, structure=np.ones((3, 3)))
        sizes = ndimage.sum(np.ones_like(part), part, index=np.arange(1, n + 1))
        out.append(np.isin(part, 1 + np.flatnonzero(sizes >= 300)))
    return out


def load_toy_renders(root: Path) -> list[dict]:
    """semantic_segmentation_toy val renders (2-3 cables over stone, grass, paper textures; one
    semantic mask each) -> [{image, instances: [{mask, pieces}]}], the instances split by colour
    (`split_by_colour`); images whose cables share a colour are left out (0015: two red ones)."""
    out = []
    for p in sorted((root / "val" / "imgs").glob("*.png")):
        img = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)
        sem = cv2.imread(str(root / "val" / "masks" / p.name), cv2.IMREAD_GRAYSCALE) > 127
        parts = split_by_colour(img, sem)
        if parts is None:
            continue
        inst = [{"mask": mk, "pieces": centreline_pieces(mk)} for mk in parts if mk.any()]
        out.append({"name": p.stem, "image": img, "instances": inst})
    return out


def synthetic_scenes(seed: int, n: int, *, size: int = 384) -> list[dict]:
    """Unseen procedural scenes (workers.synth.crops renderer): 3-5 DLOs, visible-pixel GT masks."""
    from workers.synth import crops as C

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        img = C._background(rng, size, size)
        lab = np.zeros((size, size), np.int32)
        curves = []
        for k in range(int(rng.integers(3, 6))):
            width = float(rng.uniform(5, 16))
            p0 = rng.uniform(0.25, 0.75, 2) * size
            curve = C._random_curve(
                rng,
                p0,
                rng.uniform(0, 2 * np.pi),
                size * rng.uniform(0.3, 0.6),
                0.6 / size * rng.uniform(1, 6),
            )
            C._draw_tube(rng, img, curve, width, shadow=False)
            lab[draw_mask(curve, width, (size, size))] = k + 1  # later DLOs occlude earlier ones
            curves.append((curve, width))
        u8 = C._photometric(rng, img)
        inst = []
        for k, (curve, _width) in enumerate(curves):
            mask = lab == k + 1
            inside = (curve >= 0).all(1) & (curve <= size - 1).all(1)
            if mask.sum() < 100 or inside.sum() < 20:
                continue
            i0, i1 = np.flatnonzero(inside)[[0, -1]]
            inst.append({"mask": mask, "pieces": [curve[i0 : i1 + 1]]})
        out.append({"name": f"synth{len(out)}", "image": u8, "instances": inst})
    return out


def load_scene_views(seed: int, n_scenes: int, *, n_views: int = 2) -> list[dict]:
    """Unseen workers.synth.scene scenes (seeds 90000 + seed ...): per view, per DLO the visible
    GT mask and the true projected centreline runs that lie on it."""
    from workers.synth.crops import scene_views

    views = scene_views(
        [90_000 + seed + i for i in range(n_scenes)], n_views=n_views, visible_only=True
    )
    out = []
    for j, v in enumerate(views):
        inst = []
        for k in sorted(set(v["dlo"])):
            mask = v["masks"][k]
            if mask.sum() < 200:
                continue
            pieces = [c[::2] for c, d in zip(v["curves"], v["dlo"], strict=True) if d == k]
            inst.append({"mask": mask, "pieces": pieces})
        out.append({"name": f"scene{j}", "image": v["image"], "instances": inst})
    return out


# ----------------------------------------------------------------------------- protocol


def make_clicks(
    piece: np.ndarray,
    n_clicks: int,
    side: float,
    rng: np.random.Generator,
    *,
    shift_px: float = 4.0,
    jitter_px: float = 1.5,
) -> np.ndarray:
    """(K, 2) px true centreline -> (n, 2) clicks: equal arc spacing, shifted `shift_px` towards
    `side` (+1/-1) along the normal, plus gaussian jitter."""
    seg = np.linalg.norm(np.diff(piece, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    t = np.linspace(0, s[-1], n_clicks)
    p = np.stack([np.interp(t, s, piece[:, 0]), np.interp(t, s, piece[:, 1])], 1)
    tg = polyline_tangents(piece)
    ti = np.stack([np.interp(t, s, tg[:, 0]), np.interp(t, s, tg[:, 1])], 1)
    ti /= np.maximum(np.linalg.norm(ti, axis=1, keepdims=True), 1e-9)
    nrm = np.stack([ti[:, 1], -ti[:, 0]], 1)
    return p + side * shift_px * nrm + rng.normal(0, jitter_px, p.shape)


def evaluate_dataset(
    samples: list[dict],
    corrector: Callable | None,
    *,
    seed: int,
    min_width_px: float = 5.0,
    click_spacing_px: float = 50.0,
) -> dict:
    """Mean instance IoU of perfect / spline / cnn masks over a dataset's samples, and how far
    the ground-truth and the CNN centrelines lie from the DLO centres the photos show (median
    |px|): from the contrast's centroid (`image_centre_offsets`) and from the photo's two edges
    (`photo_edge_offsets`): a check of the ground truth itself. Two more checks of it:
    `iou_photo`, the ground truth's centreline moved onto the middle of the photo's two edges
    (`photo_centreline`) and drawn at the true width, what a corrector that found each DLO
    exactly where the photo shows it would score against this ground truth, less the edge
    measure's own scatter (module doc); and
    `gt_to_photo_edges_after_affine_px`, the ground truth's edge offsets left after the best
    affine map of each image (`affine_residuals`): what no registration explains."""
    rng = np.random.default_rng(seed)
    res: dict[str, list[float]] = {
        "perfect": [],
        "photo": [],
        "spline": [],
        "spline_approximating": [],
        "cnn": [],
    }
    offsets = {"gt": [], "cnn": []}
    edge_offsets = {"gt": [], "cnn": []}
    affine_left = []
    t_cnn = 0.0
    for smp in samples:
        img = smp["image"]
        shape = img.shape[:2]
        contrast = contrast_map(img)
        # every DLO of the image corrected from its image prepared once (`CnnCorrector.prepare`)
        prepared = corrector.prepare(img) if hasattr(corrector, "prepare") else None
        gt_lines, gt_edges = [], []
        for ins in smp["instances"]:
            pieces = [p for p in ins["pieces"] if len(p) >= 2]
            if not pieces:
                continue
            lens = np.array([np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p in pieces])
            width = float(ins["mask"].sum() / lens.sum())
            if width < min_width_px:
                continue
            # 8-12 clicks, but at least one per click_spacing_px of length (long, looping
            # mBEST rods: 8-12 clicks alone leave the spline tens of px off the rod)
            n_total = max(int(rng.integers(8, 13)), int(np.ceil(lens.sum() / click_spacing_px)))
            side = float(rng.choice([-1.0, 1.0]))
            m_perf = np.zeros(shape, bool)
            m_photo = np.zeros(shape, bool)
            m_spl = np.zeros(shape, bool)
            m_apx = np.zeros(shape, bool)  # the approximating spline (`iou_spline_approximating`)
            m_cnn = np.zeros(shape, bool)
            for p, L in zip(pieces, lens, strict=True):
                nc = max(2, int(round(n_total * L / lens.sum())))
                clicks = make_clicks(p, nc, side, rng)
                dense = spline(clicks)
                m_perf |= draw_mask(p, width, shape)
                m_spl |= draw_mask(dense, width, shape)
                m_apx |= draw_mask(spline(clicks, sigma_px=CLICK_SIGMA_PX), width, shape)
                offsets["gt"].append(image_centre_offsets(contrast, p, width))
                edge_offsets["gt"].append(photo_edge_offsets(img, p, width))
                gt_lines.append(p)
                gt_edges.append(edge_offsets["gt"][-1])
                m_photo |= draw_mask(photo_centreline(p, gt_edges[-1]), width, shape)
                if corrector is not None:
                    t0 = time.time()
                    line = (dense, np.full(len(dense), width))
                    uv, w, _ = (
                        corrector(img, *line)
                        if prepared is None
                        else corrector.correct(prepared, [line])[0]
                    )
                    t_cnn += time.time() - t0
                    m_cnn |= draw_mask(uv, w, shape)
                    offsets["cnn"].append(image_centre_offsets(contrast, uv, width))
                    edge_offsets["cnn"].append(photo_edge_offsets(img, uv, width))
            res["perfect"].append(iou(m_perf, ins["mask"]))
            res["photo"].append(iou(m_photo, ins["mask"]))
            res["spline"].append(iou(m_spl, ins["mask"]))
            res["spline_approximating"].append(iou(m_apx, ins["mask"]))
            if corrector is not None:
                res["cnn"].append(iou(m_cnn, ins["mask"]))
        affine_left.append(affine_residuals(gt_lines, gt_edges, shape))
    out = {f"iou_{k}": float(np.mean(v)) for k, v in res.items() if v}
    out["n_instances"] = len(res["spline"])
    out["cnn_seconds"] = round(t_cnn, 2)
    if res["cnn"]:
        out["iou_gain"] = out["iou_cnn"] - out["iou_spline"]
    for k, v in offsets.items():
        if v:
            out[f"{k}_to_image_centre_px"] = round(
                float(np.nanmedian(np.abs(np.concatenate(v)))), 3
            )
    for k, v in edge_offsets.items():
        if v:
            out[f"{k}_to_photo_edges_px"] = round(float(np.nanmedian(np.abs(np.concatenate(v)))), 3)
    left = np.concatenate(affine_left) if affine_left else np.zeros(0)
    if len(left):
        out["gt_to_photo_edges_after_affine_px"] = round(float(np.median(np.abs(left))), 3)
    return out


def bench(
    *,
    corrector: Callable | None = None,
    seed: int = 0,
    max_samples: int | None = None,
    datasets: tuple[str, ...] = (
        "scenes",
        "synthetic",
        "cables_dataset",
        "mbest",
        "cables_dataset_registered",
        "toy_renders",
    ),
) -> dict:
    """Run the corrector benchmark -> {dataset: {iou_perfect, iou_spline, iou_cnn, ...}}."""
    import torch

    torch.set_num_threads(1)
    if corrector is None:
        corrector = load_default_corrector()
    root = peerdata_dir()
    out: dict = {
        "model": getattr(corrector, "model_name", ""),
        "weights_sha256": getattr(corrector, "weights_sha256", ""),
        "mask_fn": "workers.labeling.masks.polyline_mask_2d",
    }
    for name in datasets:
        if name == "scenes":
            samples = load_scene_views(seed, max_samples or 6)
        elif name == "synthetic":
            samples = synthetic_scenes(10_000 + seed, max_samples or 12)
        elif name == "cables_dataset":
            if not (root / "cables_dataset").is_dir():
                continue
            samples = load_cables(root / "cables_dataset")
        elif name == "cables_dataset_registered":
            if not (root / "cables_dataset").is_dir():
                continue
            samples = load_cables(root / "cables_dataset", register=True)
        elif name == "mbest":
            if not (root / "mBEST").is_dir():
                continue
            samples = load_mbest(root / "mBEST")
        elif name == "toy_renders":
            if not (root / "semantic_segmentation_toy").is_dir():
                continue
            samples = load_toy_renders(root / "semantic_segmentation_toy")
        else:
            raise ValueError(f"datasets: unknown {name}")
        if max_samples:
            idx = (
                np.linspace(0, len(samples) - 1, min(max_samples, len(samples))).round().astype(int)
            )
            samples = [samples[i] for i in sorted(set(idx))]
        if name == "toy_renders":  # 8 instances: the mean of 5 draws of the clicks
            draws = [evaluate_dataset(samples, corrector, seed=seed + i) for i in range(5)]
            res = {
                k: float(np.mean([d[k] for d in draws])) if k.startswith("iou") else draws[0][k]
                for k in draws[0]
            }
            res["cnn_seconds"] = round(sum(d["cnn_seconds"] for d in draws), 2)
            res["iou_cnn_draws"] = [round(d["iou_cnn"], 4) for d in draws]
            out[name] = res
        else:
            out[name] = evaluate_dataset(samples, corrector, seed=seed)
    return out


if __name__ == "__main__":
    import json
    import sys

    ms = int(sys.argv[1]) if len(sys.argv) > 1 else None
    print(json.dumps(bench(max_samples=ms), indent=2))
