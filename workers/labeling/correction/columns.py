"""The network's per-column scoring along the lines of one image, and the correction passes.

A pass cuts tangent-aligned crops at samples along every line (`line_samples`), lets the
column network find where each crop's DLO crosses its centre row (`predict_offsets`), keeps
lines off neighbours of another colour (`exclusive.exclusive`), and moves the dense line
along its normals by the accepted offsets (`apply_offsets`, `_bridge_gaps`)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from models.corrector import CorrectorConfig, decode_columns

from .crops import crops_to_tensor, extract_crops
from .exclusive import exclusive
from .options import CorrectorOptions
from .polylines import local_median, resample_polyline, smooth3, wide_tangents
from .prepared import PreparedImage

__all__ = ["apply_offsets", "line_samples", "passes", "predict_offsets"]

Line = tuple[np.ndarray, np.ndarray, np.ndarray]  # (centreline (K, 2) px, width (K,), conf (K,))


@torch.inference_mode()
def predict_offsets(
    run: Callable[[torch.Tensor], torch.Tensor],
    config: CorrectorConfig,
    dtype: torch.dtype,
    opts: CorrectorOptions,
    image: np.ndarray,
    *,
    points_px: np.ndarray,
    tangents: np.ndarray,
    width_px: np.ndarray,
    pyramid: list[np.ndarray] | None = None,
    logits_out: list | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) px points, (N, 2) tangents, (N,) widths -> signed offsets (N,) px along the
    normal n = (t_y, -t_x) to the predicted centreline, confidences (N,) in [0, 1].
    logits_out: a list that receives the (N, S) float32 column logits. run: the network
    (`precision.freeze`), its input dtype `dtype`; batches of opts.batch_size crops."""
    if len(points_px) == 0:
        if logits_out is not None:
            logits_out.append(np.zeros((0, config.crop_size), np.float32))
        return np.zeros(0), np.zeros(0)
    cfg = config
    win = np.asarray(cfg.window_px(np.asarray(width_px, float)), float)
    crops = extract_crops(
        image, points_px, tangents, win, crop_size=cfg.crop_size, rows=cfg.rows, pyramid=pyramid
    )
    x_all = crops_to_tensor(crops)
    cols, confs = [], []
    for b in range(0, len(crops), opts.batch_size):
        x = x_all[b : b + opts.batch_size]
        k = len(x)
        # batches of a few fixed sizes (powers of two): oneDNN reuses its kernels for a
        # shape it has seen; a new batch size each call costs ~1.5x (zero crops pad it)
        size = min(1 << (k - 1).bit_length(), opts.batch_size)
        if size > k:
            x = torch.cat([x, x.new_zeros((size - k, *x.shape[1:]))])
        x = x.to(dtype).contiguous(memory_format=torch.channels_last)
        if opts.flip_tta:  # average with the mirrored crop (cancels left/right bias)
            lg = run(torch.cat([x, x.flip(-1)])).float()
            logits = 0.5 * (lg[:size] + lg[size:].flip(-1))
        else:
            logits = run(x).float()
        c, m = decode_columns(logits[:k])
        cols.append(c.numpy())
        confs.append(m.numpy())
        if logits_out is not None:
            logits_out.append(logits[:k].numpy())
    col = np.concatenate(cols)
    conf = np.concatenate(confs)
    if logits_out is not None:
        logits_out[:] = [np.concatenate(logits_out)]
    h = (cfg.crop_size - 1) / 2.0
    return (col - h) * win / cfg.crop_size, conf


def line_samples(uv, w, step_factor: float, min_step_px: float):
    """A pass's sample points on one line: dense 1 px polyline, its tangents, the indices of
    the samples every ~step (step_factor x the median width)."""
    dense, wd = resample_polyline(uv, 1.0, values=w)
    tg = wide_tangents(dense, 3)
    step = max(min_step_px, step_factor * float(np.median(wd)))
    n_s = max(int(round((len(dense) - 1) / step)), 1)
    si = np.unique(np.round(np.linspace(0, len(dense) - 1, n_s + 1)).astype(int))
    return dense, wd, tg, si, step


def apply_offsets(samples, off, conf, opts: CorrectorOptions):
    """The net's offsets at a line's samples -> filtered offsets interpolated and lightly
    smoothed along the arc, dense points moved along their normals."""
    dense, wd, tg, si, step = samples
    ww = wd[si]
    lim = np.minimum(opts.max_offset_factor * ww, opts.max_offset_px)
    ok = (conf >= opts.min_confidence) & (np.abs(off) <= lim)
    # consistency with neighbours: robust local median of accepted offsets
    if ok.sum() >= 3:
        med = local_median(off, ok, 3)
        tol = np.maximum(opts.neighbour_tol_factor * ww, 1.5)
        ok &= np.abs(off - med) <= tol
    arc = np.arange(len(dense), dtype=float)
    if ok.any():
        off_d = np.interp(arc, si[ok].astype(float), off[ok])
        sig = max(step * opts.smooth_sigma_factor, 1.0)
        rad = int(np.ceil(2.5 * sig))
        k = np.exp(-0.5 * (np.arange(-rad, rad + 1) / sig) ** 2)
        k /= k.sum()
        off_d = np.convolve(np.pad(off_d, rad, mode="edge"), k, mode="valid")
        conf_d = np.interp(arc, si.astype(float), np.where(ok, conf, 0.0))
    else:
        off_d = np.zeros(len(dense))
        conf_d = np.zeros(len(dense))
    n = np.stack([tg[:, 1], -tg[:, 0]], axis=1)
    moved = dense + off_d[:, None] * n
    if opts.bridge_factor > 0 and ok.any():
        reach = max(opts.bridge_factor * float(np.median(ww)), 40.0)
        moved = _bridge_gaps(moved, si, ok, reach)
    return moved, wd, conf_d


def passes(
    predict: Callable,
    prepared: PreparedImage,
    pyr: list[np.ndarray],
    lines: list[Line],
    *,
    opts: CorrectorOptions,
    config: CorrectorConfig,
) -> list[Line]:
    """The correction passes over all lines of one image, each pass one batch of crops.
    predict: `CnnCorrector.predict_offsets`; pyr: the image pyramid the crops sample."""
    for it in range(max(opts.iterations, 1)):
        factor = opts.step_factor if it == 0 else opts.later_step_factor
        samples = [line_samples(uv, w, factor, opts.min_step_px) for uv, w, _ in lines]
        together = opts.exclusive and len(samples) > 1
        lg = [] if together else None
        off, conf = predict(
            prepared.image,
            np.concatenate([d[si] for d, _, _, si, _ in samples]),
            np.concatenate([t[si] for _, _, t, si, _ in samples]),
            np.concatenate([wd[si] for _, wd, _, si, _ in samples]),
            pyramid=pyr,
            logits_out=lg,
        )
        cuts = np.cumsum([len(sm[3]) for sm in samples])[:-1]
        offs, confs = np.split(off, cuts), np.split(conf, cuts)
        if together:
            offs, confs = exclusive(
                prepared.blurred,
                samples,
                offs,
                confs,
                np.split(lg[0], cuts),
                opts=opts,
                cfg=config,
            )
        lines = [
            smooth3(apply_offsets(sm, o, c, opts))
            for sm, o, c in zip(samples, offs, confs, strict=True)
        ]
    return lines


def _bridge_gaps(uv: np.ndarray, si: np.ndarray, ok: np.ndarray, max_len_px: float) -> np.ndarray:
    """Short runs of rejected samples between accepted ones -> a cubic Hermite bridge from the
    corrected point and tangent before the run to those after it.

    uv: (K, 2) corrected 1 px polyline; si: (S,) its sample indices; ok: (S,) accepted samples.
    Interpolated offsets keep whatever bump the input line had there, and the next pass's crops,
    rotated by that bump's tangent, see the DLO askew and fail again: the bridge follows the
    DLO's own direction on both sides. Runs whose ends lie over max_len_px apart, or turning by
    more than 60 degrees, are left as they are."""
    acc = np.flatnonzero(ok)
    if len(acc) < 2 or len(uv) < 8:
        return uv
    out = uv.copy()
    cos60 = 0.5
    r = max(int(round(0.25 * max_len_px)), 3)  # tangents from the accepted side only
    for i0, i1 in zip(acc[:-1], acc[1:], strict=True):
        if i1 - i0 < 2:
            continue
        a, b = int(si[i0]), int(si[i1])
        pa, pb = uv[a], uv[b]
        chord = pb - pa
        c = float(np.linalg.norm(chord))
        if b - a < 3 or c > max_len_px or c < 1e-6:
            continue
        ta, tb = pa - uv[max(a - r, 0)], uv[min(b + r, len(uv) - 1)] - pb
        if min(np.linalg.norm(ta), np.linalg.norm(tb)) < 2.0:
            continue
        ta, tb = ta / np.linalg.norm(ta), tb / np.linalg.norm(tb)
        ch = chord / c
        if min(float(ta @ ch), float(tb @ ch), float(ta @ tb)) < cos60:
            continue
        s = np.linspace(0.0, 1.0, b - a + 1)[:, None]
        h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
        h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
        out[a : b + 1] = h00 * pa + h10 * c * ta + h01 * pb + h11 * c * tb
    return out
