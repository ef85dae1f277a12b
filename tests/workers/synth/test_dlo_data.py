import json

import numpy as np
import torch

from models.shapes import PARAM_RANGES
from workers.synth.dlo_data import generate_samples, load_shards, write_shards

torch.set_num_threads(1)


def test_generate_samples_shapes_and_ranges():
    d = generate_samples(10, seed=0, batch=4)
    assert d["init"].shape == (10, 16, 2) and d["final"].shape == (10, 16, 2)
    assert (
        d["edge"].shape == (10,) and d["motion"].shape == (10, 3) and d["params"].shape == (10, 4)
    )
    assert d["edge"].min() >= 0 and d["edge"].max() <= 14
    assert np.all(np.hypot(d["motion"][:, 0], d["motion"][:, 1]) <= 0.1 + 1e-6)
    assert np.all(np.abs(d["motion"][:, 2]) <= np.pi / 4 + 1e-6)
    for j, k in enumerate(("kd", "kb", "length", "mass")):
        lo, hi = PARAM_RANGES[k]
        assert np.all((d["params"][:, j] >= lo - 1e-6) & (d["params"][:, j] <= hi + 1e-6))
    # straight and curved starts: bending of the initial shapes
    link = np.diff(d["init"], axis=1)
    ang = np.arctan2(link[..., 1], link[..., 0])
    bend = np.abs(np.diff(np.unwrap(ang, axis=1), axis=1)).sum(1)
    assert (bend < 1e-3).any() and (bend > 0.05).any()
    assert np.all(np.isfinite(d["final"]))


def test_generation_is_seeded():
    a = generate_samples(6, seed=3, batch=3)
    b = generate_samples(6, seed=3, batch=3)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_write_shards_independent_and_reproducible(tmp_path):
    m = write_shards(tmp_path / "all", 10, seed=1, shard_size=4, batch=2)
    assert [s["n"] for s in m["shards"]] == [4, 4, 2] and m["complete"]
    write_shards(tmp_path / "part", 10, seed=1, shard_size=4, batch=2, shard_indices=[1])
    a = np.load(tmp_path / "all" / "shard_00001.npz")
    b = np.load(tmp_path / "part" / "shard_00001.npz")
    np.testing.assert_array_equal(a["final"], b["final"])
    data, manifest = load_shards(tmp_path / "all")
    assert data["init"].shape == (10, 16, 2)
    assert json.loads((tmp_path / "all" / "manifest.json").read_text())["n"] == 10
