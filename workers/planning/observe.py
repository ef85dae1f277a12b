"""A planning session's observation as the cell sees it -> what the session saw.

A binary mask (with the camera and the table plane), an RGB photo of one DLO on the table
segmented by the session's colour key (the DLO's colour against the table's), or a point cloud
(robot frame; the table plane fitted and removed, `workers.planning.pointcloud`) all become a
mask, and the mask goes through the line-graph perception (`workers.planning.perception`): the
DLO's dense pixel polyline, its 16 nodes on the table and its measured length.

A session expects one DLO of its own length: `see_mask` raises `BadObservation` (naming the
problem: `no DLO`, `several DLOs`, `length`) for a mask with none, with two or more of a
quarter of the session's length or longer, or whose DLO is more than `length_tolerance` off
the session's length.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from workers.planning.perception import perceive_all

LENGTH_TOLERANCE = 0.25  # an observed DLO more than this fraction off the session's: a 422
SECOND_DLO_FRACTION = 0.25  # a second line graph this long (of the session's length): two DLOs
MIN_KEY_SEPARATION = 10.0  # Lab units (L weighted): the DLO's and table's colours must differ
L_WEIGHT = 0.5  # lightness counts half in colour distances (shading changes it most)


class BadObservation(ValueError):
    """An observation the session cannot use: `problem` is `no DLO`, `several DLOs` or
    `length`; the message says what was found."""

    def __init__(self, problem: str, message: str) -> None:
        super().__init__(message)
        self.problem = problem


@dataclass(frozen=True)
class Seen:
    """What a session saw: the mask perception ran on, the DLO's 16 nodes (16, 2) m, its length
    m, its dense (M, 2) px polyline and width px, the table plane used and the DLOs found."""

    mask: np.ndarray
    shape: np.ndarray
    length: float
    dense_px: np.ndarray
    width_px: float
    table_z: float
    n_dlos: int


def _lab(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 RGB -> (..., 3) float32 Lab with L weighted by L_WEIGHT."""
    a = np.asarray(rgb, dtype=np.float32).reshape(-1, 1, 3) / 255.0
    lab = cv2.cvtColor(a, cv2.COLOR_RGB2LAB).reshape(np.shape(rgb))
    lab[..., 0] *= L_WEIGHT
    return lab


def key_separation(dlo_rgb: Any, table_rgb: Any) -> float:
    """Distance between the key's two colours (Lab, L weighted)."""
    return float(np.linalg.norm(_lab(np.array([dlo_rgb]))[0] - _lab(np.array([table_rgb]))[0]))


def _table_light(image: np.ndarray, table_rgb: Any) -> np.ndarray:
    """(H, W, 1) float32 per-pixel gains that bring the photo's local table brightness to the
    key's table colour's (0.25-4): the local table colour is a wide median (the DLO covers
    little of any window), taken on a reduced image."""
    H, W = image.shape[:2]
    f = max(1, min(H, W) // 120)
    small = cv2.resize(image, (max(1, W // f), max(1, H // f)), interpolation=cv2.INTER_AREA)
    k = max(3, (min(small.shape[:2]) // 6) | 1)
    bg = cv2.medianBlur(small, min(k, 255))
    bg = cv2.resize(bg, (W, H), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    gain = (float(np.sum(table_rgb)) + 24.0) / (bg.sum(axis=-1, keepdims=True) + 24.0)
    return np.clip(gain, 0.25, 4.0)


def colour_mask(
    image: np.ndarray,
    dlo_rgb: Any,
    table_rgb: Any,
    *,
    blur_px: int = 5,
    close_px: int = 5,
    refine: int = 3,
) -> np.ndarray:
    """(H, W, 3) uint8 RGB photo -> (H, W) bool DLO mask by the colour key.

    The photo's lighting is first evened out: each pixel is scaled by the gain that brings the
    local table brightness (a wide median) to the key's table colour's, so a gradient of light
    dims the DLO and the table alike. Then, in Lab (lightness weighted half, so
    that shading moves a pixel less than a change of hue does), each pixel of the slightly
    blurred photo is placed on the line from the table's colour to the DLO's: it is the DLO's
    when it lies past the middle (nearer the DLO's colour) and not farther off that line than
    the two colours are apart (other objects, glare). The two colours are then refined
    `refine` times as the means of the pixels so classified (a key named roughly, "red" for a
    dark red rope, still finds it), each kept nearer its own key colour than the other's. A 3x3
    opening removes speckle, a closing fills pinholes."""
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError("image: expected an RGB photo")
    img = image if blur_px <= 1 else cv2.GaussianBlur(image, (blur_px | 1, blur_px | 1), 0)
    even = np.clip(img.astype(np.float32) * _table_light(img, table_rgb), 0, 255)
    lab = _lab(even.astype(np.uint8))
    key_t, key_d = _lab(np.array([table_rgb]))[0], _lab(np.array([dlo_rgb]))[0]
    if float(np.linalg.norm(key_d - key_t)) < 1e-6:
        raise ValueError("colour_key: the DLO's and the table's colours are the same")
    t0, d1 = key_t, key_d
    min_px = max(20, lab.shape[0] * lab.shape[1] // 20000)
    for it in range(refine + 1):
        d = d1 - t0
        sep2 = float(d @ d)
        rel = lab - t0
        t = rel @ d / sep2
        perp = np.linalg.norm(rel - t[..., None] * d, axis=-1)
        fg = (t > 0.5) & (perp < max(np.sqrt(sep2), 2 * MIN_KEY_SEPARATION))
        if it == refine or fg.sum() < min_px or (~fg).sum() < min_px:
            break
        new_d, new_t = lab[fg].mean(axis=0), lab[~fg].mean(axis=0)
        if np.linalg.norm(new_d - key_d) >= np.linalg.norm(new_d - key_t):
            break  # (what was found is not the key's DLO colour: keep the key's)
        if np.linalg.norm(new_d - new_t) < MIN_KEY_SEPARATION:
            break
        t0, d1 = new_t, new_d
    out = fg.astype(np.uint8)
    out = cv2.morphologyEx(out, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    if close_px > 1:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close_px, close_px))
        out = cv2.morphologyEx(out, cv2.MORPH_CLOSE, k)
    return out.astype(bool)


def see_mask(
    mask: np.ndarray,
    *,
    intrinsics: Any,
    T_robot_camera: np.ndarray,
    table_z: float,
    previous: np.ndarray | None,
    length: float,
    length_tolerance: float = LENGTH_TOLERANCE,
) -> Seen:
    """(H, W) bool mask -> the one DLO a session of `length` m expects (BadObservation)."""
    found = perceive_all(
        mask, intrinsics=intrinsics, T_robot_camera=T_robot_camera, table_z=table_z,
        previous=previous,
    )  # fmt: skip
    dlos = [p for p in found if p.length >= SECOND_DLO_FRACTION * length]
    if not dlos:
        extra = f" (only pieces up to {found[0].length:.3f} m long)" if found else ""
        raise BadObservation("no DLO", f"no DLO found{extra}")
    if len(dlos) > 1:
        lens = ", ".join(f"{p.length:.3f}" for p in dlos)
        raise BadObservation(
            "several DLOs", f"{len(dlos)} DLOs found ({lens} m long) where the session expects one"
        )
    p = dlos[0]
    off = abs(p.length - length) / length
    if off > length_tolerance:
        raise BadObservation(
            "length",
            f"the DLO found is {p.length:.3f} m long, {100 * off:.0f} % off the session's "
            f"{length:.3f} m (at most {100 * length_tolerance:.0f} %)",
        )
    return Seen(
        mask=np.asarray(mask, dtype=bool),
        shape=np.asarray(p.shape, dtype=np.float64),
        length=float(p.length),
        dense_px=np.asarray(p.dense_px),
        width_px=float(p.width_px),
        table_z=float(table_z),
        n_dlos=len(found),
    )
