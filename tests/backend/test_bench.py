"""`make bench` sections that run the real app: they must keep working (figures not asserted)."""

from backend.bench import bench_correct_request


def test_correct_request_bench_measures_every_dlo_and_the_whole_image():
    out = bench_correct_request(repeats=1)
    assert out["dlos"] == 3
    for key in ("first_request_ms", "one_dlo_ms_p50", "one_dlo_ms_max", "image_annotations_ms_p50"):
        assert out[key] > 0
    # shipped weights: the corrected clicks land on the DLOs, the spline through them does not
    assert out["mean_iou_cnn"] > out["mean_iou_spline"] + 0.2, out
