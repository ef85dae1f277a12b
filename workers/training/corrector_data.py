"""The corrector's crop sets and its validation measure, shared by the training CLI
(`train_corrector`) and the int8 calibration (`calibrate_int8`).

`make_data` / `make_scene_data` build (or load from a .npz cache) seeded crop sets of procedural
crops, GNN_DMLO synthetic renders and workers.synth.scene views; `centre_rows` cuts them to the
rows the network sees; `evaluate` is the mean |column error| the manifests record.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch

from models.corrector import CorrectorConfig, normalise_crops
from workers.synth.crops import CropBatch, concat, load_gnn_dmlo, procedural_crops, render_crops

GNN_DIR = (
    Path(__file__).resolve().parents[2]
    / "../shared/peerdata/GNN_DMLO/example_synthetic_dataset_converted"
)


def make_data(
    seed: int,
    n_proc: int,
    n_gnn: int,
    cfg: CorrectorConfig,
    *,
    val: bool,
    cache_dir: Path | None,
    neg_frac: float = 0.0,
) -> CropBatch:
    """Generate (or load from cache) a crop set; val=True uses held-out GNN images + other seeds."""
    key = hashlib.sha256(
        json.dumps(
            [
                seed,
                n_proc,
                n_gnn,
                cfg.crop_size,
                cfg.window_factor,
                cfg.window_min_px,
                cfg.window_max_px,
                val,
                3,
            ]
            + ([neg_frac] if neg_frac else [])
        ).encode()
    ).hexdigest()[:16]
    if cache_dir is not None and (cache_dir / f"corrector_data_{key}.npz").is_file():
        return _load_batch(cache_dir / f"corrector_data_{key}.npz")
    rng = np.random.default_rng([seed, 1 if val else 0])
    parts = [procedural_crops(rng, n_proc, config=cfg, neg_frac=neg_frac)]
    if n_gnn > 0 and GNN_DIR.is_dir():
        scenes = load_gnn_dmlo(GNN_DIR)
        scenes = scenes[-2:] if val else scenes[:-2]
        parts.append(render_crops(rng, scenes, n_gnn, config=cfg, source_id=1))
    data = concat(parts)
    if cache_dir is not None:
        _save_batch(cache_dir / f"corrector_data_{key}.npz", data)
    return data


def make_scene_data(
    seed: int, n_scenes: int, n_crops: int, cfg: CorrectorConfig, cache_dir: Path | None
) -> CropBatch | None:
    """Crops from workers.synth.scene views (scene seeds 1000*seed + 1000 ..., 2 views each)."""
    if n_scenes <= 0 or n_crops <= 0:
        return None
    key = hashlib.sha256(
        json.dumps(["scene", seed, n_scenes, n_crops, cfg.crop_size, cfg.window_factor, 1]).encode()
    ).hexdigest()[:16]
    f = None if cache_dir is None else cache_dir / f"corrector_scene_{key}.npz"
    if f is not None and f.is_file():
        return _load_batch(f)
    from workers.synth.crops import scene_views

    views = scene_views([1000 * (seed + 1) + i for i in range(n_scenes)], n_views=2)
    rng = np.random.default_rng([seed, 7])
    data = render_crops(rng, views, n_crops, config=cfg, source_id=2)
    if f is not None:
        _save_batch(f, data)
    return data


def _save_batch(path: Path, data: CropBatch) -> None:
    """Cache a crop set as .npz (`_load_batch` reads it back)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        path,
        crops=data.crops,
        label=data.label,
        width_crop=data.width_crop,
        source=data.source,
        px_per_col=data.px_per_col,
    )


def _load_batch(path: Path) -> CropBatch:
    """A crop set cached by `_save_batch`."""
    d = np.load(path)
    return CropBatch(d["crops"], d["label"], d["width_crop"], d["source"], d["px_per_col"])


def centre_rows(data: CropBatch, rows: int) -> CropBatch:
    """The `rows` centre rows of square crops (the data is cut square, crop_size x crop_size)."""
    s = data.crops.shape[1]
    if rows >= s:
        return data
    r0 = (s - rows) // 2
    return CropBatch(
        np.ascontiguousarray(data.crops[:, r0 : r0 + rows]),
        data.label,
        data.width_crop,
        data.source,
        data.px_per_col,
    )


def evaluate(net, data: CropBatch, batch: int = 512) -> dict:
    """Validation: mean |column error| in crop px and source px, per source."""
    from models.corrector import decode_columns

    net.eval()
    errs = []
    with torch.no_grad():
        for i in range(0, len(data.label), batch):
            x = torch.from_numpy(data.crops[i : i + batch]).permute(0, 3, 1, 2).float()
            col, _ = decode_columns(net(normalise_crops(x)))
            errs.append(np.abs(col.numpy() - data.label[i : i + batch]))
    e = np.concatenate(errs)
    epx = e * data.px_per_col
    out = {
        "val_err_col_mean": float(e.mean()),
        "val_err_px_mean": float(epx.mean()),
        "val_err_px_median": float(np.median(epx)),
        "val_frac_err_gt_2px": float((epx > 2).mean()),
    }
    for sid, name in ((0, "procedural"), (1, "gnn_dmlo"), (2, "scene")):
        m = data.source == sid
        if m.any():
            out[f"val_err_px_mean_{name}"] = float(epx[m].mean())
    net.train()
    return out
