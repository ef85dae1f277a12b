"""dlolab's masks next to OpenCV GrabCut seeded from the same clicks and widths (issue 39).

Protocol (seeded), as a careful annotator would label: one 2D annotation per rod (its
ground-truth centreline pieces chained in order, `rod_annotations`), clicks about every
`CLICK_SPACING_PX` along it shifted 4 px to one side (`bench.corrector.make_clicks`), the width
from the true mask (area / centreline length). dlolab: the image's annotations labelled
together by the label pipeline (`workers.labeling.pipeline.label_image` with the shipped
corrector, as the label job and the correct route do). GrabCut (`grabcut_mask`): seeded from
the same spline band: probable foreground = the band at the given width, probable background
= a ring out to 3 widths, sure background beyond, 5 iterations, on the rod's crop.

Per set: mean and p10 instance IoU of both, ms per DLO of both (dlolab: the image's labelling
time / its DLOs, the corrector's image preparation included), for mBEST also per number of
rods; where GrabCut wins, by how much (`grabcut_ahead_by`) and `why` (what the overlays
showed). Sets: workers.synth scene renders and procedural scenes, GNN_DMLO renders 2009-2010
(2000-2008 trained the corrector), mBEST ids 0-19, mBEST_eval ids 20-39 (reporting only),
cables_dataset.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np

from bench.corrector import (
    centreline_pieces,
    load_cables,
    load_mbest,
    load_scene_views,
    make_clicks,
    peerdata_dir,
    synthetic_scenes,
)
from workers.labeling.masks import mask_iou, polyline_mask_2d
from workers.labeling.pipeline import Annotation2D, label_image
from workers.labeling.spline import label_spline

CLICK_SPACING_PX = 60.0
GRABCUT_ITERATIONS = 5

# what the overlays of the sets where GrabCut still wins showed (filled in from the overlays)
WHY = {
    "mbest": (
        "overlays of ids 0-19 (issue 39): on the worst three-rod rods a thin strip along the "
        "edges of the darker rods (contrast ~165 RGB), whose dim rim pixels (alpha 0.2-0.4 "
        "between ground and rod colour) the true masks take; GrabCut's mask takes most of them "
        "(rod 2 of the 56th photo: 5,845 of its 6,252 edge pixels), dlolab those inside the "
        "corrector's tube (the threshold falls from 0.4 to 0.25 there) and few beyond it"
    ),
    "mbest_eval": "as mbest (same rods and protocol)",
    "cables_dataset": (
        "the ground-truth masks sit ~1 px off the cables (bench.corrector module doc); GrabCut "
        "follows the photo's pixels and is scored against the same offset masks"
    ),
}


def chain_pieces(pieces: list[np.ndarray], width: float) -> list[np.ndarray]:
    """A rod's centreline pieces [(K, 2) px] (split where it passes under another rod or
    crosses itself) -> the lines an annotator clicks along: pieces joined end to end, each
    next piece the one whose end is nearest the chain's end (within 8 widths, the gap
    bridged by a straight segment), starting from the end with no other end near it."""
    left = [np.asarray(p, float) for p in pieces if len(p) >= 2]
    out = []
    while left:
        ends = [(i, e) for i in range(len(left)) for e in (0, -1)]

        def nearest_other(ie: tuple[int, int], ends=ends) -> float:
            pt = left[ie[0]][ie[1]]
            d = [np.linalg.norm(left[j][f] - pt) for j, f in ends if j != ie[0]]
            return min(d) if d else np.inf

        i0, e0 = max(ends, key=nearest_other)
        chain = left.pop(i0)
        chain = chain[::-1] if e0 == -1 else chain
        while left:
            tail, tdir = chain[-1], chain[-1] - chain[max(len(chain) - 6, 0)]
            tdir = tdir / max(np.linalg.norm(tdir), 1e-9)
            best, cost = None, np.inf
            for j, p in enumerate(left):
                for f in (0, -1):
                    gap = p[f] - tail
                    d = float(np.linalg.norm(gap))
                    ahead = float(gap @ tdir) / max(d, 1e-9) if d > 1 else 1.0
                    c = d * (2.0 - ahead)  # straight on is cheaper than turning
                    if d < 8 * width and c < cost:
                        best, cost = (j, f), c
            if best is None:
                break
            p = left.pop(best[0])
            chain = np.concatenate([chain, p if best[1] == 0 else p[::-1]])
        out.append(chain)
    return out


def rod_annotations(smp: dict, rng: np.random.Generator, *, min_width_px: float = 3.0):
    """A sample's instances -> [(instance index, clicks (M, 2) px, width px)], one or more
    lines per rod (`chain_pieces`), clicks about every CLICK_SPACING_PX shifted 4 px to one
    side (`make_clicks`)."""
    out = []
    for k, ins in enumerate(smp["instances"]):
        pieces = [p for p in ins["pieces"] if len(p) >= 2]
        if not pieces:
            continue
        length = sum(float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) for p in pieces)
        width = float(ins["mask"].sum() / max(length, 1e-9))
        if width < min_width_px:
            continue
        side = float(rng.choice([-1.0, 1.0]))
        for line in chain_pieces(pieces, width):
            L = float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
            n = max(2, int(np.ceil(L / CLICK_SPACING_PX)) + 1)
            out.append((k, make_clicks(line, n, side, rng), width))
    return out


def grabcut_mask(image: np.ndarray, clicks: np.ndarray, width: float) -> np.ndarray:
    """(H, W, 3) uint8 RGB, clicks (M, 2) px, width px -> (H, W) bool: OpenCV GrabCut seeded
    from the clicks' spline band (probable fg: the band at width; probable bg: the ring out
    to 3 widths; sure bg beyond), GRABCUT_ITERATIONS iterations on the ring's bounding box."""
    H, W = image.shape[:2]
    dense = label_spline(clicks, spacing_px=1.0)
    band = polyline_mask_2d(dense, width, (H, W))
    ring = polyline_mask_2d(dense, 3 * width, (H, W))
    vv, uu = np.nonzero(ring)
    out = np.zeros((H, W), bool)
    if len(vv) == 0:
        return out
    y0, y1 = max(vv.min() - 2, 0), min(vv.max() + 3, H)
    x0, x1 = max(uu.min() - 2, 0), min(uu.max() + 3, W)
    seed = np.full((y1 - y0, x1 - x0), cv2.GC_BGD, np.uint8)
    seed[ring[y0:y1, x0:x1]] = cv2.GC_PR_BGD
    seed[band[y0:y1, x0:x1]] = cv2.GC_PR_FGD
    crop = np.ascontiguousarray(image[y0:y1, x0:x1, ::-1])  # BGR
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(crop, seed, None, bgd, fgd, GRABCUT_ITERATIONS, cv2.GC_INIT_WITH_MASK)
    except cv2.error:  # a degenerate crop (one colour): the band
        return band
    out[y0:y1, x0:x1] = (seed == cv2.GC_FGD) | (seed == cv2.GC_PR_FGD)
    return out


def _dlolab_masks(smp: dict, anns, corrector) -> tuple[dict[int, np.ndarray], float]:
    """The image's annotations labelled together -> ({instance index: (H, W) bool}, s)."""
    img = smp["image"]
    H, W = img.shape[:2]
    t0 = time.perf_counter()
    masks = label_image(
        image_shape=(H, W),
        intr=None,
        T_robot_camera=None,
        instances=[],
        annotations=[Annotation2D(id=j, uv=c, width_px=w) for j, (_, c, w) in enumerate(anns)],
        image=img,
        correct=corrector,
    )
    dt = time.perf_counter() - t0
    out: dict[int, np.ndarray] = {}
    for m in masks:
        k = anns[m.source_id][0]
        out[k] = m.mask if k not in out else out[k] | m.mask
    return out, dt


def evaluate_set(samples: list[dict], corrector, *, seed: int = 0) -> dict:
    """Both methods on one set's samples -> {dlolab / grabcut: mean, p10, ms_per_dlo, n},
    and per number of rods (instances per image) the two means."""
    rng = np.random.default_rng(seed)
    rows = []  # (n rods, iou dlolab, iou grabcut)
    t_d, t_g, n_dlo = 0.0, 0.0, 0
    for smp in samples:
        anns = rod_annotations(smp, rng)
        if not anns:
            continue
        ours, dt = _dlolab_masks(smp, anns, corrector)
        t_d += dt
        H, W = smp["image"].shape[:2]
        theirs: dict[int, np.ndarray] = {}
        t0 = time.perf_counter()
        for k, c, w in anns:
            g = grabcut_mask(smp["image"], c, w)
            theirs[k] = g if k not in theirs else theirs[k] | g
        t_g += time.perf_counter() - t0
        rods = sorted({k for k, _, _ in anns})
        n_dlo += len(rods)
        for k in rods:
            gt = smp["instances"][k]["mask"]
            rows.append(
                (
                    len(smp["instances"]),
                    mask_iou(ours.get(k, np.zeros((H, W), bool)), gt),
                    mask_iou(theirs[k], gt),
                )
            )
    if not rows:
        return {"n": 0}
    a = np.asarray(rows, float)
    res: dict = {"n": len(rows)}
    for j, name, t in ((1, "dlolab", t_d), (2, "grabcut", t_g)):
        res[name] = {
            "mean": round(float(a[:, j].mean()), 4),
            "p10": round(float(np.percentile(a[:, j], 10)), 4),
            "ms_per_dlo": round(1000 * t / max(n_dlo, 1), 1),
        }
    by = {}
    for n in sorted(set(a[:, 0].astype(int))):
        s = a[a[:, 0] == n]
        by[str(n)] = {
            "n": len(s),
            "dlolab": round(float(s[:, 1].mean()), 4),
            "grabcut": round(float(s[:, 2].mean()), 4),
        }
    res["by_rods"] = by
    ahead = res["grabcut"]["mean"] - res["dlolab"]["mean"]
    if ahead > 0:
        res["grabcut_ahead_by"] = round(ahead, 4)
    return res


def load_gnn_renders(root: Path, ids: tuple[int, ...] = (2009, 2010)) -> list[dict]:
    """GNN_DMLO synthetic harness renders (held out from the corrector's training) ->
    [{name, image, instances: [{mask, pieces}]}] (labels 1..5; the largest is background)."""
    out = []
    for i in ids:
        img = cv2.cvtColor(cv2.imread(str(root / f"{i}_color.png")), cv2.COLOR_BGR2RGB)
        lab = cv2.imread(str(root / f"{i}_instances.png"), cv2.IMREAD_UNCHANGED)
        inst = []
        for k in range(1, int(lab.max())):
            mask = lab == k
            if mask.sum() >= 100:
                inst.append({"mask": mask, "pieces": centreline_pieces(mask)})
        out.append({"name": str(i), "image": img, "instances": inst})
    return out


def load_set(name: str) -> list[dict]:
    """One named set's samples (empty where its peer data is absent)."""
    root = peerdata_dir()
    if name == "scenes":
        return load_scene_views(0, 6)
    if name == "synthetic":
        return synthetic_scenes(10_000, 12)
    if name == "gnn_dmlo_renders":
        d = root / "GNN_DMLO" / "example_synthetic_dataset_converted"
        return load_gnn_renders(d) if d.is_dir() else []
    if name in ("mbest", "mbest_eval"):
        d = root / ("mBEST" if name == "mbest" else "mBEST_eval")
        return load_mbest(d) if d.is_dir() else []
    if name == "cables_dataset":
        d = root / "cables_dataset"
        return load_cables(d) if d.is_dir() else []
    raise ValueError(f"sets: unknown {name}")


SETS = ("scenes", "synthetic", "gnn_dmlo_renders", "mbest", "mbest_eval", "cables_dataset")


def bench(sets: tuple[str, ...] = SETS, *, corrector=None, seed: int = 0) -> dict:
    """Every set side by side -> {set: evaluate_set(...)}, plus mBEST's two folders pooled."""
    import torch

    from workers.labeling.correction import load_default_corrector

    torch.set_num_threads(1)
    corrector = load_default_corrector() if corrector is None else corrector
    out: dict = {"model": getattr(corrector, "model_name", "")}
    pooled = []
    for name in sets:
        samples = load_set(name)
        if not samples:
            continue
        out[name] = evaluate_set(samples, corrector, seed=seed)
        if name in WHY and "grabcut_ahead_by" in out[name]:
            out[name]["why"] = WHY[name]
        if name.startswith("mbest"):
            pooled.append(out[name])
    if pooled:
        n = sum(p["n"] for p in pooled)
        out["mbest_both"] = {
            m: round(sum(p[m]["mean"] * p["n"] for p in pooled) / n, 4)
            for m in ("dlolab", "grabcut")
        }
    return out


if __name__ == "__main__":
    import sys

    chosen = tuple(sys.argv[1].split(",")) if len(sys.argv) > 1 else SETS
    print(json.dumps(bench(chosen), indent=2))
