"""`bench.label_fanout` keeps working: one worker process against two on one queue (figures
not asserted: the machine's other work moves them)."""

import pytest

pytestmark = pytest.mark.usefixtures("shipped_weights")


def test_label_fanout_bench_runs_one_and_two_workers_to_the_same_masks():
    from bench.label_fanout import bench_label_fanout

    out = bench_label_fanout(n_views=8, image_size=(320, 180), chunk_images=2, timeout_s=300)
    for key in ("workers_1", "workers_2"):
        run = out[key]
        assert run["status"] == "succeeded", run
        assert run["wall_s"] > 0 and run["chunks"] >= 4  # the polish in 4 chunks, at least
        assert sum(run["chunks_by_worker"]) == run["chunks"] and len(run["wall_s_runs"]) == 2
    assert len(out["workers_1"]["chunks_by_worker"]) == 1
    assert out["masks"] > 0 and out["masks_identical"] is True
    assert out["speedup"] > 0
