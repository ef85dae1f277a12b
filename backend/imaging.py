"""Checking uploaded image bytes: type by magic, size from the header (before decoding), decode.

Pixel coordinates are those of the image as stored, its raw pixel grid (the contract): an EXIF
orientation tag (a phone photo's 6: show it turned 90 degrees) is never applied. `decode_rgb`
ignores it, and `without_orientation` sets it to 1 (as stored) in the bytes dlolab stores, so
that browsers, OpenCV's `imread` and every other reader of a stored or exported image see the
grid the masks are in, not turned."""

from __future__ import annotations

import io
import struct
import zlib

import cv2
import numpy as np
from PIL import JpegImagePlugin, PngImagePlugin

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8"
EXIF_PREFIX = b"Exif\x00\x00"  # before the TIFF structure in a JPEG's APP1 segment
ORIENTATION_TAG = 0x0112
# What Pillow raises on bytes it cannot read as the format they claim to be.
PILLOW_ERRORS = (SyntaxError, OSError, ValueError, EOFError, struct.error)


class ImageRejected(ValueError):
    """Bytes that are not an acceptable PNG or JPEG; `too_large` for decompression bombs."""

    def __init__(self, message: str, *, too_large: bool = False) -> None:
        super().__init__(message)
        self.too_large = too_large


def _png_size(data: bytes) -> tuple[int, int]:
    """(width, height) from the IHDR chunk, by Pillow's PNG chunk reader. (Not Image.open: that
    reads every chunk up to the pixel data, and a bomb may be a bare IHDR, which check_image
    must still size to answer 413.)"""
    png = PngImagePlugin.PngStream(io.BytesIO(data[len(PNG_MAGIC) :]))
    try:
        cid, pos, length = png.read()
        if cid != b"IHDR":
            raise SyntaxError("no IHDR chunk first")
        png.call(cid, pos, length)
    except PILLOW_ERRORS as exc:
        raise ImageRejected("file: truncated PNG header") from exc
    return png.im_size


def _jpeg_header(data: bytes) -> JpegImagePlugin.JpegImageFile:
    """Pillow's JPEG with its header read (the segments up to the scan; no pixels decoded)."""
    try:
        return JpegImagePlugin.JpegImageFile(io.BytesIO(data))
    except PILLOW_ERRORS as exc:
        raise ImageRejected("file: JPEG without a frame header") from exc


def sniff_image(data: bytes) -> tuple[str, int, int]:
    """(media_type, width, height) from the header alone; ImageRejected when not PNG/JPEG."""
    if data.startswith(PNG_MAGIC):
        w, h = _png_size(data)
        return "image/png", w, h
    if data.startswith(JPEG_MAGIC):
        w, h = _jpeg_header(data).size
        return "image/jpeg", w, h
    raise ImageRejected("file: not a PNG or JPEG image")


def decode_checked(data: bytes, *, max_pixels: int) -> np.ndarray:
    """Bytes validated as a PNG/JPEG of at most `max_pixels`, decoded as stored (8 or 16 bits,
    its channels, no EXIF rotation): (H, W) or (H, W, C). ImageRejected naming what is wrong."""
    if not data:
        raise ImageRejected("file: empty")
    _, w, h = sniff_image(data)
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
    return image


def check_image(data: bytes, *, max_pixels: int) -> tuple[str, int, int]:
    """Validate bytes as a decodable PNG/JPEG of at most `max_pixels`; returns (type, w, h)."""
    image = decode_checked(data, max_pixels=max_pixels)
    return sniff_image(data)[0], image.shape[1], image.shape[0]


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
        if tag == ORIENTATION_TAG:
            return at + 8 if kind == 3 and count == 1 else None
    return None


def _exif_tiff(data: bytes) -> bytes | None:
    """The EXIF TIFF structure of PNG/JPEG bytes as Pillow reads it from the header (a JPEG's
    first APP1 Exif segment, a PNG's eXIf chunk before the pixel data); None without one."""
    try:
        if data.startswith(JPEG_MAGIC):
            exif = _jpeg_header(data).info.get("exif")
        elif data.startswith(PNG_MAGIC):
            exif = PngImagePlugin.PngImageFile(io.BytesIO(data)).info.get("exif")
        else:
            return None
    except (ImageRejected, *PILLOW_ERRORS):
        return None
    if not isinstance(exif, bytes) or not exif.startswith(EXIF_PREFIX):
        return None
    return exif[len(EXIF_PREFIX) :]


def _orientation_in(data: bytes) -> tuple[int, int, str, int] | None:
    """(offset in `data` of the EXIF TIFF structure, offset in that of the orientation's SHORT
    value, its byte order, the value), or None where there is no such tag or the EXIF bytes
    are not where the format has them (after "Exif\\0\\0" in a JPEG's APP1 segment, at the
    start of a PNG's eXIf chunk)."""
    tiff = _exif_tiff(data)
    if tiff is None:
        return None
    at = _tiff_orientation_at(tiff)
    if at is None:
        return None
    head = tiff[: at + 2]  # IFD0 up to the value: where the TIFF starts in `data`
    if data.startswith(JPEG_MAGIC):
        found = data.find(EXIF_PREFIX + head)
        start = found + len(EXIF_PREFIX)
    else:
        found = data.find(head)
        start = found
        if found < 8 or data[found - 4 : found] != b"eXIf":
            return None
    if found < 0:
        return None
    e = "<" if tiff[:2] == b"II" else ">"
    (value,) = struct.unpack(e + "H", tiff[at : at + 2])
    return start, at, e, value


def without_orientation(data: bytes) -> tuple[bytes, int | None]:
    """PNG/JPEG bytes -> (the same bytes with an EXIF orientation tag set to 1, the tag's value
    before; None where there was none). Only the tag's value changes (and a PNG chunk's CRC);
    bytes it cannot follow are returned as they are."""
    found = _orientation_in(data)
    if found is None:
        return data, None
    start, at, e, value = found
    if value == 1:
        return data, 1
    out = bytearray(data)
    out[start + at : start + at + 2] = struct.pack(e + "H", 1)
    if data.startswith(PNG_MAGIC):  # the eXIf chunk's CRC, over its type and data
        (length,) = struct.unpack(">I", data[start - 8 : start - 4])
        end = start + length
        out[end : end + 4] = struct.pack(">I", zlib.crc32(out[start - 4 : end]) & 0xFFFFFFFF)
    return bytes(out), value
