"""bench.segmenter: the mBEST click labels follow each DLO, and the scoring matches instances
(the section itself trains four models: minutes, not run here)."""

from __future__ import annotations

import numpy as np

from bench.segmenter import click_labels, score
from models.segmenter import InstancePrediction


class _Identity:
    """A corrector that leaves the labelling spline where the clicks put it."""

    def prepare(self, rgb: np.ndarray) -> np.ndarray:
        return rgb

    def __call__(self, image, uv, width):
        return uv, width, {}


def _bar(y0: int) -> np.ndarray:
    m = np.zeros((120, 200), bool)
    m[y0 : y0 + 9, 10:190] = True
    return m


def test_click_labels_lie_on_each_dlo_shifted_by_the_clicks():
    masks = [_bar(30), _bar(80)]
    got, _ = click_labels(
        np.zeros((120, 200, 3), np.uint8), masks, _Identity(), np.random.default_rng(0)
    )
    assert len(got) == 2
    for g, m, other in zip(got, masks, masks[::-1], strict=True):
        iou = (g & m).sum() / (g | m).sum()
        assert 0.2 < iou < 0.8  # 4 px off a 9 px band, uncorrected
        assert not (g & other).any()


class _Fixed:
    def __init__(self, out):
        self.out = out

    def __call__(self, rgb):
        return self.out


def test_score_is_the_mean_over_true_instances():
    a, b = _bar(30), _bar(80)
    rgb = np.zeros((120, 200, 3), np.uint8)
    assert score(_Fixed([InstancePrediction(a, 1.0)]), [(rgb, [a, b])]) == 0.5
    assert (
        score(_Fixed([InstancePrediction(b, 1.0), InstancePrediction(a, 1.0)]), [(rgb, [a, b])])
        == 1.0
    )
