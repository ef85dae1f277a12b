"""Benchmark of multi-view refinement (spline-only vs CNN per view vs CNN + refinement), and the
ground-truth oracle corrector with failures used when no trained corrector has shipped."""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from models.polylines import resample_by_spacing
from workers.labeling.masks import mask_iou
from workers.labeling.pipeline import Instance3D
from workers.labeling.projection import camera_points, in_view_mask, project_camera_points
from workers.labeling.refine_options import RefineOptions
from workers.labeling.views import ViewData, label_views, refined_view_masks

FAIL_MODES = ("shift", "garbage", "low")


class OracleCorrector:
    """Corrector from ground truth: returns the TRUE centreline (true curve, true camera pose)
    near the query line, except in `fail_views`, where it fails with mode
    'shift' (true line moved 12 px sideways, confidence 0.9), 'garbage' (the query line plus
    random smooth offsets of up to ~15 px, confidence 0.9) or 'low' (the query line unchanged,
    confidence 0.1). Views are recognised by the image array passed in (`images`)."""

    def __init__(
        self,
        scene,
        images: Sequence[np.ndarray],
        *,
        fail_views: Sequence[int] = (),
        modes: Sequence[str] = FAIL_MODES,
        reach_px: float = 40.0,
        seed: int = 0,
    ) -> None:
        """Precompute the true projected curves of every DLO in every view of `scene`."""
        self.images = list(images)
        self.fail = {int(v): modes[j % len(modes)] for j, v in enumerate(fail_views)}
        self.reach = reach_px
        self.rng = np.random.default_rng(seed)
        self.curves: list[list[np.ndarray]] = []
        intr = scene.intrinsics
        for i in range(len(images)):
            T = scene.T_robot_camera(i)
            cs = []
            for d in scene.dlos:
                Pc = camera_points(d.centreline_robot, T)
                uv, _ = project_camera_points(Pc, intr)
                cs.append(uv[in_view_mask(Pc, intr)])
            self.curves.append(cs)

    def _view(self, image: np.ndarray) -> int:
        for i, im in enumerate(self.images):
            if im is image:
                return i
        for i, im in enumerate(self.images):
            if im.shape == image.shape and np.array_equal(im[::37, ::37], image[::37, ::37]):
                return i
        raise ValueError("image: not one of the oracle's views")

    def __call__(self, image, centreline_px, width_px):
        """(image, (M, 2) px, (M,) px) -> (centreline (K, 2) px, width (K,) px, conf (K,))."""
        cl = np.asarray(centreline_px, float)
        w = np.broadcast_to(np.asarray(width_px, float), (len(cl),))
        wm = float(np.median(w))
        vi = self._view(image)
        mode = self.fail.get(vi)
        if mode == "low":
            return cl.copy(), w.copy(), np.full(len(cl), 0.1)
        if mode == "garbage":
            t = np.gradient(cl, axis=0)
            t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
            nrm = np.stack([-t[:, 1], t[:, 0]], 1)
            s = np.linspace(0, 1, len(cl))
            off = sum(
                self.rng.uniform(-6, 6) * np.sin(2 * np.pi * f * s + self.rng.uniform(0, 6.3))
                for f in (0.7, 1.9, 4.3)
            )
            return cl + off[:, None] * nrm, w.copy(), np.full(len(cl), 0.9)
        tree = cKDTree(cl)
        best, best_d = None, np.inf
        for c in self.curves[vi]:
            if len(c) < 2:
                continue
            d, _ = tree.query(c, k=1)
            near = d < self.reach
            if near.sum() < 2:
                continue
            md = float(np.median(d[near]))
            if md < best_d:
                best_d, best = md, c[np.flatnonzero(near)[0] : np.flatnonzero(near)[-1] + 1]
        if best is None or len(best) < 2:
            return cl.copy(), w.copy(), np.zeros(len(cl))
        out = resample_by_spacing(best, 1.0)
        if mode == "shift":
            t = np.gradient(out, axis=0)
            t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
            out = out + 12.0 * np.stack([-t[:, 1], t[:, 0]], 1)
            return out, np.full(len(out), wm), np.full(len(out), 0.9)
        return out, np.full(len(out), wm), np.ones(len(out))


def scene_views(scene, *, believed: bool = True) -> tuple[list[ViewData], list[Instance3D]]:
    """ViewData of every view (believed or true poses) and the believed 3D instances."""
    views = [
        ViewData(
            scene.image(i),
            scene.intrinsics,
            scene.T_robot_camera_believed(i) if believed else scene.T_robot_camera(i),
        )
        for i in range(scene.n_views)
    ]
    insts = [
        Instance3D(d.id, scene.centreline_believed(k), d.diameter_m)
        for k, d in enumerate(scene.dlos)
    ]
    return views, insts


def view_ious(scene, masks_per_view, *, min_px: int = 300) -> list[list[float]]:
    """Per view, IoU of each DLO's mask with its GT mask (GT masks under min_px skipped)."""
    out = []
    for i, masks in enumerate(masks_per_view):
        got = {m.source_id: m.mask for m in masks if m.source == "instance"}
        gt = scene.gt_masks(i)
        row = []
        for k, d in enumerate(scene.dlos):
            if gt[k].sum() >= min_px:
                row.append(mask_iou(got.get(d.id, np.zeros_like(gt[k])), gt[k]))
        out.append(row)
    return out


def _mean(rows) -> float:
    v = [x for r in rows for x in r]
    return float(np.mean(v)) if v else float("nan")


def bench_multiview(
    *,
    seeds: Sequence[int] = (70000, 70001, 70002, 70003, 70004),
    n_views: int = 12,
    n_dlos: int = 3,
    image_size: tuple[int, int] = (960, 540),
    diameter_range: tuple[float, float] = (0.005, 0.012),
    operator_error_m: float = 0.003,
    calib_error: tuple[float, float] = (0.8, 0.004),
    touch_spacing_m: float = 0.02,
    pose_error: tuple[float, float] = (0.0, 0.0),
    dtype: str = "auto",
) -> dict:
    """Mean instance IoU of spline-only, CNN per view and CNN + multi-view refinement on
    perturbed synthetic scenes (image_size (W, H); the focal length scales with W; n_dlos DLOs
    of diameter_range m; the operator's touches off by operator_error_m (std, m), the
    tracker->robot and hand-eye calibrations each off by calib_error (deg, m), touched every
    touch_spacing_m along each DLO, each view's reported flange pose off by pose_error (deg,
    m), each its own), and images/s of label_views with refinement. dtype: the corrector
    encoder's precision (`load_default_corrector`)."""
    import cv2
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    from workers.labeling import correction

    try:
        cnn = correction.load_default_corrector(options=correction.CorrectorOptions(dtype=dtype))
        corrector = "cnn (models/weights/corrector.pt)"
    except Exception as exc:  # weights not shipped yet
        cnn = None
        corrector = f"oracle with failures in 1/3 of the views (no CNN weights: {exc!s:.80})"
    kw = dict(
        n_dlos=n_dlos,
        n_views=n_views,
        image_size=tuple(image_size),
        diameter_range=tuple(diameter_range),
        operator_error_m=float(operator_error_m),
        calib_error=(float(calib_error[0]), float(calib_error[1])),
        perturb_hand_eye=True,
        keypoint_spacing_m=float(touch_spacing_m),
    )
    if pose_error[0] or pose_error[1]:  # (absent otherwise: the scene cache's keys stay)
        kw["pose_error"] = (float(pose_error[0]), float(pose_error[1]))
    rows = {"spline": [], "per_view": [], "refined": [], "polished": []}
    failed_rows = {"per_view": [], "refined": []}
    secs_pv = secs_ref = secs_pol = 0.0
    n_img = 0
    refine_ms = []
    per_seed = []
    for s in seeds:
        sc = make_scene_cached(s, kw)
        views, insts = scene_views(sc)
        fail = list(range(1, n_views, 3))
        corr = cnn or OracleCorrector(sc, [v.image for v in views], fail_views=fail, seed=s)
        rows["spline"] += view_ious(sc, label_views(views, insts, correct=None))
        t0 = time.perf_counter()
        pv = label_views(views, insts, correct=corr, refine=False)
        secs_pv += time.perf_counter() - t0
        t0 = time.perf_counter()
        from workers.labeling.views import label_views_with_refinement

        rf, res = label_views_with_refinement(
            views,
            insts,
            correct=corr,
            refine=True,
            polish=False,
            options=RefineOptions(table_z=sc.table_z),
        )
        secs_ref += time.perf_counter() - t0
        # polish: one more CNN pass per view from the refined geometry (what the label job does)
        t0 = time.perf_counter()
        pol = [
            refined_view_masks(res, k, v.intr, image=v.image, correct=corr)
            if res is not None
            else rf[k]
            for k, v in enumerate(views)
        ]
        secs_pol += time.perf_counter() - t0
        n_img += len(views)
        refine_ms.append(res.stats.get("refine_ms", float("nan")) if res else float("nan"))
        a, b = view_ious(sc, pv), view_ious(sc, rf)
        rows["per_view"] += a
        rows["refined"] += b
        c = view_ious(sc, pol)
        rows["polished"] += c
        per_seed.append(round(_mean(c), 4))
        if cnn is None:
            failed_rows["per_view"] += [a[i] for i in fail]
            failed_rows["refined"] += [b[i] for i in fail]
    out = {
        "corrector": corrector,
        "iou_spline_only": _mean(rows["spline"]),
        "iou_cnn_per_view": _mean(rows["per_view"]),
        "iou_cnn_refined": _mean(rows["refined"]),
        "iou_cnn_refined_polished": _mean(rows["polished"]),
        "images_per_s_cnn_refined": n_img / secs_ref,
        "images_per_s_cnn_refined_polished": n_img / (secs_ref + secs_pol),
        "images_per_s_cnn_per_view": n_img / secs_pv,
        "refine_ms_per_scene": float(np.nanmean(refine_ms)),
        "seeds": list(seeds),
        "iou_cnn_refined_polished_per_seed": per_seed,
        "n_views": n_views,
        "touch_spacing_m": kw["keypoint_spacing_m"],
        "image_size": list(image_size),
        "n_dlos": n_dlos,
        "diameter_range_m": list(diameter_range),
        "perturbation": {
            "operator_error_m": kw["operator_error_m"],
            "calib_error": list(kw["calib_error"]),
            "pose_error": list(kw.get("pose_error", (0.0, 0.0))),
            "hand_eye_perturbed": True,
        },
    }
    if cnn is None:
        out["iou_failed_views_per_view"] = _mean(failed_rows["per_view"])
        out["iou_failed_views_refined"] = _mean(failed_rows["refined"])
    return out


def make_scene_cached(seed: int, kw: dict):
    """make_scene(seed, **kw) (indirection so tests can stub it)."""
    from workers.synth.scene import make_scene

    return make_scene(seed, **kw)


def parse_seeds(text: str) -> list[int]:
    """'70000-70004,75000' -> [70000, ..., 70004, 75000]."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.strip().partition("-")
        try:
            a, b = int(lo), int(hi or lo)
        except ValueError:
            raise ValueError(f"seeds: expected ranges like 70000-70004, got {part!r}") from None
        if b < a:
            raise ValueError(f"seeds: empty range {part!r}")
        out += list(range(a, b + 1))
    return out


def parse_size(text: str) -> tuple[int, int]:
    """'1920x1080' -> (1920, 1080)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"size: expected WxH like 1920x1080, got {text!r}") from None
    if min(w, h) < 64:
        raise ValueError(f"size: at least 64x64, got {text!r}")
    return w, h


def parse_calib_error(text: str, *, name: str = "calib-error") -> tuple[float, float]:
    """'0.8,4' (deg, mm) -> (0.8, 0.004) (deg, m); name: the option's, for the errors."""
    try:
        deg, mm = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"{name}: expected DEG,MM like 0.8,4, got {text!r}") from None
    if not (0 <= deg < 90 and 0 <= mm < 1000):
        raise ValueError(f"{name}: expected 0 <= DEG < 90 and 0 <= MM < 1000, got {text!r}")
    return deg, mm / 1000


def parse_diameters_mm(text: str) -> tuple[float, float]:
    """'3,4.5' (mm) -> (0.003, 0.0045) m."""
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"diameter-mm: expected LO,HI like 3,4.5, got {text!r}") from None
    if not 0 < lo <= hi < float("inf"):
        raise ValueError(f"diameter-mm: expected 0 < LO <= HI (finite), got {text!r}")
    return lo / 1000, hi / 1000


if __name__ == "__main__":  # pragma: no cover
    import argparse
    import json

    ap = argparse.ArgumentParser(description="multi-view refinement benchmark")
    ap.add_argument("--seeds", default="70000-70004", help="scene seeds, e.g. 74000-74009,75000")
    ap.add_argument("--dlos", type=int, default=3, help="DLOs per scene")
    ap.add_argument("--size", default="960x540", help="image size WxH, e.g. 1920x1080")
    ap.add_argument("--diameter-mm", default="5,12", help="DLO diameters drawn from LO,HI mm")
    ap.add_argument(
        "--operator-error-mm", type=float, default=3.0, help="std of the touched points (mm)"
    )
    ap.add_argument(
        "--calib-error",
        default="0.8,4",
        help="tracker->robot and hand-eye calibration errors DEG,MM (each)",
    )
    ap.add_argument(
        "--pose-error",
        default="0,0",
        help="every view's reported flange pose off by DEG,MM (each view its own)",
    )
    ap.add_argument("--views", type=int, default=12, help="views a scene (>= 2)")
    ap.add_argument(
        "--touch-spacing-mm", type=float, default=20.0, help="the touches' spacing along a DLO"
    )
    args = ap.parse_args()
    try:
        kw = dict(
            seeds=parse_seeds(args.seeds),
            image_size=parse_size(args.size),
            diameter_range=parse_diameters_mm(args.diameter_mm),
            calib_error=parse_calib_error(args.calib_error),
            pose_error=parse_calib_error(args.pose_error, name="pose-error"),
        )
        if not 0 <= args.operator_error_mm < 1000:
            raise ValueError(
                f"operator-error-mm: expected 0 <= MM < 1000, got {args.operator_error_mm}"
            )
        kw["operator_error_m"] = args.operator_error_mm / 1000
        if args.views < 2:
            raise ValueError(f"views: expected >= 2, got {args.views}")
        kw["n_views"] = args.views
        if not 5 <= args.touch_spacing_mm <= 500:
            raise ValueError(
                f"touch-spacing-mm: expected 5 <= MM <= 500, got {args.touch_spacing_mm}"
            )
        kw["touch_spacing_m"] = args.touch_spacing_mm / 1000
    except ValueError as exc:
        ap.error(str(exc))
    out = bench_multiview(n_dlos=args.dlos, **kw)
    print(json.dumps(out, indent=2))
