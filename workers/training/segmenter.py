"""Training the DLO instance segmenter (`models.segmenter`) from images and instance masks.

Pure: samples in, a state dict + manifest + curve out (no database; the service's
train-segmenter job feeds it a project's masks). The images are split into train and
validation by image, from the seed; training crops are augmented (scale, flips and 90 degree
turns, colour, blur, noise); the checkpoint kept is the one of best validation instance IoU.
Loss: BCE + soft Dice on the foreground, and a discriminative embedding loss (pull each pixel
within 0.5 of its instance's mean, push instance means 3.0 apart) for the instances.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

from models.segmenter import (
    DEFAULT_BANDWIDTH,
    DEFAULT_THRESHOLD,
    FORMAT,
    PAD_MULTIPLE,
    InstancePrediction,
    SegmenterNet,
    group_instances,
    weights_sha256,
)

PULL_MARGIN = 0.5
PUSH_MARGIN = 1.5  # instance means are pushed 2 * PUSH_MARGIN apart


@dataclass
class TrainSample:
    """One training image: rgb (H, W, 3) uint8 and its DLO instance masks, each (H, W) bool.
    weight scales the image's loss (e.g. a machine mask's confidence)."""

    rgb: np.ndarray
    masks: list[np.ndarray]
    weight: float = 1.0


@dataclass
class SegmenterTrainOptions:
    """Training knobs (defaults: a few CPU minutes on tens of images)."""

    epochs: int = 40
    input_long_side: int = 320  # 960x540 runs at >= 5 images/s on one CPU core at this scale
    crop_px: int = 128
    crops_per_image: int = 3
    batch: int = 4
    lr: float = 3e-3
    weight_decay: float = 1e-4
    val_fraction: float = 0.2
    seed: int = 0
    augment_colour: bool = True
    augment_blur: bool = True
    augment_scale: bool = True
    augment_flips: bool = True
    max_minutes: float = 10.0
    width: int = 16
    embed_dim: int = 8
    device: str | None = None

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch < 1 or self.crops_per_image < 1:
            raise ValueError("epochs, batch and crops_per_image must be >= 1")
        if not 64 <= self.input_long_side <= 4096 or self.crop_px < 32:
            raise ValueError("input_long_side in 64..4096 and crop_px >= 32")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError("val_fraction: expected 0 <= v < 1")
        if not self.lr > 0 or self.max_minutes <= 0:
            raise ValueError("lr and max_minutes must be > 0")


@dataclass
class SegmenterTrainResult:
    """The best checkpoint (state_dict on the CPU), its manifest, metrics, the per-epoch curve."""

    state_dict: dict[str, torch.Tensor]
    manifest: dict[str, Any]
    metrics: dict[str, Any]
    curve: list[dict[str, Any]] = field(default_factory=list)


# ----------------------------------------------------------------------------- metric


def _as_masks(items: Sequence[Any]) -> list[np.ndarray]:
    return [np.asarray(m.mask if isinstance(m, InstancePrediction) else m, bool) for m in items]


def instance_ious(pred: Sequence[Any], truth: Sequence[np.ndarray]) -> list[float]:
    """IoU of each true mask with the prediction Hungarian-matched to it (0 where none).

    pred: InstancePrediction or (H, W) bool masks; truth: (H, W) bool masks -> one IoU per
    true mask. Extra predictions cost nothing here but take no true mask's match."""
    P, T = _as_masks(pred), _as_masks(truth)
    if not T:
        return []
    if not P:
        return [0.0] * len(T)
    pf = np.stack([p.reshape(-1) for p in P]).astype(np.float32)
    tf = np.stack([t.reshape(-1) for t in T]).astype(np.float32)
    inter = tf @ pf.T
    union = tf.sum(1)[:, None] + pf.sum(1)[None] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    rows, cols = linear_sum_assignment(-iou)
    out = [0.0] * len(T)
    for r, c in zip(rows, cols, strict=True):
        out[r] = float(iou[r, c])
    return out


def instance_iou(pred: Sequence[Any], truth: Sequence[np.ndarray]) -> float:
    """Mean instance IoU of one image (`instance_ious`); 1.0 where there is nothing to find and
    nothing was found, 0.0 where nothing was to be found but something was."""
    ious = instance_ious(pred, truth)
    if not ious:
        return 1.0 if not _as_masks(pred) else 0.0
    return float(np.mean(ious))


# ----------------------------------------------------------------------------- data


@dataclass
class _Prepared:
    rgb: np.ndarray  # (h, w, 3) uint8 at the training scale
    labels: np.ndarray  # (h, w) int16: 0 background, k >= 1 instance k, -1 overlap
    masks: list[np.ndarray]  # the instance masks at the training scale
    weight: float


def _prepare(sample: TrainSample, long_side: int) -> _Prepared:
    """Resize an image and its masks so the long side is `long_side`; masks -> a label map."""
    rgb = np.asarray(sample.rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb: expected (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    h, w = rgb.shape[:2]
    s = long_side / max(h, w)
    nh, nw = max(PAD_MULTIPLE, round(h * s)), max(PAD_MULTIPLE, round(w * s))
    small = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_AREA)
    labels = np.zeros((nh, nw), np.int16)
    masks = []
    for k, m in enumerate(sample.masks):
        m = np.asarray(m, bool)
        if m.shape != (h, w):
            raise ValueError(f"masks: expected {(h, w)}, got {m.shape}")
        r = cv2.resize(m.astype(np.float32), (nw, nh), interpolation=cv2.INTER_AREA) > 0.4
        if not r.any():
            continue
        labels[r & (labels != 0)] = -1
        labels[r & (labels == 0)] = k + 1
        masks.append(r)
    return _Prepared(small, labels, masks, float(sample.weight))


def _augment(
    p: _Prepared, rng: np.random.Generator, o: SegmenterTrainOptions
) -> tuple[np.ndarray, np.ndarray]:
    """A random crop (crop_px square) of a prepared image -> (rgb float32 (3, S, S) [0, 1],
    labels (S, S) int16), with the augmentations the options turn on."""
    img, lab = p.rgb, p.labels
    if o.augment_scale:
        f = float(np.exp(rng.uniform(np.log(0.7), np.log(1.4))))
        h, w = lab.shape
        size = (max(8, round(w * f)), max(8, round(h * f)))
        img = cv2.resize(img, size, interpolation=cv2.INTER_LINEAR)
        lab = cv2.resize(lab, size, interpolation=cv2.INTER_NEAREST)
    S = o.crop_px
    h, w = lab.shape
    if h < S or w < S:  # pad with the image's mean colour and background
        ph, pw = max(0, S - h), max(0, S - w)
        mean = img.reshape(-1, 3).mean(0)
        img = np.pad(img, ((0, ph), (0, pw), (0, 0)))
        img[h:, :] = mean
        img[:, w:] = mean
        lab = np.pad(lab, ((0, ph), (0, pw)))
        h, w = lab.shape
    # crops centred on a DLO pixel half the time (DLOs are a few % of the pixels)
    fgy, fgx = np.nonzero(lab != 0)
    if len(fgy) and rng.random() < 0.5:
        j = int(rng.integers(len(fgy)))
        y0 = int(np.clip(fgy[j] - S // 2 + rng.integers(-S // 4, S // 4 + 1), 0, h - S))
        x0 = int(np.clip(fgx[j] - S // 2 + rng.integers(-S // 4, S // 4 + 1), 0, w - S))
    else:
        y0, x0 = int(rng.integers(0, h - S + 1)), int(rng.integers(0, w - S + 1))
    img = img[y0 : y0 + S, x0 : x0 + S].astype(np.float32) / 255.0
    lab = lab[y0 : y0 + S, x0 : x0 + S]
    if o.augment_flips:
        if rng.random() < 0.5:
            img, lab = img[:, ::-1], lab[:, ::-1]
        if rng.random() < 0.5:
            img, lab = img[::-1], lab[::-1]
        if rng.random() < 0.5:
            img, lab = img.transpose(1, 0, 2), lab.T
    img = np.ascontiguousarray(img)
    if o.augment_colour:
        img = _colour_jitter(img, rng)
    if o.augment_blur and rng.random() < 0.4:
        img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.4, 1.5)))
    if o.augment_colour and rng.random() < 0.5:
        img = img + rng.normal(0, rng.uniform(0.005, 0.03), img.shape).astype(np.float32)
    img = np.clip(img, 0.0, 1.0)
    return np.ascontiguousarray(img.transpose(2, 0, 1)), np.ascontiguousarray(lab)


def _colour_jitter(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(S, S, 3) float [0, 1] -> the same with random hue turn, saturation, per-channel gain,
    contrast, brightness and gamma."""
    if rng.random() < 0.5:
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
        hsv[..., 0] = (hsv[..., 0] + rng.uniform(-25, 25)) % 360.0
        hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(0.7, 1.3), 0, 1)
        img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    img = img * rng.uniform(0.85, 1.15, 3).astype(np.float32)
    m = img.mean()
    img = (img - m) * rng.uniform(0.75, 1.3) + m + rng.uniform(-0.1, 0.1)
    img = np.clip(img, 0.0, 1.0) ** rng.uniform(0.8, 1.25)
    return img.astype(np.float32)


def split_train_val(n: int, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Image indices -> (train, val), deterministic from the seed (val: round(n * fraction),
    at least 1 where n >= 2 and fraction > 0)."""
    order = np.random.default_rng(seed).permutation(n)
    n_val = int(round(n * val_fraction))
    if val_fraction > 0 and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    val = sorted(int(i) for i in order[:n_val])
    train = sorted(int(i) for i in order[n_val:])
    return train, val


# ----------------------------------------------------------------------------- losses


def segmenter_loss(
    logits: torch.Tensor, emb: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor
) -> torch.Tensor:
    """logits (B, 1, H, W), emb (B, E, H, W), labels (B, H, W) int (0 background, -1 overlap),
    weights (B,) -> scalar: BCE + soft Dice on the foreground + the discriminative loss."""
    fg = (labels != 0).float()
    bce = F.binary_cross_entropy_with_logits(logits[:, 0], fg, reduction="none").mean((1, 2))
    prob = torch.sigmoid(logits[:, 0])
    inter = (prob * fg).sum((1, 2))
    dice = 1.0 - (2 * inter + 1.0) / (prob.sum((1, 2)) + fg.sum((1, 2)) + 1.0)
    disc = torch.stack([_discriminative(emb[b], labels[b]) for b in range(emb.shape[0])])
    per = 2.0 * bce + dice + disc
    return (per * weights).sum() / weights.sum().clamp_min(1e-6)


def _discriminative(emb: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """emb (E, H, W), labels (H, W) -> pull + push + 0.001 * |means| (De Brabandere et al.)."""
    ids = [int(i) for i in torch.unique(labels) if int(i) > 0]
    if not ids:
        return emb.sum() * 0.0
    E = emb.shape[0]
    flat = emb.reshape(E, -1)
    lab = labels.reshape(-1)
    means, pull = [], []
    for i in ids:
        x = flat[:, lab == i]  # (E, n)
        mu = x.mean(1)
        means.append(mu)
        d = (x - mu[:, None]).norm(dim=0)
        pull.append((F.relu(d - PULL_MARGIN) ** 2).mean())
    M = torch.stack(means)  # (K, E)
    loss = torch.stack(pull).mean() + 0.001 * M.norm(dim=1).mean()
    if len(ids) > 1:
        dm = torch.cdist(M, M)
        off = ~torch.eye(len(ids), dtype=torch.bool, device=M.device)
        loss = loss + (F.relu(2 * PUSH_MARGIN - dm[off]) ** 2).mean()
    return loss


# ----------------------------------------------------------------------------- training


def _pad16(x: torch.Tensor) -> torch.Tensor:
    h, w = x.shape[-2:]
    return F.pad(x, [0, (-w) % PAD_MULTIPLE, 0, (-h) % PAD_MULTIPLE], mode="replicate")


def _evaluate(net: SegmenterNet, val: list[_Prepared], device: torch.device) -> tuple[float, float]:
    """(val loss, mean instance IoU over all val instances) at the training scale."""
    if not val:
        return float("nan"), float("nan")
    net.eval()
    losses, ious = [], []
    with torch.no_grad():
        for p in val:
            h, w = p.labels.shape
            x = torch.from_numpy(p.rgb).permute(2, 0, 1)[None].float().div(255.0).to(device)
            logits, emb = net(_pad16(x))
            logits, emb = logits[..., :h, :w], emb[..., :h, :w]
            lab = torch.from_numpy(p.labels.astype(np.int64))[None].to(device)
            losses.append(float(segmenter_loss(logits, emb, lab, torch.ones(1, device=device))))
            prob = torch.sigmoid(logits)[0, 0].cpu().numpy()
            pred = group_instances(prob, emb[0].cpu().numpy(), min_area_px=20)
            ious += instance_ious(pred, p.masks)
    net.train()
    return float(np.mean(losses)), float(np.mean(ious)) if ious else float("nan")


def _batches(n: int, o: SegmenterTrainOptions, rng: np.random.Generator) -> list[np.ndarray]:
    order = rng.permutation(np.repeat(np.arange(n), o.crops_per_image))
    return [order[i : i + o.batch] for i in range(0, len(order), o.batch)]


def train_segmenter(  # noqa: C901 - one loop: epochs, batches, evaluation, stop checks
    samples: Sequence[TrainSample],
    options: SegmenterTrainOptions | None = None,
    *,
    progress: Callable[[dict[str, Any]], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> SegmenterTrainResult:
    """Train a SegmenterNet on the samples -> the best checkpoint by validation IoU.

    progress gets {"epoch", "epochs", "train_loss", "val_loss", "val_iou", "seconds"} after
    every epoch; should_stop is asked after every batch (True: stop, keep the best so far).
    Reproducible for a seed on one device and thread count."""
    o = options or SegmenterTrainOptions()
    if not samples:
        raise ValueError("samples: at least one image is needed")
    t_start = time.perf_counter()
    device = torch.device(o.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    torch.manual_seed(o.seed)
    rng = np.random.default_rng(o.seed)
    prepared = [_prepare(s, o.input_long_side) for s in samples]
    train_idx, val_idx = split_train_val(len(prepared), o.val_fraction, o.seed)
    train = [prepared[i] for i in train_idx]
    val = [prepared[i] for i in val_idx]
    net = SegmenterNet(width=o.width, embed_dim=o.embed_dim).to(device)
    opt = torch.optim.AdamW(net.parameters(), lr=o.lr, weight_decay=o.weight_decay)
    steps = o.epochs * math.ceil(len(train) * o.crops_per_image / o.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=o.lr, total_steps=max(steps, 1), pct_start=0.15
    )
    _, untrained_iou = _evaluate(net, val, device)
    curve: list[dict[str, Any]] = []
    best: tuple[float, float, int, dict[str, torch.Tensor]] | None = None
    stopped = ""
    for epoch in range(1, o.epochs + 1):
        net.train()
        losses = []
        for idx in _batches(len(train), o, rng):
            crops = [_augment(train[i], rng, o) for i in idx]
            x = torch.from_numpy(np.stack([c[0] for c in crops])).to(device)
            lab = torch.from_numpy(np.stack([c[1] for c in crops]).astype(np.int64)).to(device)
            wts = torch.tensor([train[i].weight for i in idx], dtype=torch.float32, device=device)
            logits, emb = net(x)
            loss = segmenter_loss(logits, emb, lab, wts)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
            if should_stop is not None and should_stop():
                stopped = "should_stop"
                break
            if time.perf_counter() - t_start > 60 * o.max_minutes:
                stopped = "max_minutes"
                break
        val_loss, val_iou = _evaluate(net, val, device)
        row = {
            "epoch": epoch,
            "epochs": o.epochs,
            "train_loss": round(float(np.mean(losses)), 5) if losses else float("nan"),
            "val_loss": round(val_loss, 5),
            "val_iou": round(val_iou, 5),
            "seconds": round(time.perf_counter() - t_start, 2),
        }
        curve.append(row)
        score = val_iou if not math.isnan(val_iou) else -row["train_loss"]
        tie = -val_loss if not math.isnan(val_loss) else 0.0
        if best is None or (score, tie) > (best[0], best[1]):
            state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
            best = (score, tie, epoch, state)
        if progress is not None:
            progress(dict(row))
        if stopped:
            break
    assert best is not None
    best_row = curve[best[2] - 1]
    metrics = {
        "val_iou": best_row["val_iou"],
        "val_loss": best_row["val_loss"],
        "train_loss": best_row["train_loss"],
        "untrained_val_iou": round(untrained_iou, 5),
        "best_epoch": best[2],
        "epochs_run": len(curve),
        "stopped": stopped or None,
        "train_seconds": round(time.perf_counter() - t_start, 2),
    }
    state = copy.deepcopy(best[3])
    opts = asdict(o)
    manifest = {
        "format": FORMAT,
        "net": SegmenterNet(width=o.width, embed_dim=o.embed_dim).config(),
        "input_long_side": o.input_long_side,
        "threshold": DEFAULT_THRESHOLD,
        "bandwidth": DEFAULT_BANDWIDTH,
        "data": {
            "images": len(prepared),
            "train_images": len(train),
            "val_images": len(val),
            "instances": sum(len(p.masks) for p in prepared),
            "val_indices": val_idx,
        },
        "options": opts,
        "metrics": metrics,
        "device": device.type,
        "torch": torch.__version__,
        "weights_sha256": weights_sha256(state),
    }
    return SegmenterTrainResult(state, manifest, metrics, curve)
