import copy

import numpy as np
import pytest

from workers.labeling.coco import (
    coco_annotation,
    decode_rle,
    encode_rle,
    rle_area,
    rle_bbox,
    validate_coco,
)


def _mask():
    m = np.zeros((30, 40), bool)
    m[5:10, 7:20] = True
    m[20, 30] = True
    return m


def test_rle_round_trip_and_values():
    m = _mask()
    rle = encode_rle(m)
    assert rle["size"] == [30, 40] and isinstance(rle["counts"], str)
    assert np.array_equal(decode_rle(rle), m)
    assert rle_area(rle) == 5 * 13 + 1
    assert rle_bbox(rle) == [7.0, 5.0, 24.0, 16.0]
    assert rle_area(encode_rle(np.zeros((3, 3), bool))) == 0


def _dataset():
    m = _mask()
    return {
        "images": [
            {"id": 3, "file_name": "a.png", "width": 40, "height": 30},
            {"id": 4, "file_name": "b.png", "width": 40, "height": 30},
        ],
        "categories": [{"id": 1, "name": "cable"}],
        "annotations": [
            coco_annotation(1, 3, 1, m, dlolab_source="instance", dlolab_instance_id=9),
            coco_annotation(2, 3, 1, ~m),
        ],
    }


def test_validate_ok():
    validate_coco(_dataset())


@pytest.mark.parametrize(
    "mutate,msg",
    [
        (lambda d: d["images"].append(dict(d["images"][0])), "duplicate"),
        (lambda d: d["annotations"][1].update(id=1), "duplicate"),
        (lambda d: d["annotations"][0].update(image_id=99), "image_id"),
        (lambda d: d["annotations"][0].update(category_id=2), "category_id"),
        (lambda d: d["annotations"][0].update(area=3), "area"),
        (lambda d: d["annotations"][0].update(bbox=[0, 0, 1, 1]), "bbox"),
        (lambda d: d["annotations"][0].update(iscrowd=1), "iscrowd"),
        (lambda d: d["images"][0].update(width=41), "size"),
        (lambda d: d["categories"].append({"id": 1, "name": "x"}), "duplicate"),
    ],
)
def test_validate_errors(mutate, msg):
    d = copy.deepcopy(_dataset())
    mutate(d)
    with pytest.raises(ValueError, match=msg):
        validate_coco(d)
