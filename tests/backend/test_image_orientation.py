"""EXIF orientation: pixel coordinates are those of the image as stored (its raw pixel grid,
the contract), never turned: the server ignores the tag and stores the bytes with it set to 1,
so that browsers and OpenCV's imread show the same grid."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np

from backend.imaging import check_image, decode_rgb, without_orientation

API = "/api/v1"
H, W = 40, 60


def _pattern(h: int = H, w: int = W) -> np.ndarray:
    """(h, w, 3) BGR: white left half, black right half, a grey top band (no symmetry)."""
    img = np.zeros((h, w, 3), np.uint8)
    img[:, : w // 2] = 255
    img[: h // 5] = 128
    return img


def _imread(data: bytes) -> np.ndarray:
    """What cv2.imread-style readers see: OpenCV applies an EXIF orientation by default."""
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def _png_with_exif(image: np.ndarray, tiff: bytes) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    assert ok
    data = buf.tobytes()
    crc = struct.pack(">I", zlib.crc32(b"eXIf" + tiff) & 0xFFFFFFFF)
    chunk = struct.pack(">I", len(tiff)) + b"eXIf" + tiff + crc
    return data[:33] + chunk + data[33:]  # after the signature (8) and IHDR (25)


def _png_chunks_ok(data: bytes) -> bool:
    i = 8
    while i + 12 <= len(data):
        (n,) = struct.unpack(">I", data[i : i + 4])
        kind, body = data[i + 4 : i + 8], data[i + 8 : i + 8 + n]
        (crc,) = struct.unpack(">I", data[i + 8 + n : i + 12 + n])
        if zlib.crc32(kind + body) & 0xFFFFFFFF != crc:
            return False
        i += 12 + n
    return i == len(data)


def test_jpeg_orientation_is_reset_in_place(exif_jpeg) -> None:
    for order in ("MM", "II"):
        for tag in (3, 6, 8):
            data = exif_jpeg(_pattern(), tag, order=order)
            if tag != 3:
                assert _imread(data).shape[:2] == (W, H)  # the test image really is tagged
            out, before = without_orientation(data)
            assert before == tag and len(out) == len(data)
            assert sum(a != b for a, b in zip(out, data, strict=True)) == 1  # the tag's value
            assert np.abs(_imread(out).astype(int) - _pattern()).mean() < 3  # as stored
            assert without_orientation(out) == (out, 1)


def test_png_exif_orientation_is_reset_with_its_crc(exif_jpeg) -> None:
    jpeg = exif_jpeg(_pattern(), 6)
    start = jpeg.index(b"Exif\x00\x00") + 6
    tiff = jpeg[start : start + 26]  # header 8 + count 2 + one entry 12 + next IFD 4
    data = _png_with_exif(_pattern(), tiff)
    assert _imread(data).shape[:2] == (W, H)
    out, before = without_orientation(data)
    assert before == 6 and _png_chunks_ok(out)
    assert np.array_equal(_imread(out), _pattern())


def test_check_and_decode_give_the_grid_as_stored(exif_jpeg) -> None:
    data = exif_jpeg(_pattern(), 6)
    assert check_image(data, max_pixels=10_000) == ("image/jpeg", W, H)
    rgb = decode_rgb(data)
    assert rgb.shape == (H, W, 3)
    assert np.abs(rgb[..., ::-1].astype(int) - _pattern()).mean() < 3


def test_bytes_without_a_tag_are_unchanged(exif_jpeg) -> None:
    ok, png = cv2.imencode(".png", _pattern())
    ok, jpg = cv2.imencode(".jpg", _pattern())
    for data in (png.tobytes(), jpg.tobytes(), b"", b"\xff\xd8\xff", b"\xff\xd8\xff\xe1\x00\x02"):
        assert without_orientation(data) == (data, None)
    tagged = exif_jpeg(_pattern(), 6)
    cut = tagged[: tagged.index(b"Exif") + 12]  # the EXIF segment cut short
    assert without_orientation(cut) == (cut, None)


def test_a_tagged_upload_is_stored_and_labelled_as_stored(stack, exif_jpeg) -> None:
    """A phone photo (tag 6) keeps its size and pixels; its stored copy has the tag set to 1
    (the one change), and the corrector looks at the grid the clicks are in: shifted clicks
    come back onto the line the stored pixels show. A recording's images the same."""
    import io
    import json
    import zipfile

    c, h = stack.client, stack.admin
    stored = np.full((160, 240, 3), 215, np.uint8)
    cv2.line(stored, (10, 80), (229, 80), (40, 35, 30), 7)  # shown turned, it runs down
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
    assert (img["width"], img["height"]) == (240, 160)
    kept = c.get(f"{API}/projects/{pid}/images/{img['id']}/file", headers=h).content
    assert kept == without_orientation(data)[0] != data
    assert _imread(kept).shape[:2] == (160, 240)
    clicks = [[u, 84.0] for u in (30.0, 80.0, 130.0, 180.0, 210.0)]
    r = c.post(
        f"{API}/projects/{pid}/images/{img['id']}/correct",
        headers=h,
        json={"points": clicks, "width_px": 7},
    )
    assert r.status_code == 200, r.text
    (mask,) = r.json()["masks"]
    assert mask["rle"]["size"] == [160, 240]
    line = np.asarray(mask["points"], float)
    assert np.abs(line[:, 1] - 80).max() < 1.5  # on the line, not where it was clicked

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("a.jpg", exif_jpeg(_pattern(), 8, order="II"))
        z.writestr("poses.json", json.dumps({"a.jpg": np.eye(4).tolist()}))
    r = c.post(
        f"{API}/projects/{pid}/images/import",
        headers=h,
        files={"file": ("rec.zip", buf.getvalue(), "application/zip")},
    )
    assert r.status_code == 201, r.text
    (rec,) = r.json()["images"]
    kept = c.get(f"{API}/projects/{pid}/images/{rec['id']}/file", headers=h).content
    assert without_orientation(kept) == (kept, 1)
    assert (rec["width"], rec["height"]) == (W, H) == _imread(kept).shape[1::-1]
