"""Label work in worker processes: the corrector travels whole, results come back in order,
errors and dead workers are reported, and the pool is shared by equal correctors."""

from __future__ import annotations

import os
import pickle
import sys

import numpy as np
import pytest

from models.corrector import DEFAULT_WEIGHTS

pytestmark = pytest.mark.usefixtures("shipped_weights")


@pytest.fixture
def one_torch_thread():
    """As in a worker (and in every worker process): one torch thread, so that the network's
    sums run in the same order here and there."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _image_and_line():
    from workers.synth.scene import make_single_image

    rgb, _gt, scene = make_single_image(11, n_dlos=2, image_size=(480, 270))
    from workers.labeling.projection import project_points

    uv, _ = project_points(
        scene.dlos[0].centreline_robot, scene.T_robot_camera(0), scene.intrinsics
    )
    uv = uv[np.isfinite(uv).all(1) & (uv > 5).all(1) & (uv < [474, 264]).all(1)]
    return rgb, uv + [0.0, 3.0]  # 3 px off the DLO


def test_a_pickled_corrector_corrects_as_the_original():
    from workers.labeling.correction import load_default_corrector

    corr = load_default_corrector()
    copy = pickle.loads(pickle.dumps(corr))
    rgb, uv = _image_and_line()
    a = corr(rgb, uv, np.full(len(uv), 8.0))
    b = copy(rgb, uv, np.full(len(uv), 8.0))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert copy.single_pass().options.iterations == 1 and copy.weights_sha256 == corr.weights_sha256


def test_equal_correctors_share_a_fingerprint_and_different_ones_do_not():
    from workers.labeling.correction import CorrectorOptions, load_default_corrector
    from workers.labeling.processes import _fingerprint

    a, b = load_default_corrector(), load_default_corrector()
    assert pickle.dumps(a) != pickle.dumps(b)  # (tensors are named by their address)
    assert _fingerprint(a, 2) == _fingerprint(b, 2)
    assert _fingerprint(a, 2) != _fingerprint(a, 3)
    assert _fingerprint(a, 2) != _fingerprint(a.single_pass(), 2)
    # another precision than the one "auto" chose on this CPU
    other = "float32" if a.precision != "float32" else "bfloat16"
    assert _fingerprint(a, 2) != _fingerprint(
        load_default_corrector(options=CorrectorOptions(dtype=other)), 2
    )


def test_worker_processes_map_in_order_raise_at_the_item_and_report_a_dead_worker():
    from workers.labeling.correction import load_default_corrector
    from workers.labeling.processes import CorrectorProcesses, WorkerDied

    pool = CorrectorProcesses(load_default_corrector(), 2)
    try:
        pool.warm()
        assert list(pool.map(divmod, [(7, 2), (9, 4), (1, 1)] * 3)) == [(3, 1), (2, 1), (1, 0)] * 3
        done = pool.map(divmod, [(4, 2), (1, 0), (5, 1)])
        assert next(done) == (2, 0)
        with pytest.raises(ZeroDivisionError):
            next(done)
        assert not pool.broken
        with pytest.raises(WorkerDied, match="died"):
            list(pool.map(os._exit, [(3,)]))
        assert pool.broken
    finally:
        pool.close()


def test_the_shared_pool_serves_equal_correctors_and_detects_in_the_workers(one_torch_thread):
    from workers.labeling.correction import load_default_corrector
    from workers.labeling.processes import close_shared, shared_processes
    from workers.labeling.refine_options import RefineOptions
    from workers.labeling.views import LazyView, correct_and_refine
    from workers.synth.scene import make_scene

    a, b = load_default_corrector(), load_default_corrector()
    pool = shared_processes(a, 2)
    assert shared_processes(b, 2) is pool and pool.serves(b) and not pool.serves(a.single_pass())
    scene = make_scene(3, n_dlos=2, n_views=4, image_size=(480, 270), operator_error_m=0.002)
    from bench.multiview import scene_views

    views, insts = scene_views(scene)
    lazy = [LazyView(v.intr, v.T_robot_camera, lambda im=v.image: im) for v in views]
    opts = RefineOptions(table_z=0.0)
    here = correct_and_refine(lazy, insts, b, threads=1, options=opts)
    there = correct_and_refine(lazy, insts, b, processes=pool, options=opts)
    for x, y in zip(here.instances, there.instances, strict=True):
        np.testing.assert_array_equal(x.centreline_robot, y.centreline_robot)
    with pytest.raises(ValueError, match="processes"):
        correct_and_refine(lazy, insts, a.single_pass(), processes=pool)
    # one pool at a time: another corrector replaces it
    other = shared_processes(a.single_pass(), 2)
    assert other is not pool and pool._pool._shutdown_thread
    close_shared()


SCRIPT = """
import os, sys
with open(sys.argv[1], "a") as f:  # top-level code, no __main__ guard
    f.write("ran\\n")
from workers.labeling.correction import load_default_corrector
from workers.labeling.processes import _ready, shared_processes
pool = shared_processes(load_default_corrector(), 2)
print(sorted(set(pool.map(_ready, [(0.2,)] * 4))), list(pool.map(divmod, [(7, 2)])), flush=True)
sys.stdin.read()  # until the test kills it
"""


def test_workers_neither_rerun_an_unguarded_script_nor_outlive_a_killed_parent(tmp_path):
    """multiprocessing's spawn would run the main script again in every worker (all but its
    __main__ block); a worker whose parent was killed would wait on its queue forever."""
    import signal
    import subprocess
    import time

    script, ran = tmp_path / "script.py", tmp_path / "ran.txt"
    script.write_text(SCRIPT)
    root = str(DEFAULT_WEIGHTS.parents[2])
    proc = subprocess.Popen(
        [sys.executable, str(script), str(ran)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": root},
    )
    try:
        line = proc.stdout.readline()
        assert line.strip().endswith("[(3, 1)]"), line
        pids = [int(p) for p in line.split("]")[0].strip("[ ").split(",")]
        assert len(pids) == 2 and proc.pid not in pids
        assert ran.read_text() == "ran\n"  # the script ran once: not in the workers
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    deadline = time.monotonic() + 10
    alive = pids
    while alive and time.monotonic() < deadline:
        time.sleep(0.1)
        alive = [p for p in pids if os.path.exists(f"/proc/{p}") and not _zombie(p)]
    assert not alive


def _zombie(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] == "Z"
    except OSError:
        return True
