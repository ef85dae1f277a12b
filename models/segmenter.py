"""A compact DLO instance segmenter: a small U-Net predicting a foreground mask and a per-pixel
embedding whose clusters are the DLO instances (a discriminative-loss embedding, De Brabandere
et al. 2017), so that two DLOs that cross split where they meet.

Pure torch + numpy (no dlolab service imports). The pieces a robot cell needs without dlolab:
`export_torchscript` writes a TorchScript file (input: (1, 3, H, W) float in [0, 1], any size;
output: foreground probability (1, 1, H, W) and embedding (1, E, H, W) at that size) and
`group_instances` (numpy only, meant to be copied) turns those two arrays into instance masks.
The `SegmenterPredictor` runs exactly that pair, so the exported file and the service give the
same masks.
"""

from __future__ import annotations

import hashlib
import io
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

FORMAT = "dlolab-segmenter/1"
DEFAULT_LONG_SIDE = 320
DEFAULT_THRESHOLD = 0.5
DEFAULT_BANDWIDTH = 1.0  # embedding distance of a pixel to its instance's centre (pull margin 0.5)
PAD_MULTIPLE = 16  # 4 poolings


def _block(cin: int, cout: int) -> nn.Sequential:
    """Two 3x3 conv + GroupNorm + ReLU (GroupNorm: no running statistics, so a few small
    batches train and evaluate alike)."""
    g = 4 if cout % 4 == 0 else 1
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1, bias=False),
        nn.GroupNorm(g, cout),
        nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1, bias=False),
        nn.GroupNorm(g, cout),
        nn.ReLU(inplace=True),
    )


class SegmenterNet(nn.Module):
    """U-Net with 4 poolings (receptive field ~180 px at the input scale) and two 1x1 heads.

    forward: x (B, 3, H, W) float in [0, 1], H and W multiples of 16 ->
    (logits (B, 1, H, W), embedding (B, E, H, W)). Two normalised coordinate channels join the
    bottleneck, so embeddings may differ between far apart DLOs of one colour."""

    def __init__(self, width: int = 16, embed_dim: int = 8) -> None:
        super().__init__()
        if width < 4 or embed_dim < 2:
            raise ValueError("width >= 4 and embed_dim >= 2")
        self.width = int(width)
        self.embed_dim = int(embed_dim)
        w = self.width
        self.enc0 = _block(3, w)
        self.enc1 = _block(w, 2 * w)
        self.enc2 = _block(2 * w, 4 * w)
        self.enc3 = _block(4 * w, 4 * w)
        self.bottleneck = _block(4 * w + 2, 4 * w)
        self.dec3 = _block(8 * w, 4 * w)
        self.dec2 = _block(8 * w, 2 * w)
        self.dec1 = _block(4 * w, w)
        self.dec0 = _block(2 * w, w)
        self.head_fg = nn.Conv2d(w, 1, 1)
        self.head_emb = nn.Conv2d(w, self.embed_dim, 1)
        assert self.head_fg.bias is not None
        nn.init.constant_(self.head_fg.bias, -3.0)  # DLOs are a few % of the pixels

    def config(self) -> dict[str, Any]:
        """The constructor's kwargs (recorded in the manifest)."""
        return {"width": self.width, "embed_dim": self.embed_dim}

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, H, W) [0, 1] -> (logits (B, 1, H, W), embedding (B, E, H, W))."""
        x = (x - 0.45) / 0.25
        e0 = self.enc0(x)
        e1 = self.enc1(F.max_pool2d(e0, 2))
        e2 = self.enc2(F.max_pool2d(e1, 2))
        e3 = self.enc3(F.max_pool2d(e2, 2))
        b = F.max_pool2d(e3, 2)
        bh, bw = b.shape[2], b.shape[3]
        ys = torch.linspace(-1.0, 1.0, bh, device=b.device, dtype=b.dtype)
        xs = torch.linspace(-1.0, 1.0, bw, device=b.device, dtype=b.dtype)
        gy = ys.view(1, 1, bh, 1).expand(b.shape[0], 1, bh, bw)
        gx = xs.view(1, 1, 1, bw).expand(b.shape[0], 1, bh, bw)
        b = self.bottleneck(torch.cat([b, gy, gx], 1))
        d3 = self.dec3(torch.cat([F.interpolate(b, scale_factor=2.0), e3], 1))
        d2 = self.dec2(torch.cat([F.interpolate(d3, scale_factor=2.0), e2], 1))
        d1 = self.dec1(torch.cat([F.interpolate(d2, scale_factor=2.0), e1], 1))
        d0 = self.dec0(torch.cat([F.interpolate(d1, scale_factor=2.0), e0], 1))
        return self.head_fg(d0), self.head_emb(d0)


class SegmenterModule(nn.Module):
    """What the exported TorchScript file holds: resize to the manifest's long side, pad to a
    multiple of 16, run the net, and bring the outputs back to the input's size.

    forward: x (1, 3, H, W) float in [0, 1] -> (prob (1, 1, H, W) in [0, 1], embedding
    (1, E, H, W))."""

    def __init__(self, net: SegmenterNet, long_side: int = DEFAULT_LONG_SIDE) -> None:
        super().__init__()
        self.net = net
        self.long_side = int(long_side)
        self.multiple = PAD_MULTIPLE

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(1, 3, H, W) [0, 1] -> (prob (1, 1, H, W), embedding (1, E, H, W))."""
        h, w = x.shape[2], x.shape[3]
        scale = float(self.long_side) / float(max(h, w))
        m = self.multiple
        nh = max(m, int(round(h * scale)))
        nw = max(m, int(round(w * scale)))
        y = F.interpolate(x, size=[nh, nw], mode="bilinear", align_corners=False, antialias=True)
        ph = (m - nh % m) % m
        pw = (m - nw % m) % m
        y = F.pad(y, [0, pw, 0, ph], mode="replicate")
        logits, emb = self.net(y)
        out = torch.cat([logits, emb], 1)[:, :, :nh, :nw]
        out = F.interpolate(out, size=[h, w], mode="bilinear", align_corners=False)
        return torch.sigmoid(out[:, :1]), out[:, 1:]


@dataclass
class InstancePrediction:
    """One predicted DLO: its mask (H, W) bool at the image's resolution and a score in [0, 1]
    (the mean foreground probability over the mask)."""

    mask: np.ndarray
    score: float


def group_instances(
    prob: np.ndarray,
    embedding: np.ndarray,
    *,
    threshold: float = DEFAULT_THRESHOLD,
    bandwidth: float = DEFAULT_BANDWIDTH,
    min_area_px: int = 50,
    max_instances: int = 32,
    max_points: int = 8000,
    merge_bandwidths: float = 2.0,
) -> list[InstancePrediction]:
    """Foreground probability (H, W) and embedding (E, H, W) -> instance masks (numpy only).

    Foreground: prob > threshold. Centres: repeatedly take the unassigned foreground pixel of
    highest probability, move it to the mean embedding of the unassigned pixels within
    `bandwidth` of it (5 mean-shift steps), and mark those pixels assigned; a cluster under
    min_area_px is noise and yields no centre, nor one within merge_bandwidths x bandwidth of
    an earlier centre (that instance's drifted edge pixels: the loss pushes two instances'
    means 3.0 apart). Then every foreground pixel joins its nearest centre (so no pixel is
    lost between clusters), and instances under min_area_px are dropped.
    The centres come from every k-th foreground pixel, at most max_points of them.
    Deterministic; ordered by area, largest first."""
    prob = np.asarray(prob, np.float32)
    emb = np.asarray(embedding, np.float32)
    fg = prob > threshold
    idx = np.flatnonzero(fg)
    if len(idx) < min_area_px:
        return []
    X = emb.reshape(emb.shape[0], -1)[:, idx].T  # (N, E)
    p = prob.reshape(-1)[idx]
    # the centres from every step-th foreground pixel (at most max_points: a full HD mask's
    # mean-shift would cost more than the network); every pixel is assigned below
    step = max(1, -(-len(idx) // max_points))
    Xs, ps, min_s = X[::step], p[::step], max(1, min_area_px // step)
    xx, bw2 = (Xs**2).sum(1), float(bandwidth) ** 2  # |x - c|^2 = |x|^2 - 2 x.c + |c|^2
    merge2 = (float(merge_bandwidths) * float(bandwidth)) ** 2

    def within(c: np.ndarray) -> np.ndarray:
        return free & (xx - 2.0 * (Xs @ c) + float(c @ c) < bw2)

    order = np.argsort(-ps, kind="stable")
    free = np.ones(len(Xs), bool)
    centres: list[np.ndarray] = []
    for _ in range(4 * max_instances):
        if len(centres) >= max_instances or free.sum() < min_s:
            break
        seed = order[free[order]][0]
        c = Xs[seed]
        near = within(c)
        for _ in range(5):
            if not near.any():
                break
            c = Xs[near].mean(0)
            near = within(c)
        near[seed] = True
        free &= ~near
        apart = all(float(((c - o) ** 2).sum()) >= merge2 for o in centres)
        if near.sum() >= min_s and apart:
            centres.append(c)
    if not centres:
        return []
    C = np.stack(centres)  # (K, E)
    d = (C**2).sum(1)[None] - 2.0 * (X @ C.T)  # (N, K): squared distance less |x|^2
    label = d.argmin(1)
    out = []
    for k in range(len(C)):
        sel = label == k
        if sel.sum() < min_area_px:
            continue
        mask = np.zeros(prob.size, bool)
        mask[idx[sel]] = True
        out.append(InstancePrediction(mask.reshape(prob.shape), float(p[sel].mean())))
    out.sort(key=lambda r: -int(r.mask.sum()))
    return out


def _device(device: str | torch.device | None) -> torch.device:
    """The device given, else CUDA where torch finds one, else the CPU."""
    if device is not None:
        return torch.device(device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def build_net(manifest: dict[str, Any]) -> SegmenterNet:
    """A SegmenterNet of the manifest's `net` config."""
    return SegmenterNet(**dict(manifest.get("net") or {}))


class SegmenterPredictor:
    """A trained segmenter ready to run: `set_image` once (the forward pass), then `predict`.

    The input scale (`input_long_side`), threshold and bandwidth come from the manifest."""

    def __init__(
        self, net: SegmenterNet, manifest: dict[str, Any], device: str | None = None
    ) -> None:
        self.manifest = dict(manifest)
        self.device = _device(device)
        self.long_side = int(self.manifest.get("input_long_side", DEFAULT_LONG_SIDE))
        self.threshold = float(self.manifest.get("threshold", DEFAULT_THRESHOLD))
        self.bandwidth = float(self.manifest.get("bandwidth", DEFAULT_BANDWIDTH))
        self.module = SegmenterModule(net, self.long_side).to(self.device).eval()
        self._prob: np.ndarray | None = None
        self._emb: np.ndarray | None = None

    @classmethod
    def from_state(
        cls, state_dict: dict[str, Any], manifest: dict[str, Any], device: str | None = None
    ) -> SegmenterPredictor:
        """A predictor from a state dict and its manifest."""
        net = build_net(manifest)
        net.load_state_dict(state_dict)
        return cls(net, manifest, device)

    @property
    def net(self) -> SegmenterNet:
        """The underlying network."""
        return self.module.net

    def forward(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 RGB -> (prob (H, W) float32, embedding (E, H, W) float32)."""
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb: expected (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        x = torch.from_numpy(np.ascontiguousarray(rgb)).to(self.device)
        x = x.permute(2, 0, 1)[None].float() / 255.0
        with torch.inference_mode():
            prob, emb = self.module(x)
        return prob[0, 0].float().cpu().numpy(), emb[0].float().cpu().numpy()

    def set_image(self, rgb: np.ndarray) -> None:
        """Run the network on an (H, W, 3) uint8 RGB image (the costly part), once."""
        self._prob, self._emb = self.forward(rgb)

    def predict(self, min_area_px: int = 50, max_instances: int = 32) -> list[InstancePrediction]:
        """The instance masks of the image last given to `set_image`, at its resolution."""
        if self._prob is None or self._emb is None:
            raise RuntimeError("predict: call set_image first")
        return group_instances(
            self._prob,
            self._emb,
            threshold=self.threshold,
            bandwidth=self.bandwidth,
            min_area_px=min_area_px,
            max_instances=max_instances,
        )

    def __call__(self, rgb: np.ndarray, min_area_px: int = 50) -> list[InstancePrediction]:
        """set_image + predict."""
        self.set_image(rgb)
        return self.predict(min_area_px=min_area_px)


def weights_sha256(state_dict: dict[str, Any]) -> str:
    """sha256 of the state dict's torch.save bytes (tensors in key order, on the CPU)."""
    buf = io.BytesIO()
    torch.save({k: v.detach().cpu() for k, v in state_dict.items()}, buf)
    return hashlib.sha256(buf.getvalue()).hexdigest()


def save_segmenter(path: str | Path, state_dict: dict[str, Any], manifest: dict[str, Any]) -> None:
    """Write torch.save({"state_dict", "manifest"}) to `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cpu = {k: v.detach().cpu() for k, v in state_dict.items()}
    torch.save({"state_dict": cpu, "manifest": dict(manifest)}, path)


def segmenter_bytes(state_dict: dict[str, Any], manifest: dict[str, Any]) -> bytes:
    """The bytes `save_segmenter` would write (for a database column or a download)."""
    buf = io.BytesIO()
    cpu = {k: v.detach().cpu() for k, v in state_dict.items()}
    torch.save({"state_dict": cpu, "manifest": dict(manifest)}, buf)
    return buf.getvalue()


def load_segmenter(path: str | Path | bytes, device: str | None = None) -> SegmenterPredictor:
    """A predictor from a file (or its bytes) written by `save_segmenter`."""
    src: Any = io.BytesIO(path) if isinstance(path, bytes | bytearray) else Path(path)
    blob = torch.load(src, map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or "state_dict" not in blob or "manifest" not in blob:
        raise ValueError("segmenter file: expected {'state_dict', 'manifest'}")
    return SegmenterPredictor.from_state(blob["state_dict"], blob["manifest"], device)


def export_torchscript(
    predictor_or_net: SegmenterPredictor | SegmenterNet,
    path: str | Path | io.BytesIO,
    *,
    long_side: int = DEFAULT_LONG_SIDE,
) -> None:
    """Write a TorchScript file a robot cell runs with plain torch + numpy, no dlolab.

    Input: x (1, 3, H, W) float32 RGB in [0, 1], any H, W (the file resizes to its long side,
    `long_side` or the predictor's manifest's, and back). Output: (prob (1, 1, H, W) foreground
    probability, embedding (1, E, H, W)). Instances: `group_instances(prob[0, 0], embedding[0],
    threshold=manifest["threshold"], bandwidth=manifest["bandwidth"])`, numpy only, copied
    from this module; that pair gives the masks `SegmenterPredictor.predict` gives:

        m = torch.jit.load("segmenter.ts").eval()
        x = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255
        with torch.no_grad():
            prob, emb = m(x)
        masks = group_instances(prob[0, 0].numpy(), emb[0].numpy())
    """
    if isinstance(predictor_or_net, SegmenterPredictor):
        net, long_side = predictor_or_net.net, predictor_or_net.long_side
    else:
        net = predictor_or_net
    clone = SegmenterNet(**net.config())
    clone.load_state_dict({k: v.detach().cpu() for k, v in net.state_dict().items()})
    module = SegmenterModule(clone.eval(), long_side).eval()
    with warnings.catch_warnings():  # torch >= 2.10 calls jit.script deprecated; it still runs
        warnings.simplefilter("ignore", DeprecationWarning)
        scripted = torch.jit.script(module)
        torch.jit.save(scripted, path if isinstance(path, io.BytesIO) else str(path))
