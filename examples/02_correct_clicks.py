"""Correct a few rough clicks along a DLO in one photo and write a PNG overlay of its mask.

Shows the 2D interactive case of the labelling pipeline, called directly (no server):
`workers.labeling.correction.load_default_corrector()` loads the shipped CNN corrector
(models/weights/corrector.pt), `correct_clicks(corrector, image, clicks, width)` fits a spline
through the clicks and moves it onto the DLO's centreline, and
`workers.labeling.masks.polyline_mask_2d` draws the corrected centreline at its width as a mask.

On a photo of your own (clicks as u,v pixel pairs, the DLO's width in pixels):

    .venv/bin/python examples/02_correct_clicks.py --image cable.jpg \\
        --clicks 100,200 180,210 260,230 340,260 --width 9 --out overlay.png

With no --image: a synthetic view (workers.synth.scene), clicks made from its true centreline
shifted sideways by --shift px, and the mask's IoU against the true mask printed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """Command-line options."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--image", type=Path, help="a photo (PNG/JPEG); default: a synthetic view")
    p.add_argument("--clicks", nargs="+", metavar="U,V", help="clicked points, px (with --image)")
    p.add_argument("--width", type=float, help="DLO width, px (with --image)")
    p.add_argument("--seed", type=int, default=1, help="synthetic scene seed (default 1)")
    p.add_argument("--size", type=int, nargs=2, default=(480, 270), metavar=("W", "H"))
    p.add_argument("--n-clicks", type=int, default=8, help="synthetic clicks (default 8)")
    p.add_argument("--shift", type=float, default=3.0, help="synthetic click offset, px")
    p.add_argument("--out", type=Path, default=Path("overlay.png"), help="overlay PNG path")
    args = p.parse_args(argv)
    if args.image and (not args.clicks or args.width is None):
        p.error("--image needs --clicks and --width")
    return args


def synthetic_clicks(args: argparse.Namespace):
    """A 1-DLO synthetic view -> (image (H, W, 3) RGB, clicks (n, 2) px, width px, true mask
    (H, W) bool): clicks at equal arc spacing along the projected true centreline, shifted
    `args.shift` px along its normal."""
    from workers.labeling.projection import project_points
    from workers.synth.scene import make_single_image

    rgb, masks, scene = make_single_image(args.seed, n_dlos=1, image_size=tuple(args.size))
    dlo = scene.dlos[0]
    uv, depth = project_points(dlo.centreline_robot, scene.T_robot_camera(0), scene.intrinsics)
    H, W = rgb.shape[:2]
    inside = np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 0] < W)
    inside &= (uv[:, 1] >= 0) & (uv[:, 1] < H)
    uv, depth = uv[inside], depth[inside]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(uv, axis=0), axis=1))])
    idx = np.searchsorted(s, np.linspace(0, s[-1], args.n_clicks)).clip(0, len(uv) - 1)
    tangent = np.gradient(uv, axis=0)[idx]
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    clicks = uv[idx] + args.shift * normal
    width = float(dlo.diameter_m * scene.intrinsics.fx / np.median(depth))
    return rgb, clicks, width, masks[0]


def photo_clicks(args: argparse.Namespace):
    """--image, --clicks, --width -> (image RGB, clicks (n, 2) px, width px, None)."""
    import cv2

    bgr = cv2.imread(str(args.image), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SystemExit(f"cannot read {args.image}")
    clicks = np.array([[float(v) for v in c.split(",")] for c in args.clicks])
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), clicks, float(args.width), None


def write_overlay(path: Path, rgb: np.ndarray, mask: np.ndarray, clicks: np.ndarray) -> None:
    """The photo with the mask tinted green and the clicks as red dots."""
    import cv2

    out = rgb.copy()
    out[mask] = (0.4 * out[mask] + 0.6 * np.array([0, 255, 0])).astype(np.uint8)
    for u, v in np.round(clicks).astype(int):
        cv2.circle(out, (int(u), int(v)), 3, (255, 0, 0), -1)
    cv2.imwrite(str(path), cv2.cvtColor(out, cv2.COLOR_RGB2BGR))


def main(argv: list[str] | None = None) -> dict:
    """Run the example; returns {"mask": (H, W) bool, "iou": float | None, "iou_spline": ...}."""
    args = parse_args(argv)
    import torch

    from workers.labeling.correction import correct_clicks, load_default_corrector
    from workers.labeling.masks import mask_iou, polyline_mask_2d

    torch.set_num_threads(1)
    rgb, clicks, width, truth = photo_clicks(args) if args.image else synthetic_clicks(args)
    corrector = load_default_corrector()
    centreline, widths, confidence = correct_clicks(corrector, rgb, clicks, width)
    mask = polyline_mask_2d(centreline, widths, rgb.shape[:2])
    spline_mask = polyline_mask_2d(clicks, width, rgb.shape[:2])
    print(
        f"{len(clicks)} clicks, width {width:.1f} px -> corrected centreline of {len(centreline)} "
        f"points (mean confidence {float(np.mean(confidence)):.2f}), mask {int(mask.sum())} px"
    )
    result = {"mask": mask, "iou": None, "iou_clicks": None}
    if truth is not None:
        result["iou"] = mask_iou(mask, truth)
        result["iou_clicks"] = mask_iou(spline_mask, truth)
        print(
            f"IoU against the true mask: corrected {result['iou']:.3f}, "
            f"clicks joined by straight lines {result['iou_clicks']:.3f}"
        )
    write_overlay(args.out, rgb, mask, clicks)
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
