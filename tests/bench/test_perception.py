"""bench.perception runs on an mBEST-layout folder and reports its figures."""

from __future__ import annotations

import cv2
import numpy as np

from bench.perception import bench
from workers.planning.instances import render_band


def test_bench_perception_on_a_tiny_split(tmp_path):
    t = np.linspace(0, 1, 400)
    for s, k in (("S1", 1), ("S2", 2)):
        (tmp_path / "mBEST" / s / "images").mkdir(parents=True)
        (tmp_path / "mBEST" / s / "labels_png").mkdir(parents=True)
        label = np.zeros((240, 320), np.uint8)
        img = np.full((240, 320, 3), 20, np.uint8)
        for j in range(k):
            P = np.stack([20 + 280 * t, 60 + 120 * j + 30 * np.sin(4 * t + j)], 1)
            band = render_band(label.shape, P, 9.0)
            label[band] = j + 1
            img[band] = (200, 80 + 100 * j, 120)
        cv2.imwrite(str(tmp_path / "mBEST" / s / "images" / "img0.jpg"), img)
        cv2.imwrite(str(tmp_path / "mBEST" / s / "labels_png" / "img0.png"), label)
    out = bench(tmp_path)
    assert "skipped" in out["mBEST_eval"]
    figs = out["mBEST"]
    assert set(figs) == {
        f"{v}/{m}" for v in ("clean", "as_stored") for m in ("band", "mask", "image")
    }
    for f in figs.values():
        assert f["images"] == 2 and f["count_accuracy"] == 1.0
        assert f["mean_instance_iou"] > 0.9 and f["ms_p50"] > 0
