"""The corrector's options (`CorrectorOptions`), in units of the DLO width (factor) or px."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass(frozen=True)
class CorrectorOptions:
    """Every option of a `CnnCorrector`; `replace(**changes)` gives a copy with some changed.

    later_step_factor / single_step_factor / extend_step_factor None: taken from the option
    they default to (step_factor, later_step_factor, step_factor) when the options are made."""

    # sample spacing of the first (coarse) pass, x the median width
    step_factor: float = 1.5
    # sample spacing of the later passes, which start close to the DLO (None: step_factor)
    later_step_factor: float | None = 0.7
    # sample spacing of a `single_pass()` corrector (None: later_step_factor)
    single_step_factor: float | None = 1.0
    # the ends' extension steps, x the end's width (None: step_factor)
    extend_step_factor: float | None = None
    # no sample spacing below this, px
    min_step_px: float = 2.0
    # correction passes (each one batch of crops over every line of the image)
    iterations: int = 2
    # detections below this confidence keep the line's position
    min_confidence: float = 0.35
    # detections farther than this x the width (or max_offset_px) are rejected
    max_offset_factor: float = 1.5
    max_offset_px: float = 12.0
    # detections farther than this x the width from their neighbours' median are rejected
    neighbour_tol_factor: float = 0.5
    # the ends extend by at most this many px, and at most extend_max_factor x the width
    extend_max_px: float = 50.0
    extend_max_factor: float = float("inf")
    # an extension step needs at least this confidence
    extend_min_confidence: float = 0.6
    # gaussian smoothing of the offsets along the arc, x the sample spacing
    smooth_sigma_factor: float = 1.0
    # crops per network call
    batch_size: int = 64
    # average each crop's logits with its mirror image's (cancels a left/right bias)
    flip_tta: bool = False
    # an extension stops where the colour leaves the DLO's by more than this (RGB distance)
    colour_tol: float = 30.0
    # move the ends to where the DLO's colour ends along its axis (`ends.locate_ends`)
    locate_ends: bool = True
    # the least contrast (RGB distance) at which an end is located
    end_contrast: float = 25.0
    # the ends are also sought this fraction of the width to either side of the axis (0: off)
    end_band: float = 0.25
    # end with the silhouette centring (`silhouette.silhouette`)
    edge_snap: bool = True
    # the network encoder's precision: "float32", "bfloat16", "int8" or "auto"
    dtype: str = "auto"
    # also take the width of DLOs wider than ~7 px from their silhouette (the given width
    # comes from the calibrated geometry, whose depth can be off by a few %)
    snap_width: bool = True
    # runs of rejected samples within max(bridge_factor x width, 40) px are bridged (0: off)
    bridge_factor: float = 6.0
    # run the network as a frozen TorchScript trace of itself (same outputs, faster)
    frozen: bool = True
    # lines of one image keep off their neighbours of another colour (`exclusive`)
    exclusive: bool = True
    # the largest crop window, px (the network's own cap where that is larger)
    window_max_px: float = 1024.0
    # `locate_ends` may trim the lines as given (off in a polish: `CnnCorrector.limited`)
    trim_ends: bool = True

    def __post_init__(self) -> None:
        if not 0.0 <= self.end_band < 0.5:
            raise ValueError(f"end_band: expected 0 <= end_band < 0.5, got {self.end_band}")
        later = self.step_factor if self.later_step_factor is None else self.later_step_factor
        single = later if self.single_step_factor is None else self.single_step_factor
        extend = self.step_factor if self.extend_step_factor is None else self.extend_step_factor
        object.__setattr__(self, "later_step_factor", later)
        object.__setattr__(self, "single_step_factor", single)
        object.__setattr__(self, "extend_step_factor", extend)

    def replace(self, **changes) -> CorrectorOptions:
        """A copy with `changes` (field names as keywords)."""
        return dataclasses.replace(self, **changes)
