"""`CnnCorrector`: the column network's centreline correction of one image's lines.

`prepared = corrector.prepare(image)` does the per-image work once (`PreparedImage`);
`corrector.correct(prepared, lines)` corrects every line of the image at once: the passes
(`columns.passes`), the ends extended (`extend.extend`) and located (`ends.locate_ends`),
the silhouette centring and width (`silhouette.silhouette`)."""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from models.corrector import (
    DEFAULT_WEIGHTS,
    ColumnCorrector,
    CorrectorConfig,
    Int8Encoder,
    fold_batchnorm,
    load_corrector,
)
from workers.labeling.spline import label_spline

from . import columns
from .ends import locate_ends
from .extend import _extension_px, extend
from .options import CorrectorOptions
from .polylines import smooth3
from .precision import freeze, set_precision
from .prepared import PreparedImage
from .silhouette import SNAP_FADE_PX, silhouette
from .widths import refine_width

__all__ = ["CnnCorrector", "correct_clicks", "load_default_corrector"]

Line = tuple[np.ndarray, np.ndarray, np.ndarray]  # (centreline (K, 2) px, width (K,), conf (K,))


class CnnCorrector:
    """Centreline corrector around a trained `ColumnCorrector` network (`options`: its
    `CorrectorOptions`). Picklable: a copy travels to each label worker process."""

    def __init__(
        self,
        net: ColumnCorrector,
        *,
        manifest: dict[str, Any] | None = None,
        options: CorrectorOptions | None = None,
    ) -> None:
        """Wrap `net` (BatchNorm folded, channels-last: 1.5x on CPU; its encoder in the
        precision options.dtype asks for: `precision.set_precision`)."""
        self.options = opts = options if options is not None else CorrectorOptions()
        self.manifest = dict(manifest or {})
        self.net = fold_batchnorm(net.eval()).to(memory_format=torch.channels_last)
        self.precision, self.dtype, float_enc = set_precision(self.net, self.manifest, opts.dtype)
        if float_enc is not None:  # (int8 modules do not pickle: `__getstate__`)
            self._float_enc = float_enc
        # The crop window is window_factor x the width (the DLO spans the same crop columns
        # whatever its width, as in training), capped at window_max_px (1024: DLOs up to
        # 128 px wide) instead of training's 192 px, which made wider DLOs fill more of the
        # crop than the network ever saw
        self.config: CorrectorConfig = dataclasses.replace(
            net.config,
            window_max_px=max(float(net.config.window_max_px), float(opts.window_max_px)),
        )
        self._run = freeze(self.net, self.config, self.dtype, opts.frozen)
        self.model_name = str(self.manifest.get("model_name", "dlolab-column-corrector"))
        self.weights_sha256 = str(self.manifest.get("weights_sha256", ""))

    # -- the network on a set of points ------------------------------------------------
    def predict_offsets(
        self,
        image: np.ndarray,
        points_px: np.ndarray,
        tangents: np.ndarray,
        width_px: np.ndarray,
        *,
        pyramid: list[np.ndarray] | None = None,
        logits_out: list | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) px points, (N, 2) tangents, (N,) widths -> signed offsets (N,) px along the
        normal n = (t_y, -t_x) to the DLO's centreline, confidences (N,) in [0, 1]
        (`columns.predict_offsets`)."""
        return columns.predict_offsets(
            self._run,
            self.config,
            self.dtype,
            self.options,
            image,
            points_px=points_px,
            tangents=tangents,
            width_px=width_px,
            pyramid=pyramid,
            logits_out=logits_out,
        )

    # -- one image ---------------------------------------------------------------------
    def prepare(self, image: np.ndarray) -> PreparedImage:
        """(H, W, 3) uint8 RGB image -> its `PreparedImage`, for any number of `correct`
        calls (its pyramid, blur and edge image made once, when first needed)."""
        return PreparedImage(np.asarray(image))

    def correct(
        self,
        prepared: PreparedImage,
        lines: Sequence[tuple[np.ndarray, np.ndarray]],
        *,
        shared_width: bool = False,
    ) -> list[Line]:
        """Every line [(centreline (M, 2) px, width (M,) px)] of one image at once (each pass
        one batch of crops over all of them) -> [(centreline (K, 2) px ~1 px apart, width
        (K,) px, confidence (K,) in [0, 1]: 0 where the input position was kept)], in order.
        shared_width: the widths all come from one camera geometry (projected 3D instances),
        so lines too thin for a silhouette width take the width factor measured on the wide
        ones, and none takes one where fewer than half of the wide ones measured it."""
        states = _checked_lines(lines)
        if not states:
            return []
        opts = self.options
        pyr = prepared.pyramid(self._levels(np.concatenate([w for _, w, _ in states])))
        states = columns.passes(
            self.predict_offsets, prepared, pyr, states, opts=opts, config=self.config
        )
        extended = extend(self.predict_offsets, prepared, pyr, states, opts)
        # how far each end was extended (px of arc): with trim_ends off the ends may be
        # trimmed back by that much at most, never into the lines as given
        reach = [
            _extension_px(s[0], e[0]) if not opts.trim_ends else (np.inf, np.inf)
            for s, e in zip(states, extended, strict=True)
        ]
        located = []
        for (uv, w, conf), max_trim in zip(map(smooth3, extended), reach, strict=True):
            if opts.locate_ends:
                uv, w, conf = locate_ends(
                    prepared,
                    uv,
                    w,
                    conf,
                    end_band=opts.end_band,
                    end_contrast=opts.end_contrast,
                    max_trim=max_trim,
                )
            located.append((uv, w, conf))
        snap = [opts.edge_snap and float(np.max(w)) > SNAP_FADE_PX[0] for _, w, _ in located]
        edges, origin = None, np.zeros(2)  # the edge image near the lines to snap, made once
        if any(snap):
            edges, origin = _edges_near(
                prepared, [ln for ln, s in zip(located, snap, strict=True) if s]
            )
        out, factors = [], []
        for (uv, w, conf), snapped in zip(located, snap, strict=True):
            factor = float("nan")
            if snapped:
                uv, _, factor = silhouette(edges, uv - origin, w)
                uv = uv + origin
            factors.append(factor)
            out.append((uv, w, np.clip(conf, 0.0, 1.0)))
        return _with_widths(out, factors, shared_width) if opts.snap_width else out

    def _levels(self, width_px: np.ndarray) -> int:
        """The pyramid levels the crops of the widest window need."""
        wmax = float(self.config.window_px(float(np.max(width_px))))
        return int(np.ceil(np.log2(max(wmax / self.config.crop_size / 1.5, 1.0)))) + 1

    def __call__(self, image: np.ndarray, centreline_px: np.ndarray, width_px: np.ndarray) -> Line:
        """One line of one image: `correct(prepare(image), [(centreline_px, width_px)])[0]`."""
        return self.correct(self.prepare(image), [(centreline_px, width_px)])[0]

    def correct_many(
        self,
        image: np.ndarray,
        lines: Sequence[tuple[np.ndarray, np.ndarray]],
        *,
        shared_width: bool = False,
    ) -> list[Line]:
        """`correct(prepare(image), lines, shared_width=...)`: for one call on an image."""
        return self.correct(self.prepare(image), lines, shared_width=shared_width)

    def refine_width(self, image: np.ndarray, centreline_px, width_px, **kw) -> np.ndarray:
        """Per-point widths (K,) px measured from the image (`widths.refine_width`)."""
        return refine_width(image, centreline_px, width_px, **kw)

    # -- variants ----------------------------------------------------------------------
    def with_options(self, **changes: Any) -> CnnCorrector:
        """The same network (shared, not copied) with some options replaced (those used only
        when the corrector is made, dtype, frozen and window_max_px, keep their effect)."""
        out = copy.copy(self)
        out.options = self.options.replace(**changes)
        return out

    def limited(
        self,
        *,
        max_offset_factor: float,
        max_offset_px: float,
        extend_max_factor: float = float("inf"),
        trim_ends: bool | None = None,
    ) -> CnnCorrector:
        """The same network with tighter offset limits per pass (a polish from a geometry that
        is already within a pixel or two: a larger move is the network wandering off a
        low-contrast DLO, not the DLO), and ends extended by at most extend_max_factor x the
        DLO width (from ends the views agree on, a long extension is the line running on
        along something DLO-like beyond its end); trim_ends False: the ends located in the
        image may trim back an extension but never the lines as given."""
        o = self.options
        return self.with_options(
            max_offset_factor=min(o.max_offset_factor, max_offset_factor),
            max_offset_px=min(o.max_offset_px, max_offset_px),
            extend_max_factor=min(o.extend_max_factor, extend_max_factor),
            trim_ends=o.trim_ends if trim_ends is None else bool(trim_ends),
        )

    def single_pass(self) -> CnnCorrector:
        """The same network for lines that already start within a pixel or two of their DLO (a
        later refinement round, the polish): one pass, its samples every single_step_factor x
        the width, instead of a coarse pass and a fine one (as good, for ~30 % fewer crops);
        its ends extend in steps of later_step_factor x the width
        (measurements: docs/MEASUREMENTS.md)."""
        o = self.options
        return self.with_options(
            iterations=1, step_factor=o.single_step_factor, extend_step_factor=o.later_step_factor
        )

    # -- pickling ----------------------------------------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        """Picklable (a copy for a worker process, `workers.labeling.processes`): everything
        but the frozen trace (made again on unpickling); an int8 encoder travels as its float
        encoder."""
        state = dict(self.__dict__)
        state.pop("_run", None)
        if "_float_enc" in state:  # the float encoder travels; its int8 copy is made again
            state["net"] = copy.copy(self.net)
            state["net"]._modules = dict(self.net._modules, enc=self._float_enc)
        return state

    def __copy__(self) -> CnnCorrector:
        """A shallow copy sharing the network and its frozen trace (`with_options`; not the
        pickling path, which traces the network again)."""
        out = self.__class__.__new__(self.__class__)
        out.__dict__.update(self.__dict__)
        return out

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        if "_float_enc" in state:
            self.net.enc = Int8Encoder(self._float_enc, self.manifest["int8"])
        self._run = freeze(self.net, self.config, self.dtype, self.options.frozen)


def _checked_lines(lines: Sequence[tuple[np.ndarray, np.ndarray]]) -> list[Line]:
    """[(centreline (M, 2) px, width (M,) or scalar px)] -> [(uv, w (M,), zeros (M,))];
    raises ValueError naming the first line that is not finite (M >= 2) or not positive."""
    states = []
    for k, (centreline_px, width_px) in enumerate(lines):
        name = "centreline_px" if len(lines) == 1 else f"lines[{k}].centreline_px"
        uv = np.asarray(centreline_px, float)
        if uv.ndim != 2 or uv.shape[1] != 2 or len(uv) < 2 or not np.isfinite(uv).all():
            raise ValueError(f"{name}: expected (M, 2) finite px with M >= 2")
        w = np.broadcast_to(np.asarray(width_px, float), (len(uv),)).copy()
        if not np.isfinite(w).all() or (w <= 0).any():
            wname = "width_px" if len(lines) == 1 else f"lines[{k}].width_px"
            raise ValueError(f"{wname}: expected (M,) positive px")
        states.append((uv, w, np.zeros(len(uv))))
    return states


def _edges_near(prepared: PreparedImage, lines: list[Line]) -> tuple[np.ndarray, np.ndarray]:
    """The edge image (crop, origin (x0, y0) px) over every line's reach
    (`PreparedImage.edges_near`): the silhouette's profiles span half a width +
    max(search x w, 1.5 px) + 2 dt (0.25 px) beyond a line and 1.5 px along it (search 0.2);
    a width + 8 px covers them and the bilinear taps with room to spare."""
    wmax = max(float(np.max(w)) for _, w, _ in lines)
    return prepared.edges_near(np.concatenate([uv for uv, _, _ in lines]), wmax + 8.0)


def _with_widths(out: list[Line], factors: list[float], shared_width: bool) -> list[Line]:
    """The lines' widths x their silhouette width factors (NaN: not measured). shared_width:
    lines whose widths come from one camera geometry share its depth error, so DLOs too thin
    to measure take the median factor of the wide ones that measured one; where fewer than
    half of the wide ones did, those that did are as likely misled, and no line takes one."""
    full = [
        np.isfinite(f) and float(np.median(w)) >= SNAP_FADE_PX[1]
        for (_, w, _), f in zip(out, factors, strict=True)
    ]
    wide = sum(float(np.median(w)) >= SNAP_FADE_PX[1] for _, w, _ in out)
    if shared_width and 2 * sum(full) < wide:
        return out
    shared = (
        float(np.median([f for f, ok in zip(factors, full, strict=True) if ok]))
        if shared_width and any(full)
        else float("nan")
    )
    for i, ((uv, w, conf), f, ok) in enumerate(zip(out, factors, full, strict=True)):
        use = f if ok or not np.isfinite(shared) else shared
        if np.isfinite(use):
            out[i] = (uv, w * use, conf)
    return out


def load_default_corrector(
    path: str | None = None, *, options: CorrectorOptions | None = None
) -> CnnCorrector:
    """CnnCorrector with the shipped weights (models/weights/corrector.pt) or those at `path`."""
    net, man = load_corrector(path or DEFAULT_WEIGHTS)
    return CnnCorrector(net, manifest=man, options=options)


def correct_clicks(
    corrector: Callable[..., Line],
    image: np.ndarray | PreparedImage,
    clicks_px: np.ndarray,
    width_px: float,
    *,
    smooth: Callable[[np.ndarray], np.ndarray] | None = None,
) -> Line:
    """2D interactive case: clicked points (M, 2) px + one width (px) -> the labelling spline
    through the clicks (`workers.labeling.spline.label_spline`, as the correct route and the
    label job draw them; or `smooth`), then the corrector's call (image a `PreparedImage`, for
    several calls on one image: `corrector.correct` of it)."""
    clicks = np.asarray(clicks_px, float)
    if clicks.ndim != 2 or clicks.shape[1] != 2 or len(clicks) < 2:
        raise ValueError("clicks_px: expected (M, 2) px with M >= 2")
    if not np.isfinite(width_px) or width_px <= 0:
        raise ValueError("width_px: expected a positive number")
    dense = smooth(clicks) if smooth is not None else label_spline(clicks, spacing_px=1.0)
    width = np.full(len(dense), float(width_px))
    if isinstance(image, PreparedImage):
        return corrector.correct(image, [(dense, width)])[0]
    return corrector(image, dense, width)
