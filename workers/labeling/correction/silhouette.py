"""Sub-pixel silhouette centring of a corrected centreline, and the DLO's width from it.

`silhouette(edges, uv, w)`: across the DLO at every sample, the colour-gradient peaks near
-w/2 and +w/2 are its two edges (`_profiles`, `_side_peaks`: a cast shadow's edge and a
shaded limb's step inside the DLO are no edges of it); each side's strongest or outermost
peak, the pair whose separation is nearest w (`_chosen_pair`); where the pair is plausible
(`_accepted`) the point moves to its midpoint, smoothed along the DLO (`_offsets`), and the
pairs' separations give the width factor (`_width_factor`).
(measurements: docs/MEASUREMENTS.md)
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .polylines import local_median, wide_tangents

__all__ = ["SNAP_FADE_PX", "SilhouetteOptions", "silhouette", "snap_to_edges"]

# widths over which the silhouette centring fades in, px (measurements: docs/MEASUREMENTS.md)
SNAP_FADE_PX = (7.0, 12.0)


@dataclass(frozen=True)
class SilhouetteOptions:
    """The silhouette centring's tuning (`silhouette`): factors of the width w, or px."""

    # profiles across the DLO every step_px samples of the dense centreline
    step_px: float = 1.0
    # edges are sought within search x w of -w/2 and +w/2
    search: float = 0.2
    # an edge pair's separation within width_tol x w (+1 px) of w
    width_tol: float = 0.12
    # an edge pair's midpoint within shift_tol x w (+0.5 px) of the centreline
    shift_tol: float = 0.1
    # the least colour-gradient magnitude of an edge
    min_grad: float = 4.0
    # the moves are smoothed over smooth_factor x w (at least 2 px)
    smooth_factor: float = 0.25
    # the profiles' step across the DLO, px
    dt: float = 0.25
    # the move fades in over these widths, px (thin DLOs keep the network's position)
    fade_in_px: tuple[float, float] = SNAP_FADE_PX
    # no width factor where the accepted pairs' ratios spread (IQR) wider than this
    max_spread: float = 0.06
    # the outermost peak counts from this x the strongest (0: the strongest only)
    outer_fraction: float = 0.15
    # a cast shadow's edge: chromaticity tolerance (0: the rule off) and probe distance, px
    shadow_chroma_tol: float = 0.04
    shadow_probe_px: float = 1.25
    # a shaded limb's step inside the DLO: chromaticity tolerance (0: the rule off)
    limb_chroma_tol: float = 0.04


_DEFAULT_OPTIONS = SilhouetteOptions()


def snap_to_edges(
    image_f32: np.ndarray,
    uv: np.ndarray,
    w: np.ndarray,
    *,
    options: SilhouetteOptions | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel silhouette centring (`silhouette`) -> (moved uv (K, 2), (K,) bool: moved)."""
    out, moved, _ = silhouette(image_f32, uv, w, options=options)
    return out, moved


def silhouette(
    image_f32: np.ndarray,
    uv: np.ndarray,
    w: np.ndarray,
    *,
    options: SilhouetteOptions | None = None,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Sub-pixel silhouette centring of a dense (~1 px) centreline (K, 2) px already within
    ~0.1 width of the DLO, widths w (K,) px -> (moved uv (K, 2), (K,) bool: moved, width
    factor); options: `SilhouetteOptions` (None: the defaults).

    Edges are sought within search x w of -w/2 and +w/2 (`_side_peaks`: outer_fraction,
    shadow_chroma_tol / shadow_probe_px, limb_chroma_tol; a tol of 0 turns its rule off).
    A point moves where both edges are found (gradient >= min_grad), their separation within
    width_tol of w and their midpoint within shift_tol x w (+0.5 px) of it (`_accepted`),
    smoothed over smooth_factor x w (`_offsets`). The network follows the shading of wide
    DLOs by up to ~2 px; the silhouette does not move with the lighting. Thin DLOs keep the
    network's position: the move fades in over widths fade_in_px. The width factor: the
    median separation / w of the accepted pairs, clipped to [0.85, 1.15] and faded in; NaN
    where too few were accepted or their ratios spread wider than max_spread (IQR).
    image_f32: (H, W, 3) float32, lightly blurred (`prepared.edge_image`); dt: profile step
    px."""
    o = _DEFAULT_OPTIONS if options is None else options
    K = len(uv)
    moved = np.zeros(K, bool)
    if K < 5 or float(np.max(w)) <= o.fade_in_px[0]:
        return uv, moved, float("nan")
    pr = _profiles(image_f32, uv, w, step_px=o.step_px, search=o.search, dt=o.dt)
    probe = int(round(o.shadow_probe_px / o.dt))
    tols = dict(
        outer_fraction=o.outer_fraction, shadow_tol=o.shadow_chroma_tol, limb_tol=o.limb_chroma_tol
    )
    *left, limb_l = _side_peaks(pr, -0.5 * pr.ww, -1, probe=probe, **tols)
    *right, limb_r = _side_peaks(pr, 0.5 * pr.ww, 1, probe=probe, **tols)
    tl, tr, gl, gr, one_sided = _chosen_pair(left, right, limb_l, limb_r, pr.ww)
    mid, sep = 0.5 * (tl + tr), tr - tl
    ok = _accepted(
        mid, sep, gl, gr, pr.ww, min_grad=o.min_grad, width_tol=o.width_tol, shift_tol=o.shift_tol
    )
    if ok is None:
        return uv, moved, float("nan")
    lo, hi = o.fade_in_px
    fade = float(np.clip((pr.wm - lo) / max(hi - lo, 1e-9), 0, 1))
    two = ok & ~one_sided  # one-sided pairs have the expected width by construction
    width_factor = _width_factor(sep, pr.ww, two, fade, max_spread=o.max_spread)
    off, moved = _offsets(pr, mid, ok, K, fade_in_px=o.fade_in_px, smooth_factor=o.smooth_factor)
    return uv + off[:, None] * pr.nrm, moved, width_factor


@dataclass(frozen=True)
class _Profiles:
    """Colour profiles across the DLO at its samples (`_profiles`)."""

    nrm: np.ndarray  # (K, 2) unit normals of the dense centreline
    si: np.ndarray  # (N,) indices of the samples in it
    ww: np.ndarray  # (N,) widths at the samples, px
    wm: float  # their median, px
    ts: np.ndarray  # (L,) positions across the DLO, px (0: the centreline)
    prof: np.ndarray  # (N, L, 3) float32 colours at them (averaged over 3 px along the DLO)
    gmag: np.ndarray  # (N, L) colour-gradient magnitude across the DLO
    core: np.ndarray  # (N, 3) the DLO's own colour: the mean of its central 60 %
    r: np.ndarray  # (N, 1) px: an edge is sought within r of where it is expected
    dt: float  # the step of ts, px


def _profiles(image_f32, uv, w, *, step_px: float, search: float, dt: float) -> _Profiles:
    """Profiles across a dense centreline (K, 2) px every step_px samples, dt px apart, out to
    half a width + max(search x w, 1.5 px) + 2 dt on either side."""
    K = len(uv)
    tg = wide_tangents(uv, 3)
    nrm = np.stack([tg[:, 1], -tg[:, 0]], 1)
    si = np.unique(np.round(np.linspace(0, K - 1, max(int((K - 1) / step_px), 1) + 1)).astype(int))
    ww = np.asarray(w, float)[si]
    wm = float(np.median(ww))
    half = 0.5 * wm + max(search * wm, 1.5) + 2 * dt
    ts = np.arange(-half, half + 1e-9, dt)
    along = np.array([-1.5, 0.0, 1.5])  # profiles averaged over 3 px along the DLO
    p, n, t = uv[si], nrm[si], tg[si]
    N, L = len(si), len(ts)
    X = p[:, None, None, 0] + along[None, :, None] * t[:, None, None, 0] + ts * n[:, None, None, 0]
    Y = p[:, None, None, 1] + along[None, :, None] * t[:, None, None, 1] + ts * n[:, None, None, 1]
    three = cv2.remap(
        image_f32,
        X.reshape(N * 3, L).astype(np.float32),
        Y.reshape(N * 3, L).astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    ).reshape(N, 3, L, -1)
    prof = (three[:, 0] + three[:, 1] + three[:, 2]) / np.float32(3)
    grad = np.zeros_like(prof)
    grad[:, 1:-1] = (prof[:, 2:] - prof[:, :-2]) / (2 * dt)
    gmag = np.sqrt(np.einsum("nlc,nlc->nl", grad, grad))
    r = np.maximum(search * ww, 1.5)[:, None]
    core = prof[:, np.abs(ts) <= max(0.3 * wm, ts[1] - ts[0])].mean(1)
    return _Profiles(nrm, si, ww, wm, ts, prof, gmag, core, r, dt)


def _refine(pr: _Profiles, g: np.ndarray, j: np.ndarray):
    """Sub-pixel position (N,) px and magnitude (N,) of the peaks of g (N, L) at columns j."""
    rows = np.arange(len(g))
    g0, g1, g2 = g[rows, j - 1], g[rows, j], g[rows, j + 1]
    den = g0 - 2 * g1 + g2
    sub = np.where((den < 0) & (g0 >= 0) & (g2 >= 0), 0.5 * (g0 - g2) / np.minimum(den, -1e-9), 0)
    return pr.ts[j] + np.clip(sub, -0.5, 0.5) * pr.dt, g1


def _side_peaks(
    pr: _Profiles,
    centre: np.ndarray,
    side: int,
    *,
    probe: int,
    outer_fraction: float,
    shadow_tol: float,
    limb_tol: float,
):
    """The strongest and the outermost gradient peak near `centre` (N,) px (one per sample)
    that are not a cast shadow's edge nor a shaded limb's inside the DLO (side: -1 left, +1
    right of the centreline), each as (position, magnitude), and (N,) bool: the side shows only
    a limb's peaks. outer_fraction: the outermost counts from this x the strongest (0: the
    strongest only)."""
    ts, L = pr.ts, len(pr.ts)
    rows = np.arange(len(centre))
    g = np.where(np.abs(ts[None, :] - centre[:, None]) <= pr.r, pr.gmag, -1.0)
    j = np.clip(np.argmax(g, 1), 1, L - 2)
    loc = np.zeros_like(g, bool)
    loc[:, 1:-1] = (g[:, 1:-1] >= g[:, :-2]) & (g[:, 1:-1] >= g[:, 2:])
    loc &= g >= outer_fraction * g[rows, j][:, None]
    at = loc.copy()
    at[rows, j] = True
    drop = np.zeros_like(loc)
    limb = np.zeros_like(loc)
    if shadow_tol > 0 or limb_tol > 0:
        steps = _step_colours(pr.prof, side, pr.core, at, probe)
        if shadow_tol > 0:
            drop |= _shadow_edges(steps, at.shape, tol=shadow_tol)
        if limb_tol > 0:
            limb = _limb_steps(steps, at.shape, tol=limb_tol)
            drop |= limb
    loc &= ~drop
    # a dropped peak that is the strongest gives way to the strongest other peak
    alt = np.clip(np.argmax(np.where(loc, g, -1.0), 1), 1, L - 2)
    j = np.where(drop[rows, j] & loc.any(1), alt, j)
    only_limb = ~loc.any(1) & limb[rows, j]
    j_out = j
    if outer_fraction > 0:  # the outermost local maximum of >= outer_fraction x the peak
        outward = np.where(loc, side * ts[None, :], -np.inf)
        j_out = np.where(loc.any(1), np.clip(np.argmax(outward, 1), 1, L - 2), j)
    return _refine(pr, g, j), _refine(pr, g, j_out), only_limb


def _chosen_pair(left, right, limb_l: np.ndarray, limb_r: np.ndarray, ww: np.ndarray):
    """Each side's edge: its strongest or its outermost peak (`_side_peaks`), the pair whose
    separation is nearest the expected width ww (N,) px (a dim limb inside the silhouette makes
    the strongest pair too narrow, a cast shadow beside it the outermost pair too wide) ->
    positions tl, tr (N,) px, magnitudes gl, gr (N,), (N,) bool: placed from one side."""
    rows = np.arange(len(ww))
    pairs = [(lp, rp) for lp in left for rp in right]  # the strongest pair first: ties
    pick = np.argmin(np.stack([np.abs(rp[0] - lp[0] - ww) for lp, rp in pairs]), 0)

    def _chosen(side: int, item: int) -> np.ndarray:
        return np.stack([pair[side][item] for pair in pairs])[pick, rows]

    (tl, gl), (tr, gr) = ([_chosen(sd, i) for i in range(2)] for sd in (0, 1))
    # a side that shows only a shaded limb's step (its edge fades into a shadow or a dark
    # table unseen): the edge of the other side and the expected width place the DLO
    one_sided = limb_l ^ limb_r
    tl = np.where(one_sided & limb_l, tr - ww, tl)
    tr = np.where(one_sided & limb_r, tl + ww, tr)
    gl = np.where(one_sided & limb_l, gr, gl)
    gr = np.where(one_sided & limb_r, gl, gr)
    return tl, tr, gl, gr, one_sided


def _accepted(mid, sep, gl, gr, ww, *, min_grad: float, width_tol: float, shift_tol: float):
    """(N,) bool: the edge pairs (midpoints mid, separations sep (N,) px) strong enough, of
    the expected width and near the centreline, and near their neighbours' robust local
    median (+-3 samples); None where fewer than 3 are."""
    ok = (gl >= min_grad) & (gr >= min_grad)
    ok &= (np.abs(sep - ww) <= width_tol * ww + 1.0) & (np.abs(mid) <= shift_tol * ww + 0.5)
    if ok.sum() < 3:
        return None
    ok &= np.abs(mid - local_median(mid, ok, 3)) <= 0.1 * ww + 0.5
    return ok if ok.sum() >= 3 else None


def _width_factor(sep, ww, two: np.ndarray, fade: float, *, max_spread: float) -> float:
    """The median ratio sep / ww of the pairs `two` found on both sides, clipped to
    [0.85, 1.15] and faded in by `fade`; NaN with fewer than max(5, 30 %) of the samples, a
    spread (IQR) wider than max_spread, or no fade."""
    if not (two.sum() >= max(5, 0.3 * len(ww)) and fade > 0):
        return float("nan")
    q25, q50, q75 = np.percentile(sep[two] / ww[two], [25, 50, 75])
    # one DLO has one width: a spread of ratios means some accepted pairs are other edges
    # (shading inside a pale DLO, a neighbour), and their median means nothing
    if q75 - q25 > max_spread:
        return float("nan")
    return 1.0 + fade * (float(np.clip(q50, 0.85, 1.15)) - 1.0)


def _offsets(pr: _Profiles, mid, ok, K: int, *, fade_in_px, smooth_factor: float):
    """The accepted midpoints (N,) px -> (K,) px offsets along the normals of the dense line,
    smoothed over max(smooth_factor x w, 2) px, faded out over stretches without an edge pair
    and in by width (fade_in_px), and (K,) bool: moved."""
    si, ww = pr.si, pr.ww
    arc = np.arange(K, dtype=float)
    off = np.interp(arc, si[ok].astype(float), mid[ok])
    gain = np.clip((ww - fade_in_px[0]) / max(fade_in_px[1] - fade_in_px[0], 1e-9), 0.0, 1.0)
    okd = np.interp(arc, si.astype(float), ok.astype(float))
    gd = np.interp(arc, si.astype(float), gain)
    sig = max(smooth_factor * pr.wm, 2.0)
    rad = int(np.ceil(2.5 * sig))
    k = np.exp(-0.5 * (np.arange(-rad, rad + 1) / sig) ** 2)
    k /= k.sum()
    num = np.convolve(np.pad(off * okd, rad, mode="edge"), k, "valid")
    den = np.convolve(np.pad(okd, rad, mode="edge"), k, "valid")
    # fades out over stretches without an edge pair (they keep the network's position)
    off = np.where(den > 0.2, num / np.maximum(den, 1e-9), 0.0) * np.clip(den / 0.5, 0.0, 1.0) * gd
    return off, (den > 0.2) & (gd > 0)


def _step_colours(
    prof: np.ndarray, side: int, core: np.ndarray, at: np.ndarray, probe: int
) -> tuple[np.ndarray, np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """The colours around the steps `at` (N, L) of the profiles `prof` (N, L, 3) across a DLO
    (side -1 / +1: the left / right edge's side, inwards towards the profile's centre), for
    `_shadow_edges` and `_limb_steps`: the steps' rows n and columns j, and per step
    (chromaticity rgb / sum, brightness sum) of the colour `probe` columns inside it, `probe`
    columns outside it, of the DLO's core (core (N, 3): its colour per profile) and of the
    profile's outer end on the step's side."""
    L = prof.shape[1]
    n, j = np.nonzero(at)
    picks = (
        prof[n, np.clip(j - side * probe, 0, L - 1)],
        prof[n, np.clip(j + side * probe, 0, L - 1)],
        core[n],
        prof[n, 0 if side < 0 else L - 1],
    )
    out = []
    for c in picks:
        total = c.sum(-1)
        out.append((c / np.maximum(total, 1e-6)[:, None], total))
    return n, j, out


def _shadow_edges(steps, shape: tuple[int, int], *, tol: float) -> np.ndarray:
    """(N, L) bool: the steps (`_step_colours` of the profile columns at which they lie) that
    are a cast shadow's edge, not the DLO's.

    A shadow darkens the table it falls on without changing its hue: a step is a shadow's edge
    where the colour `probe` columns inside it has the chromaticity (rgb / sum, L1 within tol)
    of the colour `probe` columns outside it, at 30-93 % of its brightness, and the DLO's own
    colour (the mean of its central 60 %) differs from both by at least 2 tol: a grey DLO on a
    grey table cannot be told from a shadow this way, and nothing is taken for one there."""
    n, j, ((c_in, s_in), (c_out, s_out), (c_dlo, _), _) = steps
    same_hue = np.abs(c_in - c_out).sum(-1) <= tol
    darker = (s_in >= 0.3 * s_out) & (s_in <= 0.93 * s_out) & (s_out >= 30.0)
    # the inside is not the DLO's own colour in shade (a dim limb keeps the DLO's hue)
    not_dlo = (np.abs(c_dlo - c_out).sum(-1) >= 2 * tol) & (np.abs(c_dlo - c_in).sum(-1) >= 2 * tol)
    out = np.zeros(shape, bool)
    out[n, j] = same_hue & darker & not_dlo
    return out


def _limb_steps(steps, shape: tuple[int, int], *, tol: float) -> np.ndarray:
    """(N, L) bool: the steps (`_step_colours` of the profile columns at which they lie) that
    lie inside the DLO, from its lit part down to its own shaded limb: the colour `probe`
    columns outside the step has the DLO's own chromaticity (the mean of its central 60 %;
    rgb / sum, L1 within tol), at 30-85 % of the brightness inside it, and the table beyond the
    DLO (the profile's outer end) differs from the DLO's hue by at least 3 tol (a DLO of the
    table's hue: nothing is taken for a limb). On a dark table or a shadow the limb's own edge
    is often no step at all."""
    n, j, ((c_in, s_in), (c_out, s_out), (c_dlo, _), (c_far, _)) = steps
    dlo_hue = np.abs(c_out - c_dlo).sum(-1) <= tol
    darker = (s_out >= 0.3 * s_in) & (s_out <= 0.85 * s_in) & (s_in >= 30.0)
    table_other = np.abs(c_far - c_dlo).sum(-1) >= 3 * tol
    out = np.zeros(shape, bool)
    out[n, j] = dlo_hue & darker & table_other
    return out
