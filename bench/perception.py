"""Benchmark of mask -> DLO instances (`workers.planning.instances`) on mBEST's real photos.

Protocol: the binary mask is the union of mBEST's ground-truth instance label maps, either as
stored (1-5 px holes where rods meet) or `clean` (a 3x3 close then a 3x3 open, mBEST's own
pre-processing). Methods: `image` is `segment_instances` with the photo (each mask pixel to one
DLO, a crossing's pixels to the rod on top, judged by colour continuity), `mask` the same without
the photo (a crossing split between the two), `band` the line graphs alone, each drawn at its
width through every crossing (what the perceive routes return). Figures per split, variant and
method: mean instance IoU (Hungarian matching of predicted to true instances, the mean over
max(n_true, n_pred), so that a missed or an extra rod counts 0), count accuracy (the share of
images with the right number of DLOs) and ms an image (each image timed 3 times, the fastest
kept; p50 / mean wall clock on one thread:
`cv2.setNumThreads(1)`, `torch.set_num_threads(1)`; `cpu_ms_p50` the thread's CPU time, steadier
than the wall clock on a shared machine). `mBEST` holds ids 0-19 (development), `mBEST_eval`
ids 20-39 (reporting only: no parameter was chosen on it).
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from workers.planning.instances import render_band, segment_instances
from workers.planning.perception import extract_line_graphs

K3 = np.ones((3, 3), np.uint8)


def peer_root() -> Path:
    """../shared/peerdata (DLOLAB_PEERDATA overrides)."""
    here = Path(__file__).resolve().parents[1]
    return Path(os.environ.get("DLOLAB_PEERDATA", here / ".." / "shared" / "peerdata"))


def load_split(root: Path) -> list[dict[str, Any]]:
    """mBEST-layout folder -> [{name, image (H, W, 3) RGB uint8, label (H, W) uint8}]."""
    out = []
    for s in ("S1", "S2", "S3"):
        for jp in sorted((root / s / "images").glob("img*.jpg"), key=lambda p: int(p.stem[3:])):
            bgr = cv2.imread(str(jp))
            lab = cv2.imread(str(root / s / "labels_png" / f"{jp.stem}.png"), cv2.IMREAD_UNCHANGED)
            if bgr is None or lab is None:
                raise FileNotFoundError(f"{root / s}: {jp.stem} unreadable (photo or label)")
            img = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            out.append({"name": f"{s}/{jp.stem}", "image": img, "label": lab})
    return out


def clean(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool -> (H, W) bool after a 3x3 close then a 3x3 open."""
    m = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, K3)
    return cv2.morphologyEx(m, cv2.MORPH_OPEN, K3).astype(bool)


def instance_ious(truth: np.ndarray, pred: list[np.ndarray]) -> list[float]:
    """(H, W) label map and K predicted (H, W) bool masks -> max(n_true, K) IoUs (0 unmatched)."""
    k = int(truth.max())
    n = max(k, len(pred))
    iou = np.zeros((k, max(1, len(pred))))
    for a in range(k):
        g = truth == a + 1
        for j, p in enumerate(pred):
            u = (g | p).sum()
            iou[a, j] = (g & p).sum() / u if u else 0.0
    r, c = linear_sum_assignment(-iou)
    got = list(iou[r, c]) if pred else []
    return got + [0.0] * (n - len(got))


def _evaluate(
    samples: list[dict[str, Any]], *, variant: str, method: str, repeats: int = 3
) -> dict[str, Any]:
    ious: list[float] = []
    right = 0
    ms: list[float] = []
    cpu_ms: list[float] = []
    worst: list[tuple[float, str]] = []
    for smp in samples:
        label = smp["label"]
        mask = label > 0
        if variant == "clean":
            mask = clean(mask)
        image = smp["image"] if method == "image" else None
        # timed `repeats` times, the fastest kept: a shared machine only ever adds time
        dt = dc = math.inf
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.thread_time()
            if method == "band":
                lgs = extract_line_graphs(mask)
            else:
                lgs, lab = segment_instances(mask, image=image)
            dt = min(dt, time.perf_counter() - t0)
            dc = min(dc, time.thread_time() - c0)
        if method == "band":
            pred = [render_band(mask.shape, lg.dense_px, lg.width_px) & mask for lg in lgs]
        else:
            pred = [lab == j + 1 for j in range(len(lgs))]
        ms.append(1e3 * dt)
        cpu_ms.append(1e3 * dc)
        got = instance_ious(label, pred)
        ious.extend(got)
        right += len(pred) == int(label.max())
        worst.append((float(np.mean(got)), smp["name"]))
    worst.sort()
    return {
        "mean_instance_iou": round(float(np.mean(ious)), 4),
        "min_instance_iou": round(float(np.min(ious)), 4),
        "count_accuracy": round(right / len(samples), 4),
        "ms_p50": round(float(np.median(ms)), 1),
        "ms_mean": round(float(np.mean(ms)), 1),
        "cpu_ms_p50": round(float(np.median(cpu_ms)), 1),
        "images": len(samples),
        "worst_images": [f"{n} {v:.3f}" for v, n in worst[:3]],
    }


def bench(
    root: Path | None = None, *, methods: tuple[str, ...] = ("band", "mask", "image")
) -> dict:
    """Figures per split (mBEST dev, mBEST_eval), variant (clean, as stored) and method."""
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    root = root or peer_root()
    out: dict[str, Any] = {}
    for split in ("mBEST", "mBEST_eval"):
        if not (root / split).is_dir():
            out[split] = {"skipped": f"{root / split} absent"}
            continue
        samples = load_split(root / split)
        out[split] = {
            f"{variant}/{method}": _evaluate(samples, variant=variant, method=method)
            for variant in ("clean", "as_stored")
            for method in methods
        }
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(bench(), indent=1))
