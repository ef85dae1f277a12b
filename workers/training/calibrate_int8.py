"""Calibrate the corrector's int8 encoder on synthetic crops (CPU, seeded, reproducible).

python -m workers.training.calibrate_int8 [--weights models/weights/corrector.pt] [--seed 0]

The int8 encoder (`models.corrector.Int8Encoder`) needs one scale and zero point per
activation. They are chosen on crops of the training CLI's kinds (procedural crops, GNN_DMLO
training renders, workers.synth.scene views) from seeds of their own, never the real photos,
then checked on the training CLI's validation crops against float32. The result is written into
the weights' manifest (corrector.json, key "int8"); the weights file is not touched.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path
from typing import Any

import torch

from models.corrector import (
    DEFAULT_WEIGHTS,
    Int8Encoder,
    decode_columns,
    fold_batchnorm,
    int8_calibration,
    load_corrector,
    normalise_crops,
)
from workers.synth.crops import CropBatch, concat
from workers.training.corrector_data import centre_rows, evaluate, make_data, make_scene_data
from workers.training.manifests import write_section


def normalised(data: CropBatch) -> torch.Tensor:
    """A crop set -> the network's input (N, 3, R, S) float32."""
    x = torch.from_numpy(data.crops).permute(0, 3, 1, 2).float()
    return torch.cat([normalise_crops(x[i : i + 1024]) for i in range(0, len(x), 1024)])


def calibration_crops(cfg: Any, seed: int, n_proc: int, n_gnn: int, n_scene: int) -> CropBatch:
    """The calibration crops: procedural and GNN_DMLO training-image crops (seed 2000 + seed,
    12 % beyond a DLO's end) and crops of 4 workers.synth.scene scenes of their own seeds."""
    parts = [make_data(2000 + seed, n_proc, n_gnn, cfg, val=False, cache_dir=None, neg_frac=0.12)]
    scene = make_scene_data(2000 + seed, 4, n_scene, cfg, None)
    if scene is not None:
        parts.append(scene)
    return centre_rows(concat(parts), cfg.rows)


def compare(net: torch.nn.Module, int8: torch.nn.Module, x: torch.Tensor) -> dict[str, float]:
    """Decoded columns of the int8 copy against float32's on inputs x (crop px)."""
    with torch.no_grad():
        a = torch.cat([net(x[i : i + 512]) for i in range(0, len(x), 512)])
        b = torch.cat([int8(x[i : i + 512]) for i in range(0, len(x), 512)])
    ca, ma = decode_columns(a)
    cb, _ = decode_columns(b)
    d = (cb - ca).abs()[ma > 0.35]  # where a point is corrected at all (min_confidence)
    return {
        "column_shift_mean_crop_px": round(float(d.mean()), 4),
        "column_shift_p99_crop_px": round(float(d.quantile(0.99)), 4),
        "column_shift_over_1_crop_px": round(float((d > 1).float().mean()), 4),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """CLI entry point; returns the manifest's "int8" section (also written there)."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-proc", type=int, default=2000)
    ap.add_argument("--n-gnn", type=int, default=500)
    ap.add_argument("--n-scene", type=int, default=1500)
    ap.add_argument("--n-val-proc", type=int, default=1000, help="as the weights were trained")
    ap.add_argument("--n-val-gnn", type=int, default=300, help="as the weights were trained")
    ap.add_argument("--val-seed", type=int, default=0, help="the training CLI's --seed")
    ap.add_argument("--dry-run", action="store_true", help="print, do not write the manifest")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.time()
    net, manifest = load_corrector(args.weights)
    folded = fold_batchnorm(net).eval()
    cfg = net.config
    calib = calibration_crops(cfg, args.seed, args.n_proc, args.n_gnn, args.n_scene)
    qparams = int8_calibration(folded.enc, normalised(calib))
    int8 = fold_batchnorm(net).eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        int8.enc = Int8Encoder(int8.enc, qparams)
    val = centre_rows(
        make_data(
            args.val_seed + 1000, args.n_val_proc, args.n_val_gnn, cfg, val=True, cache_dir=None
        ),
        cfg.rows,
    )
    e32, e8 = evaluate(folded, val), evaluate(int8, val)
    keys = ("val_err_px_mean", "val_err_px_median", "val_frac_err_gt_2px")
    section = {
        **qparams,
        "activation_range": "uint8 0..127 per tensor (reduce_range), int8 weights per channel",
        "command": (
            "python -m workers.training.calibrate_int8 "
            + ("" if args.weights.resolve() == DEFAULT_WEIGHTS else f"--weights {args.weights} ")
            + f"--seed {args.seed} --n-proc {args.n_proc} --n-gnn {args.n_gnn} "
            f"--n-scene {args.n_scene} --n-val-proc {args.n_val_proc} "
            f"--n-val-gnn {args.n_val_gnn} --val-seed {args.val_seed}"
        ),
        "calibration_crops": {
            "n": int(len(calib.label)),
            "procedural_and_gnn_dmlo_train_seed": 2000 + args.seed,
            "scene_seeds": f"{1000 * (2001 + args.seed)}..+4, 2 views each",
            "real_photos_used": False,
        },
        "validation": {
            "n": int(len(val.label)),
            "float32": {k: round(e32[k], 4) for k in keys},
            "int8": {k: round(e8[k], 4) for k in keys},
            **compare(folded, int8, normalised(val)),
        },
        "time_s": round(time.time() - t0, 1),
    }
    if not args.dry_run:
        write_section(args.weights, manifest["weights_sha256"], "int8", section, sort_keys=True)
    print(json.dumps(section, indent=2))
    return section


if __name__ == "__main__":
    main()
