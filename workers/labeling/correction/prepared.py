"""One image made ready for correction (`PreparedImage`): the per-image work done once.

As segment-anything's SamPredictor sets its image once for several prompts: every line of one
image (and every later call on the same image: a polish after the rounds, annotations after
the instances) shares the image's pyramid, blurred copy and edge image, each computed when
first needed."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .crops import image_pyramid

__all__ = ["PreparedImage", "blurred", "edge_image", "sample_colours"]


def blurred(image: np.ndarray) -> np.ndarray:
    """float32 3x3 box mean of an image, for colour sampling."""
    return cv2.blur(image, (3, 3)).astype(np.float32)


_EDGE_SIGMA_PX = 0.7
# cv2's kernel for a float image: 2 * round(4 sigma) + 1 taps
_EDGE_RADIUS_PX = int(round(4 * _EDGE_SIGMA_PX))


def edge_image(image: np.ndarray) -> np.ndarray:
    """float32 lightly blurred image for `silhouette` (sigma 0.7 px: noise, not the edges)."""
    return cv2.GaussianBlur(image.astype(np.float32), (0, 0), _EDGE_SIGMA_PX)


def sample_colours(blur: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(H, W, 3) 3x3-box-blurred image (`blurred`), (N, 2) px -> (N, 3) float colours
    (bilinear)."""
    p = np.asarray(pts, np.float32).reshape(-1, 2)
    return cv2.remap(
        blur,
        p[:, 0][None],
        p[:, 1][None],
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT101,
    )[0].astype(float)


@dataclass(frozen=True, eq=False)
class PreparedImage:
    """An (H, W, 3) uint8 RGB image and what the corrector derives from it, each made on first
    use and kept (`pyramid`, `blurred`, `edges`); safe to share between threads (at worst two
    threads make the same value once each)."""

    image: np.ndarray
    _made: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        image = self.image
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError("image: expected (H, W, 3) uint8 RGB")

    def pyramid(self, levels: int) -> list[np.ndarray]:
        """`image_pyramid(image, levels)`; made again where the kept one has fewer levels."""
        pyr = self._made.get("pyramid")
        if pyr is None or len(pyr) < levels:
            pyr = self._made["pyramid"] = image_pyramid(self.image, levels)
        return pyr

    @property
    def blurred(self) -> np.ndarray:
        """(H, W, 3) float32 3x3 box mean (`blurred`), for colour sampling."""
        out = self._made.get("blurred")
        if out is None:
            out = self._made["blurred"] = blurred(self.image)
        return out

    def edges_near(self, points: np.ndarray, reach: float) -> tuple[np.ndarray, np.ndarray]:
        """The edge image (`edges`) over the bounding box of points (N, 2) px grown by reach
        px (clipped to the image) -> (its (h, w, 3) float32 crop, the crop's origin (2,) px
        (x0, y0)): the full image's values there (the blur made with its 3 px kernel radius
        and 1 px more around the crop), without blurring the whole image (a DLO's lines span
        a part of it; 2-4 ms a call on 896x672). A slice of `edges` where that is made."""
        H, W = self.image.shape[:2]
        p = np.asarray(points, float).reshape(-1, 2)
        x0, y0 = (max(int(np.floor(p[:, j].min() - reach)), 0) for j in (0, 1))
        x1 = min(int(np.ceil(p[:, 0].max() + reach)) + 1, W)
        y1 = min(int(np.ceil(p[:, 1].max() + reach)) + 1, H)
        origin = np.array([x0, y0], float)
        full = self._made.get("edges")
        if full is not None or (x1 - x0) * (y1 - y0) >= 0.8 * H * W:
            return self.edges[y0:y1, x0:x1], origin
        m = _EDGE_RADIUS_PX + 1
        a0, b0 = max(x0 - m, 0), max(y0 - m, 0)
        crop = edge_image(self.image[b0 : min(y1 + m, H), a0 : min(x1 + m, W)])
        return crop[y0 - b0 : y1 - b0, x0 - a0 : x1 - a0], origin

    @property
    def edges(self) -> np.ndarray:
        """(H, W, 3) float32 lightly blurred image (`edge_image`), for the silhouette."""
        out = self._made.get("edges")
        if out is None:
            out = self._made["edges"] = edge_image(self.image)
        return out
