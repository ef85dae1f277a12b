import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from workers.labeling.geometry import Intrinsics
from workers.labeling.projection import project_visible


def _peerdata() -> Path:
    env = os.environ.get("DLOLAB_PEERDATA")
    if env:
        return Path(env)
    root = Path(__file__).resolve().parents[3]  # repo root
    return root / ".." / "shared" / "peerdata"


DATA = _peerdata() / "GNN_DMLO" / "example_synthetic_dataset_converted"
INTR = Intrinsics(640, 480, 525.0, 525.0, 340.0, 230.0)


@pytest.mark.skipif(not DATA.is_dir(), reason="GNN_DMLO peerdata folder absent")
def test_projection_lands_on_right_instance():
    samples = sorted(p.name.split("_")[0] for p in DATA.glob("*_pose.txt"))
    assert samples
    hit = total = 0
    for s in samples:
        T_world_camera = np.loadtxt(DATA / f"{s}_pose.txt")
        labels = cv2.imread(str(DATA / f"{s}_instances.png"), cv2.IMREAD_UNCHANGED)
        curves = json.loads((DATA / f"{s}_curves3d.json").read_text())
        bg = int(labels.max())
        for i, (_, pts) in enumerate(curves.items()):
            lab = i + 1
            assert lab != bg
            near = cv2.dilate((labels == lab).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            uv, _, runs = project_visible(np.asarray(pts, float), T_world_camera, INTR)
            for r in runs:
                px = np.round(uv[r]).astype(int)
                inside = (px[:, 0] >= 0) & (px[:, 0] < 640) & (px[:, 1] >= 0) & (px[:, 1] < 480)
                px = px[inside]
                hit += int(near[px[:, 1], px[:, 0]].sum())
                total += len(px)
    assert total > 500
    assert hit / total >= 0.95, hit / total
