"""Tangent-aligned crops of an image around centreline points, and the network's input."""

from __future__ import annotations

import cv2
import numpy as np
import torch

__all__ = ["crops_to_tensor", "extract_crops", "image_pyramid"]


def image_pyramid(image: np.ndarray, levels: int) -> list[np.ndarray]:
    """(H, W, 3) image -> [image, pyrDown(image), ...]: up to `levels` halvings (none under
    8 px)."""
    pyr = [image]
    for _ in range(levels):
        if min(pyr[-1].shape[:2]) < 8:
            break
        pyr.append(cv2.pyrDown(pyr[-1]))
    return pyr


def extract_crops(
    image: np.ndarray,
    points_px: np.ndarray,
    tangents: np.ndarray,
    window_px: np.ndarray,
    *,
    crop_size: int = 48,
    rows: int | None = None,
    pyramid: list[np.ndarray] | None = None,
) -> np.ndarray:
    """Tangent-aligned crops: image (H, W, 3) uint8, points (N, 2) px, unit tangents (N, 2), window
    sides (N,) px -> (N, rows, crop_size, 3) uint8 (rows defaults to crop_size). Crop row axis =
    tangent, column axis = normal n = (t_y, -t_x); crop pixel (c, r) samples
    p + ((c - h) n + (r - hr) t) * window / crop_size
    with h = (crop_size - 1) / 2, hr = (rows - 1) / 2: the centre rows of the square crop. A
    pyramid level is used so the sampling step stays <= 1.5 px."""
    pts = np.asarray(points_px, float).reshape(-1, 2)
    tg = np.asarray(tangents, float).reshape(-1, 2)
    win = np.broadcast_to(np.asarray(window_px, float), (len(pts),))
    n_lev = int(np.ceil(np.log2(max(float(win.max(initial=1.0)) / crop_size / 1.5, 1.0)))) + 1
    pyr = pyramid if pyramid is not None else image_pyramid(image, n_lev)
    n_rows = crop_size if rows is None else int(rows)
    out = np.empty((len(pts), n_rows, crop_size, 3), np.uint8)
    step = win / crop_size
    # each crop's pyramid level: the finest whose sampling step is <= 1.5 px (or the coarsest)
    lev = np.clip(np.ceil(np.log2(np.maximum(step / 1.5, 1.0)) - 1e-9), 0, len(pyr) - 1)
    # crop pixel (c, r) offsets from the centre in crop px, across (c) and along (r); float32
    # maps (~1e-4 px at 4000 px; remap interpolates in 1/32 px)
    f32 = np.float32
    dc = (np.arange(crop_size) - (crop_size - 1) / 2.0).astype(f32)[None, None, :]
    dr = (np.arange(n_rows) - (n_rows - 1) / 2.0).astype(f32)[None, :, None]
    per_call = max(1, 32000 // n_rows)  # cv2.remap takes maps of fewer than 32767 rows
    for level in np.unique(lev).astype(int):
        on = np.flatnonzero(lev == level)
        for idx in np.array_split(on, -(-len(on) // per_call)):
            # the crops of one level as one remap: sampling maps (n * rows, crop_size); the
            # tangent t scaled to one crop px, the normal n = (t_y, -t_x)
            tx, ty = (tg[idx] * (step[idx] / 2.0**level)[:, None]).astype(f32).T[:, :, None, None]
            px, py = (pts[idx] / 2.0**level).astype(f32).T[:, :, None, None]
            out[idx] = cv2.remap(
                pyr[level],
                (px + ty * dc + tx * dr).reshape(-1, crop_size),
                (py - tx * dc + ty * dr).reshape(-1, crop_size),
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REFLECT101,
            ).reshape(len(idx), n_rows, crop_size, 3)
    return out


def crops_to_tensor(crops: np.ndarray) -> torch.Tensor:
    """(N, R, S, 3) uint8 -> (N, 3, R, S) float32 (channels-last memory), normalised as
    `models.corrector.normalise_crops` does (per-crop per-channel mean, per-crop std), computed
    on the contiguous (N, R*S, 3) layout: 2.3x faster than the strided reductions."""
    t = torch.from_numpy(np.ascontiguousarray(crops)).float()
    n, r, c, _ = t.shape
    pix = t.view(n, r * c, 3)
    flat = t.view(n, r * c * 3)
    var = (flat - flat.mean(1, keepdim=True)).square_().sum(1) / max(flat.shape[1] - 1, 1)
    std = var.sqrt_().clamp_min_(4.0).view(n, 1, 1)
    return ((pix - pix.mean(1, keepdim=True)) / std).view(t.shape).permute(0, 3, 1, 2)
