"""CLI: train the neural DLO dynamics model on simulated shards.

python -m workers.training.train_dynamics --data DIR --out models/weights --epochs E --seed 0

Seeded; MSE on node displacements (in decimetres); held-out split = the last shard (its own
seed), metric mean node distance in mm. Writes dynamics.pt, dynamics.json (manifest with data,
training, metrics and the weights' sha256) and dynamics_curve.png into --out.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import torch

from models.dynamics import SCALE, DynamicsConfig, build_dynamics, save_checkpoint
from workers.synth.dlo_data import load_shards
from workers.training.manifests import portable_path


def _tensors(data: dict, idx: np.ndarray) -> tuple[torch.Tensor, ...]:
    return tuple(
        torch.as_tensor(data[k][idx]) for k in ("init", "edge", "motion", "params", "final")
    )


def evaluate(net, tensors, *, batch: int = 4096) -> np.ndarray:
    """Per-sample mean node distance (m) of net on (init, edge, motion, params, final) tensors."""
    out = []
    net.eval()
    with torch.no_grad():
        for i in range(0, tensors[0].shape[0], batch):
            init, edge, motion, params, final = (t[i : i + batch] for t in tensors)
            pred = net(init, edge, motion, params)
            out.append((pred - final).norm(dim=-1).mean(-1).numpy())
    return np.concatenate(out)


def _mirror(init, motion, final, mask):
    """Reflect samples y -> -y where mask (the model is mirror symmetric): augmentation."""
    flip_y = torch.where(mask[:, None, None], torch.tensor([1.0, -1.0]), torch.tensor([1.0, 1.0]))
    m_flip = torch.where(
        mask[:, None], torch.tensor([1.0, -1.0, -1.0]), torch.tensor([1.0, 1.0, 1.0])
    )
    return init * flip_y, motion * m_flip, final * flip_y


def _plot(curve: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [c["epoch"] for c in curve]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].semilogy(ep, [c["train_loss"] for c in curve], label="train")
    ax[0].semilogy(ep, [c["val_loss"] for c in curve], label="val")
    best = min(curve, key=lambda c: c["val_loss"])["epoch"]
    ax[0].axvline(best, color="grey", ls="--")
    ax[0].set_xlabel("epoch")
    ax[0].set_ylabel("MSE on displacements (dm^2)")
    ax[0].legend()
    ax[1].plot(ep, [c["val_mean_mm"] for c in curve], label="val mean")
    ax[1].plot(ep, [c["val_p95_mm"] for c in curve], label="val p95")
    ax[1].set_xlabel("epoch")
    ax[1].set_ylabel("node error (mm)")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def train(
    data_dir: str | Path,
    out_dir: str | Path,
    *,
    epochs: int,
    seed: int = 0,
    lr: float = 2e-3,
    batch: int = 512,
    max_minutes: float | None = None,
    config: DynamicsConfig | None = None,
    log=print,
) -> dict:
    """Train and write dynamics.pt/.json/_curve.png into out_dir -> the manifest."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    data, dmanifest = load_shards(data_dir)
    n = data["init"].shape[0]
    present = [s for s in dmanifest["shards"] if (Path(data_dir) / s["file"]).exists()]
    n_val = present[-1]["n"] if len(present) > 1 else max(1, n // 20)
    train_idx, val_idx = np.arange(n - n_val), np.arange(n - n_val, n)
    tr = _tensors(data, train_idx)
    va = _tensors(data, val_idx)
    config = config or DynamicsConfig()
    net = build_dynamics(config)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-6)
    steps_per_epoch = math.ceil(len(train_idx) / batch)
    total = epochs * steps_per_epoch
    t0 = time.time()
    budget = None if max_minutes is None else 60.0 * max_minutes
    curve, best, best_state, step = [], math.inf, None, 0
    stop = False
    for epoch in range(1, epochs + 1):
        net.train()
        perm = torch.as_tensor(rng.permutation(len(train_idx)))
        losses = []
        for i in range(0, len(perm), batch):
            prog = step / total
            if budget is not None:
                prog = max(prog, (time.time() - t0) / budget)
            if prog >= 1.0:
                stop = True
                break
            warm = min(1.0, (step + 1) / 200)
            for g in opt.param_groups:
                g["lr"] = lr * warm * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * prog)))
            b = perm[i : i + batch]
            init, edge, motion, params, final = (t[b] for t in tr)
            init, motion, final = _mirror(init, motion, final, torch.rand(len(b)) < 0.5)
            pred = net(init, edge, motion, params)
            loss = (((pred - final) / SCALE) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(loss.item())
            step += 1
        err = evaluate(net, va)
        val_loss = float(np.mean(evaluate_sq(net, va)))
        rec = {
            "epoch": epoch,
            "train_loss": float(np.mean(losses)) if losses else float("nan"),
            "val_loss": val_loss,
            "val_mean_mm": float(err.mean() * 1e3),
            "val_p95_mm": float(np.quantile(err, 0.95) * 1e3),
            "seconds": round(time.time() - t0, 1),
        }
        curve.append(rec)
        log(
            f"train.epoch epoch={epoch} train_loss={rec['train_loss']:.5f} val_loss={val_loss:.5f} "
            f"val_mean_mm={rec['val_mean_mm']:.3f} val_p95_mm={rec['val_p95_mm']:.3f} "
            f"seconds={rec['seconds']}"
        )
        if val_loss < best:
            best = val_loss
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
        if stop:
            break
    net.load_state_dict(best_state)
    err = evaluate(net, va)
    best_rec = min(curve, key=lambda c: c["val_loss"])
    manifest = {
        "data": {
            "dir": portable_path(data_dir),
            "n": int(n),
            "n_train": int(len(train_idx)),
            "n_val": int(n_val),
            "seed": dmanifest.get("seed"),
            "generator": dmanifest.get("generator"),
            "generator_version": dmanifest.get("version"),
            "simulator": dmanifest.get("simulator"),
            "complete": dmanifest.get("complete"),
        },
        "training": {
            "epochs_planned": epochs,
            "epochs_run": len(curve),
            "seed": seed,
            "lr": lr,
            "batch": batch,
            "optimizer": "AdamW, warmup + cosine",
            "loss": "MSE on node displacements (dm)",
            "augmentation": "mirror y",
            "max_minutes": max_minutes,
            "seconds": round(time.time() - t0, 1),
            "n_parameters": int(sum(p.numel() for p in net.parameters())),
            "best_epoch": best_rec["epoch"],
        },
        "metrics": {
            "val_mean_mm": float(err.mean() * 1e3),
            "val_p95_mm": float(np.quantile(err, 0.95) * 1e3),
            "val_max_mm": float(err.max() * 1e3),
            "curve": curve,
        },
    }
    out = Path(out_dir)
    manifest = save_checkpoint(out / "dynamics.pt", net, manifest)
    _plot(curve, out / "dynamics_curve.png")
    log(
        f"train.finished val_mean_mm={manifest['metrics']['val_mean_mm']:.3f} "
        f"val_p95_mm={manifest['metrics']['val_p95_mm']:.3f} sha256={manifest['weights_sha256']}"
    )
    return manifest


def evaluate_sq(net, tensors, *, batch: int = 4096) -> np.ndarray:
    """Per-sample MSE (dm^2) of net on held-out tensors."""
    out = []
    with torch.no_grad():
        for i in range(0, tensors[0].shape[0], batch):
            init, edge, motion, params, final = (t[i : i + batch] for t in tensors)
            pred = net(init, edge, motion, params)
            out.append((((pred - final) / SCALE) ** 2).mean(dim=(1, 2)).numpy())
    return np.concatenate(out)


def main(argv: list[str] | None = None) -> None:
    """Parse arguments and train."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", default="models/weights")
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--max-minutes", type=float, default=None)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    train(
        a.data,
        a.out,
        epochs=a.epochs,
        seed=a.seed,
        lr=a.lr,
        batch=a.batch,
        max_minutes=a.max_minutes,
        config=DynamicsConfig(hidden=a.hidden),
        log=lambda s: print(s, flush=True),
    )


if __name__ == "__main__":
    main()
