"""Load a dlolab COCO export with pycocotools and decode its masks.

Shows what a training script does with `GET /projects/{pid}/export/coco`: `pycocotools.coco.COCO`
loads the file, `annToMask` decodes each annotation's RLE into an (H, W) uint8 mask, and the
dlolab fields (`dlolab_source`, `dlolab_instance_id`) say which 3D instance or 2D annotation a
mask comes from.

    .venv/bin/python examples/04_load_coco.py export.json

With no file: one is made first by a small in-process label job (examples/01_label_recording.py
--in-process --correction none).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """Command-line options."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("coco", nargs="?", type=Path, help="a COCO JSON file (default: make one)")
    return p.parse_args(argv)


def make_export(path: Path) -> None:
    """Write a small synthetic project's COCO export to `path` with example 01."""
    spec = importlib.util.spec_from_file_location("label_recording", HERE / "01_label_recording.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.main(["--in-process", "--correction", "none", "--out", str(path)])


def describe(path: Path) -> list[dict]:
    """Load `path` with pycocotools and print one line per mask; returns a summary per mask
    (image id, category, source, area from the RLE, pixels of the decoded mask)."""
    from pycocotools.coco import COCO

    coco = COCO(str(path))
    names = {c["id"]: c["name"] for c in coco.loadCats(coco.getCatIds())}
    summary = []
    for img in coco.loadImgs(coco.getImgIds()):
        for ann in coco.loadAnns(coco.getAnnIds(imgIds=img["id"])):
            mask = coco.annToMask(ann)  # (H, W) uint8 0/1
            assert mask.shape == (img["height"], img["width"])
            row = {
                "image_id": img["id"],
                "category": names[ann["category_id"]],
                "source": ann.get("dlolab_source"),
                "instance_id": ann.get("dlolab_instance_id"),
                "area": float(ann["area"]),
                "pixels": int(np.count_nonzero(mask)),
            }
            summary.append(row)
            print(
                f"image {img['id']} ({img['file_name']}, {img['width']}x{img['height']}): "
                f"{row['category']} from {row['source']} {row['instance_id']}, "
                f"{row['pixels']} px, bbox {[round(v) for v in ann['bbox']]}"
            )
    print(f"{len(summary)} masks in {len(coco.getImgIds())} images")
    return summary


def main(argv: list[str] | None = None) -> list[dict]:
    """Run the example; returns describe()'s summary."""
    args = parse_args(argv)
    if args.coco:
        return describe(args.coco)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "coco.json"
        make_export(path)
        json.loads(path.read_text())  # a plain JSON file, as the API serves it
        return describe(path)


if __name__ == "__main__":
    main()
