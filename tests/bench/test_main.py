"""`make bench` sections that run the real app: they must keep working (figures not asserted)."""

from bench.label_job import bench_correct_request


def test_correct_request_bench_measures_every_dlo_and_the_whole_image():
    out = bench_correct_request(repeats=1)
    assert out["dlos"] == 3
    for key in ("first_request_ms", "one_dlo_ms_p50", "one_dlo_ms_max", "image_annotations_ms_p50"):
        assert out[key] > 0
    # shipped weights: the corrected clicks land on the DLOs, the spline through them does not
    assert out["mean_iou_cnn"] > out["mean_iou_spline"] + 0.2, out


def test_label_job_bench_reports_the_median_of_its_runs():
    from bench.label_job import bench_label_job

    out = bench_label_job(n_views=2, variants=(("none", False, 0, False),), repeats=3)
    v = out["none"]
    assert v["status"] == "succeeded" and len(v["images_per_s_runs"]) == 3
    assert v["images_per_s"] == sorted(v["images_per_s_runs"])[1]
    assert v["mean_iou"] > 0 and v["mean_iou_runs_differ"] is False


def test_bench_output_names_the_machine_it_ran_on(tmp_path, capsys, monkeypatch):
    import json

    import bench.run as bench
    from workers.labeling.correction import load_default_corrector

    # (the real sections take minutes: one stand-in section, and one that fails)
    def broken():
        raise RuntimeError("no data")

    monkeypatch.setattr(
        bench, "_sections", lambda: {"quick": lambda: {"figure": 1.0}, "broken": broken}
    )
    out = tmp_path / "bench.json"
    assert bench.main(["--only", "quick,broken", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    m = doc["machine"]
    assert m["cpu"] and m["cores"] >= 1 and m["torch"].startswith("2.13.0")
    assert set(m["isa"]) <= {
        "avx2",
        "avx512f",
        "avx512_vnni",
        "avx_vnni",
        "avx512_bf16",
        "amx_bf16",
    }
    # the precision the sections' corrector runs in (DLOLAB_CORRECTOR_DTYPE, auto)
    assert m["corrector_dtype"] == load_default_corrector().precision
    monkeypatch.setenv("DLOLAB_CORRECTOR_DTYPE", "float32")
    assert bench.machine()["corrector_dtype"] == bench._corrector_dtype() == "float32"
    # and the planning network's (DLOLAB_DYNAMICS_DTYPE, auto)
    assert m["dynamics_dtype"] in {"float32", "bfloat16", "int8"}
    monkeypatch.setenv("DLOLAB_DYNAMICS_DTYPE", "int8")
    assert bench.machine()["dynamics_dtype"] == bench._dynamics_dtype() == "int8"
    # an instruction-set limit set for the run (an AVX2-only CPU's kernels on a newer one)
    for name in bench.ISA_LIMITS:
        monkeypatch.delenv(name, raising=False)
    assert m["aten_capability"] in {"DEFAULT", "AVX2", "AVX512", "ZVECTOR", "VSX", "SVE256"}
    assert bench.machine()["isa_limits"] == {}
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    assert bench.machine()["isa_limits"] == {"ONEDNN_MAX_CPU_ISA": "AVX2"}
    # a failing section is reported; the others still run
    assert doc["quick"]["figure"] == 1.0 and "RuntimeError: no data" in doc["broken"]["error"]
    assert json.loads(capsys.readouterr().out) == doc


def test_bench_rejects_an_unknown_section(capsys):
    import pytest

    from bench.run import main

    with pytest.raises(SystemExit) as exc:
        main(["--only", "label_job,labelling"])
    assert exc.value.code == 2
    assert "unknown section(s) labelling" in capsys.readouterr().err
