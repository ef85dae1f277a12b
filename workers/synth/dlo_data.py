"""Synthetic DLO motion data from the analytical model (deliverable 3.3.1).

Each sample is (initial shape, action, physical parameters, final shape). Samples come in chains
on one rope: a straight rope at a random pose gets ``CHAIN_LENGTH`` random actions one after the
other, so the first sample starts straight and the next ones start from the curved shapes that
1, 2, 3 earlier random actions produced (planning starts from any shape), and every simulation
yields one sample.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from models.shapes import MAX_DISPLACEMENT, MAX_ROTATION, N_EDGES, N_NODES, PARAM_RANGES
from models.simulator import (
    DEFAULT_DT,
    MOTION_TIME,
    SETTLE_TIME,
    simulate,
    straight_shape,
)

GENERATOR_VERSION = "dlo_data-1"
CHAIN_LENGTH = 4  # 1 straight start + 3 curved starts per chain
SMALL_MOVE_FRACTION = 0.7  # share of actions with |(dx, dy)| ~ U(0, 0.10); others U(0.05, 0.10)
KEYS = ("init", "edge", "motion", "params", "final")


def _sample_params(rng: np.random.Generator, b: int) -> np.ndarray:
    cols = [rng.uniform(*PARAM_RANGES[k], size=b) for k in ("kd", "kb", "length", "mass")]
    return np.stack(cols, axis=1)


def sample_actions(rng: np.random.Generator, b: int) -> tuple[np.ndarray, np.ndarray]:
    """Random valid actions: -> edge (b,) int in [0, 14], motion (b, 3) [dx m, dy m, dtheta rad]."""
    edge = rng.integers(0, N_EDGES, size=b)
    small = rng.random(b) < SMALL_MOVE_FRACTION
    mag = np.where(
        small,
        rng.uniform(0.0, MAX_DISPLACEMENT, b),
        rng.uniform(0.5 * MAX_DISPLACEMENT, MAX_DISPLACEMENT, b),
    )
    ang = rng.uniform(-math.pi, math.pi, b)
    dth = rng.uniform(-MAX_ROTATION, MAX_ROTATION, b)
    return edge, np.stack([mag * np.cos(ang), mag * np.sin(ang), dth], axis=1)


def _random_straight(rng: np.random.Generator, length: np.ndarray) -> np.ndarray:
    b = length.shape[0]
    s = straight_shape(torch.as_tensor(length)).numpy()  # along +x from the origin
    s = s - s.mean(axis=1, keepdims=True)
    th = rng.uniform(-math.pi, math.pi, b)
    c, sn = np.cos(th), np.sin(th)
    rot = np.stack([np.stack([c, -sn], -1), np.stack([sn, c], -1)], -2)  # (b, 2, 2)
    centre = np.stack([rng.uniform(0.2, 0.8, b), rng.uniform(-0.4, 0.4, b)], axis=1)
    return np.einsum("bij,bnj->bni", rot, s) + centre[:, None]


def _generate(
    n: int, rng: np.random.Generator, batch: int, progress: Callable[[float], None] | None = None
) -> dict[str, np.ndarray]:
    out = {k: [] for k in KEYS}
    done = 0
    while done < n:
        b = min(batch, math.ceil((n - done) / CHAIN_LENGTH))
        params = _sample_params(rng, b)
        shape = _random_straight(rng, params[:, 2])
        p_t = torch.as_tensor(params)
        for _ in range(CHAIN_LENGTH):
            if done >= n:
                break
            edge, motion = sample_actions(rng, b)
            final = simulate(
                torch.as_tensor(shape), torch.as_tensor(edge), torch.as_tensor(motion), p_t
            ).numpy()
            take = min(b, n - done)
            for k, v in zip(KEYS, (shape, edge, motion, params, final), strict=True):
                out[k].append(v[:take])
            done += take
            shape = final
            if progress is not None:
                progress(done / n)
    res = {k: np.concatenate(v, axis=0) for k, v in out.items()}
    res["edge"] = res["edge"].astype(np.int64)
    for k in ("init", "motion", "params", "final"):
        res[k] = res[k].astype(np.float32)
    return res


def generate_samples(
    n: int,
    *,
    seed: int | Sequence[int],
    batch: int = 1024,
    progress: Callable[[float], None] | None = None,
) -> dict[str, np.ndarray]:
    """Simulate n random samples -> dict of arrays.

    init (n,16,2) m, edge (n,) int, motion (n,3) [dx, dy m, dtheta rad], params (n,4)
    [kd, kb, length, mass], final (n,16,2) m.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    return _generate(int(n), np.random.default_rng(seed), int(batch), progress)


def _shard_sizes(n: int, shard_size: int) -> list[int]:
    return [min(shard_size, n - i) for i in range(0, n, shard_size)]


def write_shards(
    out_dir: str | Path,
    n: int,
    *,
    seed: int,
    shard_size: int = 10000,
    batch: int = 1024,
    shard_indices: Sequence[int] | None = None,
    progress: Callable[[float], None] | None = None,
) -> dict:
    """Write n samples as .npz shards + manifest.json in out_dir -> the manifest dict.

    Shard i is generated from the seed (seed, i), so any subset of shards (``shard_indices``) can
    be generated on any worker independently and reproducibly; existing shards are kept.
    """
    if n < 1 or shard_size < 1:
        raise ValueError(f"n and shard_size must be >= 1, got {n}, {shard_size}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sizes = _shard_sizes(int(n), int(shard_size))
    todo = list(range(len(sizes))) if shard_indices is None else list(shard_indices)
    for i in todo:
        if not 0 <= i < len(sizes):
            raise ValueError(f"shard_indices has {i}, outside [0, {len(sizes) - 1}]")
    shards = [
        {"file": f"shard_{i:05d}.npz", "n": s, "seed": [int(seed), i]} for i, s in enumerate(sizes)
    ]
    manifest = {
        "generator": "workers.synth.dlo_data",
        "version": GENERATOR_VERSION,
        "seed": int(seed),
        "n": int(n),
        "shard_size": int(shard_size),
        "shards": shards,
        "simulator": {
            "dt": DEFAULT_DT,
            "motion_time": MOTION_TIME,
            "settle_time": SETTLE_TIME,
            "n_nodes": N_NODES,
        },
        "distribution": {
            "params": {k: list(v) for k, v in PARAM_RANGES.items()},
            "chain_length": CHAIN_LENGTH,
            "displacement": f"{SMALL_MOVE_FRACTION:.0%} U(0, 0.10) m, else U(0.05, 0.10) m",
            "dtheta": "U(-pi/4, pi/4)",
            "edge": "U{0..14}",
        },
        "complete": False,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))  # lets readers start early
    total = sum(sizes[i] for i in todo)
    finished = 0
    t0 = time.time()
    for i in todo:
        path = out / shards[i]["file"]
        if not path.exists():

            def cb(f: float, _i: int = i, _done: int = finished) -> None:
                if progress is not None:
                    progress((_done + f * sizes[_i]) / total)

            data = generate_samples(sizes[i], seed=(int(seed), i), batch=batch, progress=cb)
            tmp = path.with_suffix(".tmp.npz")
            np.savez(tmp, **data)
            tmp.replace(path)
        finished += sizes[i]
        if progress is not None:
            progress(finished / total)
    manifest["complete"] = all((out / s["file"]).exists() for s in shards)
    manifest["seconds"] = round(time.time() - t0, 1)
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return manifest


def load_shards(data_dir: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """Load the shards listed in data_dir/manifest.json -> (arrays, manifest)."""
    d = Path(data_dir)
    manifest = json.loads((d / "manifest.json").read_text())
    parts = [np.load(d / s["file"]) for s in manifest["shards"] if (d / s["file"]).exists()]
    if not parts:
        raise ValueError(f"data_dir {d} has no shards")
    return {k: np.concatenate([p[k] for p in parts], axis=0) for k in KEYS}, manifest
