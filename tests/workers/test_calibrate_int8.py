"""The shipped int8 calibrations are what their CLIs make (seeded, from synthetic data only)."""

import json

import pytest

from models.corrector import DEFAULT_WEIGHTS
from workers.training.corrector_data import GNN_DIR


@pytest.mark.skipif(not GNN_DIR.is_dir(), reason="no GNN_DMLO renders")
def test_the_shipped_int8_calibration_is_reproduced_by_its_cli(capsys):
    from workers.training.calibrate_int8 import main

    shipped = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())["int8"]
    got = main(["--dry-run"])  # the manifest is not written
    assert json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())["int8"] == shipped
    assert json.loads(capsys.readouterr().out) == got
    # (another CPU's float rounding may move a histogram bin or two: 1/2048 of a range each)
    pairs = [(got["input"], shipped["input"]), *zip(got["convs"], shipped["convs"], strict=True)]
    for (s1, z1), (s2, z2) in pairs:
        assert s1 == pytest.approx(s2, rel=5e-3) and abs(z1 - z2) <= 2
    assert got["calibration_crops"] == shipped["calibration_crops"]
    assert got["validation"]["int8"] == pytest.approx(shipped["validation"]["int8"], abs=5e-3)


def test_the_shipped_dynamics_int8_calibration_is_reproduced_by_its_cli(capsys):
    """The planning network's int8 ranges: what its CLI makes from simulated samples."""
    from models.dynamics import DEFAULT_WEIGHTS as DYNAMICS_WEIGHTS
    from workers.training.calibrate_dynamics_int8 import main

    manifest = DYNAMICS_WEIGHTS.with_suffix(".json")
    shipped = json.loads(manifest.read_text())["int8"]
    got = main(["--dry-run"])  # the manifest is not written
    assert json.loads(manifest.read_text())["int8"] == shipped
    assert json.loads(capsys.readouterr().out) == got
    assert got["layers"].keys() == shipped["layers"].keys()
    for name, (lo, hi) in got["layers"].items():
        assert lo == shipped["layers"][name][0] == 0.0
        assert hi == pytest.approx(shipped["layers"][name][1], rel=1e-4)
    assert got["calibration_samples"] == shipped["calibration_samples"]
    val, val0 = got["validation"], shipped["validation"]
    assert val["int8"]["mean_mm"] == pytest.approx(val0["int8"]["mean_mm"], abs=0.01)
    assert val["int8"]["mean_mm"] < 1.0 and val["batch_of_one_vs_whole_batch_max_m"] < 1e-6
