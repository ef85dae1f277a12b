import numpy as np
import pytest

from workers.labeling.geometry import (
    Intrinsics,
    as_transform,
    invert_transform,
    make_transform,
    rotation_angle_deg,
    rotvec_to_matrix,
)


def test_as_transform_accepts_rigid_and_rejects_bad():
    T = make_transform(rotvec_to_matrix([0.1, -0.2, 0.3]), [1, 2, 3])
    assert np.allclose(as_transform(T.tolist(), name="T_x"), T)
    with pytest.raises(ValueError, match="T_x"):
        as_transform(np.eye(3), name="T_x")
    bad = T.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="T_bad"):
        as_transform(bad, name="T_bad")
    scaled = T.copy()
    scaled[:3, :3] *= 1.01
    with pytest.raises(ValueError, match="orthonormal"):
        as_transform(scaled, name="T")
    refl = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="determinant"):
        as_transform(refl, name="T")
    with pytest.raises(ValueError, match="T_s"):
        as_transform("abc", name="T_s")
    # within tolerance is fine
    near = T.copy()
    near[0, 0] += 5e-5
    as_transform(near, name="T")


def test_invert_transform_round_trip():
    T = make_transform(rotvec_to_matrix([0.4, 0.1, -1.0]), [0.3, -0.2, 0.9])
    assert np.allclose(invert_transform(T) @ T, np.eye(4))
    assert np.allclose(invert_transform(T), np.linalg.inv(T))


def test_rotvec_known_value():
    R = rotvec_to_matrix([0, 0, np.pi / 2])
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0])
    assert rotation_angle_deg(R) == pytest.approx(90)


def test_intrinsics_dict_round_trip_and_K():
    d = {
        "width": 640,
        "height": 480,
        "fx": 525.0,
        "fy": 520.0,
        "cx": 320.0,
        "cy": 240.0,
        "dist": [0.1, -0.01, 0.001, 0.002, 0.0],
    }
    intr = Intrinsics.from_dict(d)
    assert intr.to_dict() == d
    assert np.allclose(intr.K, [[525, 0, 320], [0, 520, 240], [0, 0, 1]])
    assert intr.dist.shape == (5,) and intr.dist[0] == 0.1
    d2 = dict(d)
    d2.pop("dist")
    assert np.all(Intrinsics.from_dict(d2).dist == 0)
    assert hash(intr) == hash(Intrinsics.from_dict(d))


@pytest.mark.parametrize(
    "field,value",
    [
        ("fx", 0.0),
        ("fy", -1.0),
        ("width", 0),
        ("height", -5),
        ("cx", float("nan")),
        ("dist", [0, 0, 0]),
        ("fx", float("inf")),
        ("width", "a"),
    ],
)
def test_intrinsics_validation_names_field(field, value):
    d = {"width": 640, "height": 480, "fx": 525.0, "fy": 525.0, "cx": 320.0, "cy": 240.0}
    d[field] = value
    with pytest.raises(ValueError, match=field):
        Intrinsics.from_dict(d)


def test_intrinsics_missing_field():
    with pytest.raises(ValueError, match="cy"):
        Intrinsics.from_dict({"width": 1, "height": 1, "fx": 1, "fy": 1, "cx": 0})
