"""workers.planning.observe: colour-key segmentation of photos and the one-DLO checks."""

from __future__ import annotations

import numpy as np
import pytest

from tests.backend.test_planning_observations import INTR, T, render_mask
from workers.planning.observe import BadObservation, colour_mask, key_separation, see_mask

S = np.linspace(0, 1, 16)
SHAPE = np.stack([0.3 + 0.28 * S, 0.04 * np.sin(2 * np.pi * S)], 1)


def photo(dlo, table, light, rng) -> tuple[np.ndarray, np.ndarray]:
    truth = render_mask(SHAPE) > 0
    shadow = render_mask(SHAPE + [0.004, -0.004], thickness=14) > 0
    img = np.empty((480, 640, 3))
    img[:] = table
    img[shadow] *= 0.7
    img[truth] = dlo
    img = img * np.linspace(*light, 640)[None, :, None] + rng.normal(0, 6, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8), truth


@pytest.mark.parametrize(
    ("dlo", "table", "key_dlo", "key_table", "light"),
    [
        ((200, 40, 30), (170, 140, 100), (200, 40, 30), (170, 140, 100), (0.8, 1.1)),
        ((200, 40, 30), (170, 140, 100), (255, 0, 0), (200, 160, 120), (0.8, 1.1)),  # rough
        ((25, 25, 25), (200, 200, 200), (0, 0, 0), (255, 255, 255), (0.6, 1.2)),
        ((30, 60, 200), (60, 140, 60), (0, 0, 255), (0, 128, 0), (0.7, 1.1)),
        ((240, 240, 240), (90, 90, 90), (255, 255, 255), (90, 90, 90), (0.7, 1.1)),
        ((230, 200, 40), (200, 190, 170), (230, 200, 40), (200, 190, 170), (0.7, 1.2)),
    ],
)
def test_colour_mask_finds_the_dlo_under_uneven_light(dlo, table, key_dlo, key_table, light):
    img, truth = photo(dlo, table, light, np.random.default_rng(0))
    m = colour_mask(img, key_dlo, key_table)
    assert (m & truth).sum() / (m | truth).sum() > 0.85


def test_colour_mask_of_an_empty_table_is_empty():
    rng = np.random.default_rng(1)
    img = np.full((480, 640, 3), (170, 140, 100)) * np.linspace(0.5, 1.1, 640)[None, :, None]
    img = np.clip(img + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8)
    assert colour_mask(img, (200, 40, 30), (170, 140, 100)).sum() == 0
    assert key_separation((200, 40, 30), (170, 140, 100)) > 10
    with pytest.raises(ValueError, match="colour_key"):
        colour_mask(img, (1, 2, 3), (1, 2, 3))


def test_see_mask_names_the_problem():
    kw = dict(intrinsics=INTR, T_robot_camera=T, table_z=0.0, previous=None, length=0.3)
    straight = np.stack([np.linspace(0.3, 0.6, 16), np.zeros(16)], 1)
    seen = see_mask(render_mask(straight) > 0, **kw)
    assert seen.length == pytest.approx(0.3, rel=0.05) and seen.n_dlos == 1
    for problem, mask in (
        ("no DLO", np.zeros((480, 640), bool)),
        ("several DLOs", render_mask(straight + [0, 0.08], straight - [0, 0.08]) > 0),
        ("length", render_mask(straight * [0.5, 1] + [0.2, 0]) > 0),
    ):
        with pytest.raises(BadObservation) as e:
            see_mask(mask, **kw)
        assert e.value.problem == problem
