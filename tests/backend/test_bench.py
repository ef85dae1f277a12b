"""`make bench` sections that run the real app: they must keep working (figures not asserted)."""

from backend.bench import bench_correct_request


def test_correct_request_bench_measures_every_dlo_and_the_whole_image():
    out = bench_correct_request(repeats=1)
    assert out["dlos"] == 3
    for key in ("first_request_ms", "one_dlo_ms_p50", "one_dlo_ms_max", "image_annotations_ms_p50"):
        assert out[key] > 0
    # shipped weights: the corrected clicks land on the DLOs, the spline through them does not
    assert out["mean_iou_cnn"] > out["mean_iou_spline"] + 0.2, out


def test_label_job_bench_reports_the_median_of_its_runs():
    from backend.bench import bench_label_job

    out = bench_label_job(n_views=2, variants=(("none", False, 0, False),), repeats=3)
    v = out["none"]
    assert v["status"] == "succeeded" and len(v["images_per_s_runs"]) == 3
    assert v["images_per_s"] == sorted(v["images_per_s_runs"])[1]
    assert v["mean_iou"] > 0 and v["mean_iou_runs_differ"] is False
