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
    assert out["target_relaxed_mm"]["worst"] >= out["target_relaxed_mm"]["mean"] > 0


def test_relaxed_targets_keep_a_straight_rope_and_open_a_stiff_ropes_bend():
    """The physics' reference: an I target laid exactly stays put; a U relaxes further on a
    stiff rope (kb/kd 0.5) than on a soft one (0.005)."""
    import numpy as np

    from bench.planning_learning import _relaxed_targets
    from workers.planning.simsystem import APART
    from workers.planning.targets import target_shape

    targets = [target_shape(k, 0.35, centre=(0.45, 0.0)) for k in ("I", "U", "U")]
    hidden = np.array([[2.0, 1.0, 0.35, 0.05], [2.0, 1.0, 0.35, 0.05], [20.0, 0.1, 0.35, 0.05]])
    straight, stiff_u, soft_u = _relaxed_targets(targets, hidden, APART)
    assert straight < 1e-4
    assert stiff_u > 3 * soft_u > 0
