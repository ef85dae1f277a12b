"""Train the column corrector from scratch on synthetic crops (CPU, seeded, reproducible).

python -m workers.training.train_corrector --out models/weights --seed 0 [--n-proc 36000 ...]

Data: procedural crops (workers.synth.crops) + GNN_DMLO synthetic renders (MIT; images 2000-2008
train, 2009-2010 validation). No real photo is used. Writes corrector.pt, corrector.json (manifest)
and corrector_curve.png into --out, then calibrates the int8 encoder (`calibrate_int8`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

from models.corrector import CorrectorConfig, build_corrector, normalise_crops, save_checkpoint
from workers.synth.crops import CropBatch, concat
from workers.training.corrector_data import centre_rows, evaluate, make_data, make_scene_data
from workers.training.manifests import portable_path


def soft_target(label: torch.Tensor, n_cols: int, sigma: float) -> torch.Tensor:
    """(B,) sub-pixel columns -> (B, n_cols) gaussian target distributions."""
    j = torch.arange(n_cols, dtype=torch.float32)
    t = torch.exp(-0.5 * ((j[None, :] - label[:, None]) / sigma) ** 2)
    return t / t.sum(dim=1, keepdim=True)


def augment(
    x: torch.Tensor, y: torch.Tensor, g: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Batch augmentation on uint8->float crops (B, 3, S, S) and labels (B,): flips, channel
    permutation, colour inversion, per-channel gains."""
    b, _, _, s = x.shape
    hf = torch.rand(b, generator=g) < 0.5
    x = torch.where(hf[:, None, None, None], x.flip(-1), x)
    y = torch.where(hf & (y >= 0), (s - 1) - y, y)
    vf = torch.rand(b, generator=g) < 0.5
    x = torch.where(vf[:, None, None, None], x.flip(-2), x)
    perm = torch.stack([torch.randperm(3, generator=g) for _ in range(b)])
    x = torch.gather(x, 1, perm[:, :, None, None].expand_as(x))
    inv = torch.rand(b, generator=g) < 0.1
    x = torch.where(inv[:, None, None, None], 255.0 - x, x)
    gains = 0.8 + 0.4 * torch.rand(b, 3, 1, 1, generator=g)
    return x * gains, y


def main(argv: list[str] | None = None) -> dict:
    """CLI entry point; returns the manifest."""
    args = _parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    cfg = CorrectorConfig(
        channels=tuple(int(c) for c in args.channels.split(",")), crop_rows=args.rows
    )
    train, val, t_data = _crop_sets(args, cfg)
    net, init_sha = _initial_network(args, cfg)
    history, step, stop, t_train = _train(net, train, val, args, cfg)
    manifest = _manifest(
        args,
        train,
        val,
        history,
        step=step,
        stop=stop,
        init_sha=init_sha,
        t_data=t_data,
        t_train=t_train,
        argv=argv,
    )
    man = save_checkpoint(net, args.out / "corrector.pt", manifest=manifest)
    _plot_curve(history, args.out / "corrector_curve.png")
    # the int8 encoder's calibration, into the manifest (checked on this run's validation set)
    from workers.training.calibrate_int8 import main as calibrate_int8

    man["int8"] = calibrate_int8(
        [
            *("--weights", str(args.out / "corrector.pt"), "--val-seed", str(args.seed)),
            *("--n-val-proc", str(args.n_val_proc), "--n-val-gnn", str(args.n_val_gnn)),
        ]
    )
    print(json.dumps(man["metrics"]))
    return man


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The CLI's options (see the module doc)."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("models/weights"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-proc", type=int, default=36000)
    ap.add_argument("--n-gnn", type=int, default=8000)
    ap.add_argument("--n-val-proc", type=int, default=2000)
    ap.add_argument("--n-val-gnn", type=int, default=500)
    ap.add_argument(
        "--chunks",
        type=int,
        default=1,
        help="procedural+GNN chunks of --n-proc/--n-gnn crops (seeds seed+100*c)",
    )
    ap.add_argument("--n-scene", type=int, default=0, help="crops from workers.synth.scene views")
    ap.add_argument("--n-scenes", type=int, default=24, help="number of synthetic scenes")
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--sigma", type=float, default=1.0, help="soft target sigma (crop px)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/dlolab_corrector_cache"))
    ap.add_argument(
        "--neg-frac",
        type=float,
        default=0.12,
        help="fraction of 'beyond the DLO end' crops in chunks >= 1",
    )
    ap.add_argument(
        "--channels", type=str, default="12,24,48,64", help="encoder channels per scale"
    )
    ap.add_argument("--rows", type=int, default=24, help="crop rows along the DLO the network sees")
    ap.add_argument("--init", type=Path, default=None, help="warm start from this checkpoint")
    ap.add_argument("--max-minutes", type=float, default=1e9, help="stop training after this")
    return ap.parse_args(argv)


def _crop_sets(
    args: argparse.Namespace, cfg: CorrectorConfig
) -> tuple[CropBatch, CropBatch, float]:
    """The training crops (--chunks procedural+GNN chunks, then --n-scene scene crops) and the
    validation crops, both cut to the network's rows -> (train, val, seconds taken)."""
    t0 = time.time()
    parts = [
        make_data(
            args.seed + 100 * c,
            args.n_proc,
            args.n_gnn,
            cfg,
            val=False,
            cache_dir=args.cache,
            neg_frac=args.neg_frac if c > 0 else 0.0,
        )
        for c in range(args.chunks)
    ]
    sc = make_scene_data(args.seed, args.n_scenes, args.n_scene, cfg, args.cache)
    if sc is not None:
        parts.append(sc)
    train = concat(parts)
    val = make_data(
        args.seed + 1000, args.n_val_proc, args.n_val_gnn, cfg, val=True, cache_dir=args.cache
    )
    train, val = centre_rows(train, cfg.rows), centre_rows(val, cfg.rows)
    t_data = time.time() - t0
    print(
        f"data: {len(train.label)} train / {len(val.label)} val crops in {t_data:.0f}s", flush=True
    )
    return train, val, t_data


def _initial_network(
    args: argparse.Namespace, cfg: CorrectorConfig
) -> tuple[nn.Module, str | None]:
    """A fresh corrector, or --init's weights in it -> (network in train mode, --init's sha)."""
    net = build_corrector(cfg)
    init_sha = None
    if args.init is not None:  # warm start from an earlier checkpoint of this CLI
        from models.corrector import load_corrector

        net0, man0 = load_corrector(args.init)
        net.load_state_dict(net0.state_dict())
        init_sha = man0["weights_sha256"]
    net.train()
    return net, init_sha


def _lr_schedule(peak: float) -> Callable[[float], float]:
    """Learning rate at progress in [0, 1]: warm-up 5 %, then cosine to 2 % of `peak`."""

    def lr_at(progress: float) -> float:
        # warm-up 5 %, then cosine to 2 % of the peak; progress = max(step / total, time / budget)
        if progress < 0.05:
            return peak * (0.1 + 0.9 * progress / 0.05)
        q = (progress - 0.05) / 0.95
        return peak * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(q, 1.0))))

    return lr_at


def _loss(logits: torch.Tensor, y: torch.Tensor, n_cols: int, sigma: float) -> torch.Tensor:
    """(B, n_cols) logits, (B,) label columns (-1: no centreline) -> the training loss: cross
    entropy on a gaussian target (uniform for negatives) + 0.2 x smooth-L1 of the column
    decoded within 4 crop px of the label."""
    S = n_cols
    pos = y >= 0
    tgt = soft_target(y.clamp_min(0), S, sigma)
    tgt = torch.where(pos[:, None], tgt, torch.full_like(tgt, 1.0 / S))  # negatives: uniform
    ce = -(tgt * F.log_softmax(logits, dim=1)).sum(1).mean()
    p = torch.softmax(logits, dim=1)
    j = torch.arange(S, dtype=torch.float32)
    near = (j[None, :] - y[:, None]).abs() <= 4
    pn = p * near
    col = (pn * j).sum(1) / pn.sum(1).clamp_min(1e-6)
    reg = F.smooth_l1_loss(col[pos], y[pos]) if pos.any() else logits.sum() * 0
    return ce + 0.2 * reg


def _train(
    net: nn.Module,
    train: CropBatch,
    val: CropBatch,
    args: argparse.Namespace,
    cfg: CorrectorConfig,
) -> tuple[list[dict], int, bool, float]:
    """AdamW for --epochs (or until --max-minutes), validated after each epoch
    -> (per-epoch metrics, steps, whether the time cap stopped it, seconds)."""
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    n = len(train.label)
    steps_per_epoch = n // args.batch
    total = steps_per_epoch * args.epochs
    budget_s = args.max_minutes * 60.0
    lr_at = _lr_schedule(args.lr)

    g = torch.Generator().manual_seed(args.seed)
    S = cfg.crop_size
    crops_t = torch.from_numpy(train.crops)  # (N, S, S, 3) uint8
    labels_t = torch.from_numpy(train.label)
    history = []
    t1 = time.time()
    step = 0
    stop = False
    for ep in range(args.epochs):
        perm = torch.randperm(n, generator=g)
        run_loss = 0.0
        for bi in range(steps_per_epoch):
            idx = perm[bi * args.batch : (bi + 1) * args.batch]
            x = crops_t[idx].permute(0, 3, 1, 2).float()
            y = labels_t[idx].clone()
            x, y = augment(x, y, g)
            loss = _loss(net(normalise_crops(x)), y, S, args.sigma)
            progress = max(step / total, (time.time() - t1) / budget_s)
            for gr in opt.param_groups:
                gr["lr"] = lr_at(progress)
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
            run_loss += loss.item()
            if step % 50 == 0:
                print(
                    f"ep {ep} step {step}/{total} loss {run_loss / (bi + 1):.4f} "
                    f"{time.time() - t1:.0f}s",
                    flush=True,
                )
            if (time.time() - t1) >= budget_s:
                stop = True  # time-capped run (then not bit-reproducible: steps depend on load)
                break
        ev = evaluate(net, val)
        ev.update(
            {
                "epoch": ep + 1,
                "step": step,
                "train_loss": run_loss / max(bi + 1, 1),
                "time_s": time.time() - t1,
            }
        )
        history.append(ev)
        print(json.dumps(ev), flush=True)
        if stop:
            break
    return history, step, stop, time.time() - t1


def _manifest(
    args: argparse.Namespace,
    train: CropBatch,
    val: CropBatch,
    history: list[dict],
    *,
    step: int,
    stop: bool,
    init_sha: str | None,
    t_data: float,
    t_train: float,
    argv: list[str] | None,
) -> dict:
    """The run's manifest (corrector.json): data sources, options, timings, metrics."""
    n = len(train.label)
    return {
        "data_sources": {
            "procedural": {"n": int((train.source == 0).sum()), "module": "workers.synth.crops"},
            "gnn_dmlo": {
                "n": int((train.source == 1).sum()),
                "path": "peerdata/GNN_DMLO/example_synthetic_dataset_converted (MIT)",
                "train_images": "2000-2008",
                "val_images": "2009-2010",
            },
            "scene": {
                "n": int((train.source == 2).sum()),
                "module": "workers.synth.scene",
                "scene_seeds": f"{1000 * (args.seed + 1)}..+{args.n_scenes}, 2 views each",
            },
            "real_photos_used_for_training": False,
        },
        "seed": args.seed,
        "init_weights_sha256": init_sha,
        "epochs": len(history),
        "steps": step,
        "time_capped": bool(stop),
        "batch": args.batch,
        "lr": args.lr,
        "sigma": args.sigma,
        "n_train": int(n),
        "n_val": int(len(val.label)),
        "threads": args.threads,
        "data_time_s": round(t_data, 1),
        "train_time_s": round(t_train, 1),
        "metrics": history[-1] if history else {},
        "history": history,
        "command": "python -m workers.training.train_corrector "
        + " ".join(_portable_args(argv if argv is not None else sys.argv[1:])),
    }


def _plot_curve(history: list[dict], path: Path) -> None:
    """Training loss and validation error per epoch into `path` (optional: skipped on error)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
        ep = [h["epoch"] for h in history]
        ax[0].plot(ep, [h["train_loss"] for h in history], "o-")
        ax[0].set_xlabel("epoch")
        ax[0].set_ylabel("train loss")
        ax[1].plot(ep, [h["val_err_px_mean"] for h in history], "o-", label="all")
        for k in ("procedural", "gnn_dmlo"):
            key = f"val_err_px_mean_{k}"
            if key in history[-1]:
                ax[1].plot(ep, [h.get(key, math.nan) for h in history], ".--", label=k)
        ax[1].set_xlabel("epoch")
        ax[1].set_ylabel("val offset error (px)")
        ax[1].legend()
        fig.tight_layout()
        fig.savefig(path, dpi=80)
    except Exception as e:  # plotting is optional
        print("plot failed:", e)


if __name__ == "__main__":
    main()


def _portable_args(argv: list[str]) -> list[str]:
    """The command line as the manifest records it: --out's folder without this machine's path."""
    out = list(argv)
    for i, a in enumerate(out[:-1]):
        if a == "--out":
            out[i + 1] = portable_path(out[i + 1])
    return out
