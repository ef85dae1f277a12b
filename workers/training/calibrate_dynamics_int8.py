"""Calibrate the planning network's int8 layers on simulated samples (CPU, seeded, reproducible).

python -m workers.training.calibrate_dynamics_int8 [--weights models/weights/dynamics.pt]

`workers.planning.model.with_int8_hidden_layers` gives each int8 layer one input range [lo, hi],
so that a sample's prediction does not depend on its batch. The ranges are the float32
network's over samples from the dataset generator (a seed no training shard and no bench uses),
widened by a margin, then checked on samples of another seed against float32. The result is
written into the weights' manifest (dynamics.json, key "int8"); the weights file is not touched.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from models.dynamics import DEFAULT_WEIGHTS, load_dynamics
from workers.planning.model import INT8_LAYERS, int8_input_ranges, with_int8_hidden_layers
from workers.synth.dlo_data import generate_samples
from workers.training.manifests import write_section

CALIBRATION_SEED = 7_000_000  # + --seed: far from the training shards (0 + shard) and 9001
VALIDATION_SEED = 9_002  # the bench's held-out set is seed 9001


def _inputs(d: dict[str, np.ndarray]) -> tuple[torch.Tensor, ...]:
    return tuple(torch.as_tensor(d[k]) for k in ("init", "edge", "motion", "params"))


def _node_error_mm(pred: torch.Tensor, final: torch.Tensor) -> dict[str, float]:
    err = (pred - final).norm(dim=-1).mean(-1) * 1e3
    return {"mean_mm": round(float(err.mean()), 4), "p95_mm": round(float(err.quantile(0.95)), 4)}


def calibrate(
    net: torch.nn.Module, *, seed: int, n: int, margin: float, n_val: int
) -> dict[str, Any]:
    """-> the manifest's "int8" section: layer ranges and their check against float32."""
    if n < 1 or n_val < 64 or margin < 1.0:
        raise ValueError("n >= 1, n_val >= 64 and margin >= 1 are needed")
    t0 = time.perf_counter()
    cal = generate_samples(n, seed=CALIBRATION_SEED + seed)
    raw = int8_input_ranges(net, _inputs(cal), INT8_LAYERS)
    layers = {
        k: [round(min(lo, 0.0) * margin, 6), round(hi * margin, 6)] for k, (lo, hi) in raw.items()
    }
    val = generate_samples(n_val, seed=VALIDATION_SEED)
    x, final = _inputs(val), torch.as_tensor(val["final"])
    int8 = with_int8_hidden_layers(net, layers)
    with torch.no_grad():
        p32, p8 = net(*x), int8(*x)
        alone = torch.cat([int8(*(t[i : i + 1] for t in x)) for i in range(64)])
    return {
        "layers": layers,
        "margin": margin,
        "activation_range": "uint8 per tensor, fixed per layer; int8 weights per channel",
        "calibration_samples": {"n": n, "seed": CALIBRATION_SEED + seed, "generator": "dlo_data"},
        "validation": {
            "n": n_val,
            "seed": VALIDATION_SEED,
            "float32": _node_error_mm(p32, final),
            "int8": _node_error_mm(p8, final),
            "int8_from_float32_mean_mm": round(float((p8 - p32).norm(dim=-1).mean() * 1e3), 4),
            "batch_of_one_vs_whole_batch_max_m": float((alone - p8[:64]).abs().max()),
        },
        "command": (
            f"python -m workers.training.calibrate_dynamics_int8 --seed {seed} --n {n} "
            f"--margin {margin} --n-val {n_val}"
        ),
        "time_s": round(time.perf_counter() - t0, 1),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """CLI entry point; returns the manifest's "int8" section (also written there)."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n", type=int, default=4096, help="calibration samples")
    ap.add_argument("--margin", type=float, default=1.1, help="the ranges' widening")
    ap.add_argument("--n-val", type=int, default=2048, help="validation samples")
    ap.add_argument("--dry-run", action="store_true", help="print, do not write the manifest")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    net, manifest = load_dynamics(args.weights)
    section = calibrate(net, seed=args.seed, n=args.n, margin=args.margin, n_val=args.n_val)
    if args.weights.resolve() != DEFAULT_WEIGHTS:
        section["command"] = section["command"].replace(
            "calibrate_dynamics_int8 ", f"calibrate_dynamics_int8 --weights {args.weights} ", 1
        )
    if not args.dry_run:
        write_section(args.weights, manifest["weights_sha256"], "int8", section, sort_keys=False)
    print(json.dumps(section, indent=2))
    return section


if __name__ == "__main__":
    main()
