"""bench.planning_learning at its smallest: it runs and reports every variant's figures."""

from bench.planning_learning import VARIANTS, bench


def test_planning_learning_bench_reports_each_variant():
    out = bench(n_ropes=1, targets="U", steps=2, explore=1)
    assert set(out["variants"]) == set(VARIANTS) and len(out["ropes"]) == 1
    for name, v in out["variants"].items():
        assert (
            v["mean_final_error_mm"] > 0 and v["worst_final_error_mm"] >= v["mean_final_error_mm"]
        )
        assert len(v["mean_error_per_step_mm"]) == 3
        if name.startswith("learning"):
            assert set(v["ratio_rel_error"]) == {"after_1", "after_2"}
    assert "learning_vs_mid_mean_final" in out
