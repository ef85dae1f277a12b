"""EXIF orientation: an image is the image as its viewers show it, the tag applied (browsers,
OpenCV's imread, annotation tools and the datasets labelled with them)."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np

from backend.imaging import check_image, decode_rgb

API = "/api/v1"

# what each tag's viewer does to the stored pixels (EXIF 2.3: 6 = the 0th row is the right side)
TURN = {3: cv2.ROTATE_180, 6: cv2.ROTATE_90_CLOCKWISE, 8: cv2.ROTATE_90_COUNTERCLOCKWISE}


def _pattern(h: int = 40, w: int = 60) -> np.ndarray:
    """(h, w, 3) BGR: white left half, black right half, a grey top band (no symmetry)."""
    img = np.zeros((h, w, 3), np.uint8)
    img[:, : w // 2] = 255
    img[: h // 5] = 128
    return img


def _png_with_exif(image: np.ndarray, tiff: bytes) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    assert ok
    data = buf.tobytes()
    crc = struct.pack(">I", zlib.crc32(b"eXIf" + tiff) & 0xFFFFFFFF)
    chunk = struct.pack(">I", len(tiff)) + b"eXIf" + tiff + crc
    return data[:33] + chunk + data[33:]  # after the signature (8) and IHDR (25)


def test_check_and_decode_give_the_image_as_shown(exif_jpeg) -> None:
    raw = _pattern()
    for order in ("MM", "II"):
        for tag, turn in TURN.items():
            data = exif_jpeg(raw, tag, order=order)
            shown = cv2.rotate(raw, turn)
            media, w, h = check_image(data, max_pixels=10_000)
            assert (media, h, w) == ("image/jpeg", *shown.shape[:2])
            rgb = decode_rgb(data)
            assert rgb.shape == shown.shape
            assert np.abs(rgb[..., ::-1].astype(int) - shown).mean() < 3


def test_png_exif_chunk_is_applied_too(exif_jpeg) -> None:
    jpeg = exif_jpeg(_pattern(), 6)
    start = jpeg.index(b"Exif\x00\x00") + 6
    tiff = jpeg[start : start + 26]  # header 8 + count 2 + one entry 12 + next IFD 4
    data = _png_with_exif(_pattern(), tiff)
    assert check_image(data, max_pixels=10_000) == ("image/png", 40, 60)
    shown = cv2.rotate(_pattern(), cv2.ROTATE_90_CLOCKWISE)
    assert np.array_equal(decode_rgb(data)[..., ::-1], shown)


def test_untagged_images_are_as_stored() -> None:
    for ext in (".png", ".jpg"):
        ok, buf = cv2.imencode(ext, _pattern())
        assert check_image(buf.tobytes(), max_pixels=10_000)[1:] == (60, 40)
        assert decode_rgb(buf.tobytes()).shape == (40, 60, 3)


def test_a_tagged_upload_is_labelled_as_shown(stack, exif_jpeg) -> None:
    """A phone photo (tag 6) keeps its bytes; its size and the clicks' coordinates are those
    of the upright view, and the corrector looks at that view: shifted clicks come back onto
    the vertical line the view shows (stored, the line runs across the image)."""
    c, h = stack.client, stack.admin
    shown = np.full((240, 160, 3), 215, np.uint8)
    cv2.line(shown, (80, 10), (80, 229), (40, 35, 30), 7)
    stored = cv2.rotate(shown, cv2.ROTATE_90_COUNTERCLOCKWISE)  # the sensor's pixels
    data = exif_jpeg(stored, 6)
    pid = c.post(f"{API}/projects", json={"name": "exif", "categories": ["cable"]}, headers=h)
    pid = pid.json()["id"]
    r = c.post(
        f"{API}/projects/{pid}/images",
        headers=h,
        files={"file": ("phone.jpg", data, "image/jpeg")},
        data={"meta": "{}"},
    )
    assert r.status_code == 201, r.text
    img = r.json()
    assert (img["width"], img["height"]) == (160, 240)
    assert c.get(f"{API}/projects/{pid}/images/{img['id']}/file", headers=h).content == data
    clicks = [[84.0, v] for v in (30.0, 80.0, 130.0, 180.0, 210.0)]
    r = c.post(
        f"{API}/projects/{pid}/images/{img['id']}/correct",
        headers=h,
        json={"points": clicks, "width_px": 7},
    )
    assert r.status_code == 200, r.text
    (mask,) = r.json()["masks"]
    assert mask["rle"]["size"] == [240, 160]
    line = np.asarray(mask["points"], float)
    assert np.abs(line[:, 0] - 80).max() < 1.5  # on the line, not where it was clicked
