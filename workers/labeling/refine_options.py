"""Options of the multi-view refinement (`multiview.refine_instances`) and of the polish that
draws the refined masks (`views.refined_view_masks`), as frozen dataclasses: override with
`dataclasses.replace(RefineOptions(), table_z=0.0)`."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class PolishOptions:
    """The last CNN pass of a view from the refined geometry (`views.refined_view_masks`)."""

    # a polished mask whose IoU with the refined tube is below this keeps the tube (CNN failed)
    min_agreement: float = 0.6
    # the polish moves a sample by at most this x the DLO width (beyond: the CNN wandering off)
    max_offset_factor: float = 0.4
    # and extends an end by at most this x the width (the refined ends are where views agree)
    max_extension_factor: float = 1.5
    # whether the polish may trim the refined ends (it may always trim its own extension back)
    trim_ends: bool = False
    # a view the refinement's CNN did not see is re-posed when that moves it by more (px, p90)
    repose_px: float = 1.0


@dataclass(frozen=True)
class RefineOptions:
    """Every option of `multiview.refine_instances`, grouped by stage; defaults are the
    shipped ones. Invalid combinations raise ValueError on construction."""

    # --- observations and matching (every stage)
    # corrected 2D points below this confidence are not used
    min_confidence: float = 0.5
    # m, spacing of the dense samples of each instance (and of the refined centrelines)
    sample_spacing_m: float = 0.0025
    # px, the Cauchy scale the robust loss shrinks to
    scale_px: float = 1.5
    # px, match gate of the rigid stage (projected sample -> nearest corrected point)
    gate_px: float = 40.0
    # px, the per-point and per-view stages' gate: min(gate_px, point_gate_px)
    point_gate_px: float = 15.0
    # fewer matches than this: fall back (rigid stage), stop (per-point), keep the pose (views)
    min_matches: int = 40
    # m, robot-frame table height (None: no table prior); a DLO lies on it, never below
    table_z: float | None = None
    # m, std of the table prior on each sample's height above the table
    table_sigma_m: float = 0.001

    # --- (a) rigid corrections: G of the instances (robot frame), D of the camera (hand-eye)
    # also estimate D, the camera-frame correction common to all views (else G only)
    estimate_camera: bool = True
    # IRLS iterations of the rigid fit (its Cauchy scale goes 10 px -> scale_px)
    rigid_iterations: int = 10
    # m, samples of the rigid stage are this far apart (a subset of the dense samples)
    rigid_sample_spacing_m: float = 0.005
    # deg / m, gaussian prior on G (zero: the tracker calibration as believed)
    instance_sigma_deg: float = 2.0
    instance_sigma_m: float = 0.01
    # deg / m, gaussian prior on the whole D (zero: the hand-eye calibration as believed)
    camera_sigma_deg: float = 1.0
    camera_sigma_m: float = 0.003
    # m, G and D together moving some point further (in some camera) is implausible: fall back
    max_translation_m: float = 0.10
    # a view whose median residual exceeds this x the views' median is a failed correction
    view_outlier_factor: float = 3.0

    # --- (b) per-point offsets: a smooth bounded offset field along each instance
    # off: the output is the rigidly corrected input (no offsets, no view poses)
    refine_points: bool = True
    # m, the offset field's nodes are this far apart along each instance (linear in between)
    node_spacing_m: float = 0.005
    # m, each refined sample moves at most this far from the rigidly corrected one
    max_offset_m: float = 0.02
    # IRLS iterations of the per-point fit
    point_iterations: int = 5
    # m, std of each node's offset (prior towards the rigidly corrected instance)
    offset_sigma_m: float = 0.006
    # m, std of the offsets' second differences at the nodes (the field is smooth)
    smooth_sigma_m: float = 0.0006
    # m, std of the refined curve's own second differences (None: no bending prior); bridges
    # stretches no view observes (a 25 mm bend radius is 1 mm at 5 mm nodes)
    bend_sigma_m: float | None = 0.00025
    # px, an instance end's projection matches a seen DLO end within this
    end_gate_px: float = 25.0
    # weight of an end match relative to a curve match
    end_weight: float = 20.0

    # --- (c) per-view pose corrections E_v (each reported flange pose's own error)
    # estimate each view's own small rigid correction (needs refine_points)
    estimate_views: bool = True
    # deg / m, gaussian prior on each E_v (zero: the pose as reported)
    view_sigma_deg: float = 0.1
    view_sigma_m: float = 0.001
    # iterations of the short per-point fit whose curves the E_v are fitted against
    view_point_iterations: int = 2

    # --- the polish of the refined masks (`views.refined_view_masks`; not refine_instances)
    polish: PolishOptions = field(default_factory=PolishOptions)

    def __post_init__(self) -> None:
        if self.bend_sigma_m is not None and not self.bend_sigma_m > 0:
            raise ValueError("bend_sigma_m: must be > 0 or None")
        if not (self.view_sigma_deg > 0 and self.view_sigma_m > 0):
            raise ValueError("view_sigma_deg, view_sigma_m: must be > 0")
        if self.view_point_iterations < 1:
            raise ValueError("view_point_iterations: must be >= 1")
        if not 0 < self.sample_spacing_m <= self.node_spacing_m:
            raise ValueError("sample_spacing_m: must be in (0, node_spacing_m]")

    @property
    def fine_gate_px(self) -> float:
        """px, the match gate of the per-point and per-view stages."""
        return min(self.gate_px, self.point_gate_px)


DEFAULT_REFINE = RefineOptions()  # (the defaults, for parameter defaults)
DEFAULT_POLISH = PolishOptions()
