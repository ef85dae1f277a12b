"""Checking uploaded image bytes: type by magic, size from the header (before decoding), decode."""

from __future__ import annotations

import struct

import cv2
import numpy as np

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class ImageRejected(ValueError):
    """Bytes that are not an acceptable PNG or JPEG; `too_large` for decompression bombs."""

    def __init__(self, message: str, *, too_large: bool = False) -> None:
        super().__init__(message)
        self.too_large = too_large


def _jpeg_size(data: bytes) -> tuple[int, int]:
    i = 2
    n = len(data)
    while i + 9 < n:
        if data[i] != 0xFF:
            i += 1
            continue
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return w, h
        i += 2 + length
    raise ImageRejected("file: JPEG without a frame header")


def sniff_image(data: bytes) -> tuple[str, int, int]:
    """(media_type, width, height) from the header alone; ImageRejected when not PNG/JPEG."""
    if data.startswith(PNG_MAGIC):
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise ImageRejected("file: truncated PNG header")
        w, h = struct.unpack(">II", data[16:24])
        return "image/png", w, h
    if data.startswith(b"\xff\xd8"):
        w, h = _jpeg_size(data)
        return "image/jpeg", w, h
    raise ImageRejected("file: not a PNG or JPEG image")


def check_image(data: bytes, *, max_pixels: int) -> tuple[str, int, int]:
    """Validate bytes as a decodable PNG/JPEG of at most `max_pixels`; returns (type, w, h)
    of the image as shown (an EXIF orientation applied, as `decode_rgb` does)."""
    if not data:
        raise ImageRejected("file: empty")
    media, w, h = sniff_image(data)
    if w <= 0 or h <= 0:
        raise ImageRejected(f"file: bad image size {w}x{h}")
    if w * h > max_pixels:
        raise ImageRejected(
            f"file: image of {w}x{h} pixels exceeds the limit of {max_pixels} pixels",
            too_large=True,
        )
    # decoded as `decode_rgb` decodes it: an EXIF orientation applied, as browsers, OpenCV's
    # imread and annotation tools show the image (a phone photo's tag 6 turns it by 90 degrees;
    # mBEST's S2/img8 is labelled so). Its width and height are those of that view.
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ImageRejected("file: the image does not decode")
    if image.shape[:2] not in ((h, w), (w, h)):
        raise ImageRejected("file: header size and decoded size differ")
    return media, image.shape[1], image.shape[0]


def decode_rgb(data: bytes) -> np.ndarray:
    """Decode stored bytes to (H, W, 3) uint8 RGB, an EXIF orientation applied (`check_image`)."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ImageRejected("file: the image does not decode")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
