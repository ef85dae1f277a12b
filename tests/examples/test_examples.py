"""The examples/ scripts run at their small defaults and do what their docstrings say."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
SCRIPTS = sorted(EXAMPLES.glob("[0-9][0-9]_*.py"))


def load(name: str) -> ModuleType:
    """Import examples/<name>.py as a module (its file name starts with a digit)."""
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_there_are_four_examples() -> None:
    assert [p.stem[:2] for p in SCRIPTS] == ["01", "02", "03", "04"]


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.stem)
def test_help_names_how_to_run(script: Path) -> None:
    out = subprocess.run(
        [sys.executable, str(script), "--help"], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert f"examples/{script.name}" in out.stdout  # the docstring's how-to-run line


@pytest.fixture(scope="module")
def coco_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """Example 01 in process (CNN correction, 2 views of 1 DLO): its COCO file and dict."""
    path = tmp_path_factory.mktemp("coco") / "coco.json"
    coco = load("01_label_recording").main(["--in-process", "--out", str(path)])
    return path, coco


def test_label_recording_exports_one_mask_per_view(coco_file: tuple[Path, dict]) -> None:
    path, coco = coco_file
    assert json.loads(path.read_text()) == coco
    assert len(coco["images"]) == 2
    assert [c["name"] for c in coco["categories"]] == ["cable"]
    assert sorted(a["image_id"] for a in coco["annotations"]) == sorted(
        i["id"] for i in coco["images"]
    )
    assert all(a["dlolab_source"] == "instance" and a["area"] > 200 for a in coco["annotations"])


def test_load_coco_decodes_every_mask(coco_file: tuple[Path, dict]) -> None:
    path, coco = coco_file
    summary = load("04_load_coco").main([str(path)])
    assert len(summary) == len(coco["annotations"]) == 2
    for row, ann in zip(
        summary, sorted(coco["annotations"], key=lambda a: a["image_id"]), strict=True
    ):
        assert row["image_id"] == ann["image_id"]
        assert row["pixels"] == ann["area"] > 200  # the decoded RLE has the stated area


def test_correct_clicks_beats_the_clicks(tmp_path: Path) -> None:
    out = tmp_path / "overlay.png"
    result = load("02_correct_clicks").main(["--out", str(out)])
    assert result["iou"] > 0.85 and result["iou"] > result["iou_clicks"] + 0.3
    import cv2

    overlay = cv2.imread(str(out))
    assert overlay is not None and overlay.shape[:2] == result["mask"].shape


def test_planning_session_reduces_the_error() -> None:
    errors = load("03_planning_session").main(["--steps", "4"])
    assert len(errors) == 5
    assert errors[-1] < 0.75 * errors[0]
    steps = zip(errors, errors[1:], strict=False)
    assert all(b < a + 0.002 for a, b in steps)  # no step makes it worse
