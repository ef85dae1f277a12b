"""The label job in threads and in worker processes: the same masks as in one thread, and a
cancel mid-way stops it without touching the masks an earlier job made."""

from __future__ import annotations

import threading
from dataclasses import replace

import pytest
from sqlalchemy import select, update

pytestmark = pytest.mark.usefixtures("shipped_weights")


def _setup(tmp_path, threads, pool="threads"):
    from backend.demo import create_scene_project
    from backend.migrate import upgrade
    from backend.runtime import build_runtime
    from backend.settings import Settings
    from workers.synth.scene import make_scene

    settings = Settings(
        data_dir=tmp_path, job_threads=threads, job_pool=pool, queue_name=f"t{threads}"
    )
    runtime = build_runtime(settings)
    upgrade(settings, engine=runtime.engine)
    scene = make_scene(5, n_dlos=2, n_views=5, image_size=(480, 270), operator_error_m=0.002)
    with runtime.session_factory() as s:
        pid = create_scene_project(s, settings, scene, name="threads")
    return runtime, pid


def _run(runtime, pid, **params):
    from backend.jobs.runner import run_here

    job = run_here(runtime, pid, {"kind": "label", **params})
    return job.status, job.result


def _masks(runtime):
    from backend.orm import Mask

    with runtime.session_factory() as s:
        return sorted(
            (m.image_id, m.instance_id, str(m.rle["counts"]), m.job_id)
            for m in s.execute(select(Mask)).scalars()
        )


def test_label_job_gives_the_same_masks_in_one_and_two_threads(tmp_path):
    from backend.orm import Mask

    got = {}
    for threads in (1, 2):
        runtime, pid = _setup(tmp_path / str(threads), threads)
        status, result = _run(runtime, pid, correction="cnn", refine_views=3)
        assert status == "succeeded" and result["threads"] == threads and result["refined"]
        assert set(result["stage_seconds"]) >= {"correct_and_refine", "polish", "write"}
        # the precision the corrector's encoder ran in (auto here)
        assert result["network_dtype"] == runtime.cache["corrector"].precision
        assert result["network_dtype"] in ("float32", "bfloat16", "int8")
        got[threads] = [m[:3] for m in _masks(runtime)]
        with runtime.session_factory() as s:
            rows = list(s.execute(select(Mask)).scalars())
        assert {(m.correction, m.source, m.origin) for m in rows} == {
            ("cnn+refine", "instance", "machine")
        }
        assert all(m.weights_sha256 and m.job_id and m.info.get("depth_m") for m in rows)
        runtime.engine.dispose()
    assert len(got[1]) == 10 and got[1] == got[2]


def test_label_job_gives_the_same_masks_in_worker_processes_as_in_threads(tmp_path):
    """The CNN work of every stage (per-view labelling, both refinement rounds, the polish)
    in two worker processes: the masks of two threads, bit for bit (one torch thread each, as
    in a worker)."""
    import torch

    n_torch = torch.get_num_threads()
    torch.set_num_threads(1)
    got = {}
    try:
        for pool in ("threads", "processes"):
            runtime, pid = _setup(tmp_path / pool, 2, pool)
            for params in (dict(refine=False), dict(refine_views=3)):
                status, result = _run(runtime, pid, correction="cnn", **params)
                assert status == "succeeded" and result["pool"] == pool, result
                got[pool, str(params)] = [m[:3] for m in _masks(runtime)]
            runtime.engine.dispose()
    finally:
        torch.set_num_threads(n_torch)
    for params in (dict(refine=False), dict(refine_views=3)):
        assert len(got["threads", str(params)]) == 10
        assert got["threads", str(params)] == got["processes", str(params)]


def test_a_label_job_uses_threads_where_worker_processes_cannot_start(tmp_path, monkeypatch):
    import backend.jobs.label as label

    def cannot(*_a):
        raise OSError("no processes here")

    monkeypatch.setattr(label, "shared_processes", cannot)
    runtime, pid = _setup(tmp_path, 2, "processes")
    status, result = _run(runtime, pid, correction="cnn", refine_views=3)
    assert status == "succeeded" and result["pool"] == "threads" and result["threads"] == 2
    assert len(_masks(runtime)) == 10
    runtime.engine.dispose()


@pytest.mark.parametrize("pool", ["threads", "processes"])
def test_cancelling_a_label_job_in_parallel_keeps_the_earlier_masks(tmp_path, monkeypatch, pool):
    from backend.jobs.runner import JobContext
    from backend.orm import Job

    runtime, pid = _setup(tmp_path, 2, pool)
    if pool == "processes":  # started before: its manager thread is no thread of the job
        from backend.jobs.label import start_label_processes

        start_label_processes(runtime)
    assert _run(runtime, pid, correction="none")[0] == "succeeded"
    before = _masks(runtime)
    calls = []
    original = JobContext.progress

    def progress(self, fraction, message=""):
        calls.append(message)
        if message.startswith("correcting") and len(calls) >= 3:  # mid-way through round 1
            with self.runtime.session_factory.begin() as s:
                s.execute(update(Job).where(Job.id == self.job_id).values(cancel_requested=True))
        return original(self, fraction, message)

    monkeypatch.setattr(JobContext, "progress", progress)
    alive = threading.active_count()
    status, _ = _run(runtime, pid, correction="cnn")
    assert status == "cancelled"
    assert not any(m.startswith("masks") for m in calls)  # it stopped before the polish
    assert _masks(runtime) == before  # nothing the earlier job made was lost
    assert threading.active_count() <= alive + 1  # (the heartbeat thread may still be ending)
    runtime.engine.dispose()


@pytest.mark.parametrize("pool", ["threads", "processes"])
def test_a_refined_label_job_decodes_each_image_once(tmp_path, monkeypatch, pool):
    """The refinement's views are looked at in both rounds and the polish: decoded once."""
    import backend.jobs.label as label

    runtime, pid = _setup(tmp_path, 2, pool)
    decoded = []
    original = label.decode_rgb

    def counting(data):
        img = original(data)
        decoded.append(img.shape)
        return img

    monkeypatch.setattr(label, "decode_rgb", counting)
    status, result = _run(runtime, pid, correction="cnn", refine_views=3, refine_rounds=2)
    assert status == "succeeded" and result["refinement"]["polished"]
    assert 2 <= result["refinement"]["rounds"] <= 4  # (up to 2 extra rounds by default)
    # each view's own pose correction: small on a scene whose reported poses are exact
    assert 0 < result["refinement"]["max_view_correction_deg"] < 0.5
    assert 0 < result["refinement"]["max_view_correction_mm"] < 5
    assert len(decoded) == 5  # 5 images; 3 of them corrected in 2 or more rounds and polished


def test_a_label_job_whose_refinement_falls_back_keeps_the_per_view_cnn_masks(
    tmp_path, monkeypatch
):
    """Refinement that refines nothing: every view's masks are its own CNN correction (what
    the job gives without refinement), marked as not refined, polish on or off."""
    import workers.labeling.views as views
    from backend.orm import Mask

    runtime, pid = _setup(tmp_path, 1)
    status, result = _run(runtime, pid, correction="cnn", refine=False)
    assert status == "succeeded"
    per_view = sorted(m[:3] for m in _masks(runtime))
    original = views.refine_instances
    monkeypatch.setattr(
        views,
        "refine_instances",
        lambda obs, insts, options: original(obs, insts, replace(options, min_matches=10**9)),
    )
    for polish in (True, False):
        status, result = _run(runtime, pid, correction="cnn", polish=polish)
        assert status == "succeeded" and result["refinement"]["fallback"], result
        assert sorted(m[:3] for m in _masks(runtime)) == per_view
        with runtime.session_factory() as s:
            assert {m.correction for m in s.execute(select(Mask)).scalars()} == {"cnn"}
