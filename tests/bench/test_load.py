"""The load bench (`bench.load`) at a small size: it must keep working and its count must hold
(its latencies are figures, not asserted)."""

import pytest

from bench.load import Options, bench


def test_load_bench_counts_no_lost_or_duplicated_row_and_no_5xx():
    out = bench(clients=4, duration_s=4, databases=("sqlite", "postgres"), views=2)
    for kind in ("sqlite", "postgres"):
        r = out[kind]
        assert "error" not in r, r
        assert r["status_5xx"] == 0 and not r["transport_errors"] and not r["unexpected"], r
        assert r["lost"] == 0 and r["duplicated"] == 0, r
        assert r["annotations_created"] > 0 and r["label_jobs"], r
        assert r["annotations_in_database"] == r["annotations_live_per_ledgers"]
        assert r["annotations_created"] - r["annotations_deleted"] == r["annotations_in_database"]
        assert r["hot_row"]["one_writer_per_version"] and r["hot_row"]["last_writers_value_stands"]
        assert r["hot_row"]["version_in_database"] == r["hot_row"]["accepted_writes"] + 1
        assert set(r["by_kind"]) == {
            "create",
            "read",
            "list",
            "patch",
            "patch_hot",
            "delete",
            "poll_job",
        }
        assert r["by_kind"]["create"]["p95_ms"] > 0


def test_load_options_come_from_the_environment(monkeypatch):
    assert (Options().clients, Options().duration_s) == (50, 60.0)
    monkeypatch.setenv("DLOLAB_BENCH_LOAD_CLIENTS", "7")
    monkeypatch.setenv("DLOLAB_BENCH_LOAD_SECONDS", "2.5")
    monkeypatch.setenv("DLOLAB_BENCH_LOAD_DATABASES", "postgres")
    options = Options.from_env()
    assert (options.clients, options.duration_s, options.databases) == (7, 2.5, ("postgres",))
    assert Options.from_env(clients=3).clients == 3  # an argument wins
    monkeypatch.setenv("DLOLAB_BENCH_LOAD_DATABASES", "mysql")
    with pytest.raises(ValueError, match="bad options"):
        Options.from_env()
