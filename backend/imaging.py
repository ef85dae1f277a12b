"""Checking uploaded image bytes: type by magic, size from the header (before decoding), decode.

Pixel coordinates are those of the image as stored, its raw pixel grid (the contract): an EXIF
orientation tag (a phone photo's 6: show it turned 90 degrees) is never applied. `decode_rgb`
ignores it, and `without_orientation` sets it to 1 (as stored) in the bytes dlolab stores, so
that browsers, OpenCV's `imread` and every other reader of a stored or exported image see the
grid the masks are in, not turned."""

from __future__ import annotations

import struct
import zlib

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
    """Validate bytes as a decodable PNG/JPEG of at most `max_pixels`; returns (type, w, h)."""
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
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ImageRejected("file: the image does not decode")
    if image.shape[1] != w or image.shape[0] != h:
        raise ImageRejected("file: header size and decoded size differ")
    return media, w, h


def decode_rgb(data: bytes) -> np.ndarray:
    """Decode stored bytes to (H, W, 3) uint8 RGB, as stored (an EXIF orientation ignored)."""
    image = cv2.imdecode(
        np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
    )
    if image is None:
        raise ImageRejected("file: the image does not decode")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _tiff_orientation_at(tiff: bytes) -> int | None:
    """Offset in a TIFF structure (EXIF) of IFD0's orientation value (a SHORT), or None."""
    if len(tiff) < 8 or tiff[:4] not in (b"II*\x00", b"MM\x00*"):
        return None
    e = "<" if tiff[:2] == b"II" else ">"
    (ifd,) = struct.unpack(e + "I", tiff[4:8])
    if ifd + 2 > len(tiff):
        return None
    (n,) = struct.unpack(e + "H", tiff[ifd : ifd + 2])
    for k in range(n):
        at = ifd + 2 + 12 * k
        if at + 12 > len(tiff):
            return None
        tag, kind, count = struct.unpack(e + "HHI", tiff[at : at + 8])
        if tag == 0x0112:  # orientation
            return at + 8 if kind == 3 and count == 1 else None
    return None


def _reset_orientation(tiff: bytes) -> tuple[bytes, int | None]:
    """(TIFF bytes with IFD0's orientation set to 1, the value it had; None: no such tag)."""
    at = _tiff_orientation_at(tiff)
    if at is None:
        return tiff, None
    e = "<" if tiff[:2] == b"II" else ">"
    (value,) = struct.unpack(e + "H", tiff[at : at + 2])
    if value == 1:
        return tiff, 1
    return tiff[:at] + struct.pack(e + "H", 1) + tiff[at + 2 :], value


def without_orientation(data: bytes) -> tuple[bytes, int | None]:
    """PNG/JPEG bytes -> (the same bytes with an EXIF orientation tag set to 1, the tag's value
    before; None where there was none). Only the tag's value changes (and a PNG chunk's CRC);
    bytes it cannot follow are returned as they are."""
    if data.startswith(b"\xff\xd8"):
        i = 2
        while i + 4 <= len(data) and data[i] == 0xFF:
            marker = data[i + 1]
            if marker == 0xDA or 0xD0 <= marker <= 0xD9:  # start of scan: no more headers
                break
            (length,) = struct.unpack(">H", data[i + 2 : i + 4])
            seg = data[i + 4 : i + 2 + length]
            if marker == 0xE1 and seg.startswith(b"Exif\x00\x00"):
                tiff, value = _reset_orientation(seg[6:])
                if value is not None:
                    start = i + 4 + 6
                    return data[:start] + tiff + data[start + len(tiff) :], value
            i += 2 + length
        return data, None
    if data.startswith(PNG_MAGIC):
        i = len(PNG_MAGIC)
        while i + 12 <= len(data):
            (length,) = struct.unpack(">I", data[i : i + 4])
            kind = data[i + 4 : i + 8]
            if kind == b"eXIf":
                tiff, value = _reset_orientation(data[i + 8 : i + 8 + length])
                if value is None or value == 1:
                    return data, value
                crc = struct.pack(">I", zlib.crc32(kind + tiff) & 0xFFFFFFFF)
                return data[: i + 8] + tiff + crc + data[i + 12 + length :], value
            if kind in (b"IDAT", b"IEND"):  # (an eXIf chunk comes before the image data)
                break
            i += 12 + length
    return data, None
