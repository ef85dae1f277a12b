"""CNN-based centreline correction of projected / clicked DLO keypoints (DLO-WSL sec. 2.4).

`corrector.correct(corrector.prepare(image), lines) -> [(centreline_px, width_px, confidence)]`
(`corrector(image, centreline_px, width_px)`: one line): densify the (spline) centreline, cut
tangent-aligned crops around every sample point (`crops`; the DLO runs vertically in the
crop), let the column network predict where the centreline crosses the centre row, move every
point along its normal by that offset (low-confidence / inconsistent points keep their
position), iterate (`columns`), smooth + resample, extend both ends while the network stays
confident (`extend`), locate the ends (`ends`) and centre wide DLOs on their silhouette
(`silhouette`). Lines corrected together keep to their own DLOs (`exclusive`). Options:
`CorrectorOptions`; precision and the frozen trace: `precision`.
"""

from .corrector import CnnCorrector, correct_clicks, load_default_corrector
from .crops import crops_to_tensor, extract_crops, image_pyramid
from .options import CorrectorOptions
from .polylines import polyline_tangents, resample_polyline, smooth_resample
from .precision import shipped_precision
from .prepared import PreparedImage
from .silhouette import SNAP_FADE_PX, SilhouetteOptions, silhouette, snap_to_edges

__all__ = [
    "SNAP_FADE_PX",
    "CnnCorrector",
    "CorrectorOptions",
    "PreparedImage",
    "SilhouetteOptions",
    "correct_clicks",
    "crops_to_tensor",
    "extract_crops",
    "image_pyramid",
    "load_default_corrector",
    "polyline_tangents",
    "resample_polyline",
    "shipped_precision",
    "silhouette",
    "smooth_resample",
    "snap_to_edges",
]
