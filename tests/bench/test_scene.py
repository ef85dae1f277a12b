"""`bench.scene` keeps working: the scene of a small project built straight from rows (figures
not asserted: the machine's other work moves them)."""


def test_scene_bench_builds_one_frustum_per_image():
    from bench.scene import bench

    out = bench(n_images=12, n_instances=2, repeats=2)
    assert out["frustums"] == 12 and out["masks"] == 24
    for key in ("project_scene", "project_scene_version", "project_scene_gc_frozen"):
        assert out[key]["p50_ms"] > 0 and out[key]["max_ms"] >= out[key]["p50_ms"]
