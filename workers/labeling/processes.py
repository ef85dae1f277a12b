"""Label work in a few worker processes, each with its own copy of one corrector.

Threads (`workers.labeling.threads`) share one GIL: the Python and NumPy steps between the
kernels hold it, so on this 2-core machine two label threads do 1.3-1.5x the work of one.
Two processes do 2x (the polish of 12 views: 1.37-1.51 s alone, 1.36-1.54 s each when two
run at once). A pool costs ~2-3 s to start (a fresh interpreter importing torch, OpenCV, SciPy,
loading the corrector) and ~300 MB a process, so it is started once and kept for every job of
the same corrector (`shared_processes`). A worker's image caches live for one task (its image
arrives pickled), so a view's pyramid is built again in each round: ~1 % of the work.

The tasks are this module's top-level functions; they take and return plain data (images,
geometry, LabelMasks) and run the same pure steps as the threads, with the same results."""

from __future__ import annotations

import atexit
import hashlib
import multiprocessing
import multiprocessing.connection
import multiprocessing.context
import os
import pickle
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import popen_spawn_posix, spawn
from typing import Any

import numpy as np

from workers.labeling.geometry import Intrinsics
from workers.labeling.multiview import RefineResult
from workers.labeling.pipeline import Corrector, Instance3D, LabelMask, label_image
from workers.labeling.threads import in_order
from workers.labeling.views import ViewData, correct_views, refined_view_masks

_launch_lock = threading.Lock()
_MAIN_KEYS = ("init_main_from_path", "init_main_from_name")


class _PopenWithoutMain(popen_spawn_posix.Popen):
    """A spawned process that does not import the parent's main module. multiprocessing's
    spawn runs the program's main script (or `-m` module) again in every child, all but its
    `if __name__ == "__main__":` block; a script that runs a label job at its top level would
    run it again in each worker. The tasks here need none of it (they are this module's
    functions), so the main module's entries are left out of the child's start-up data."""

    def _launch(self, process_obj: Any) -> None:
        # (the start-up data is read from a module function: replaced for this launch only,
        # under a lock; the pool starts its processes once, in `warm`)
        with _launch_lock:
            full = spawn.get_preparation_data

            def without_main(name: str) -> dict[str, Any]:
                return {k: v for k, v in full(name).items() if k not in _MAIN_KEYS}

            spawn.get_preparation_data = without_main
            try:
                super()._launch(process_obj)
            finally:
                spawn.get_preparation_data = full


class _SpawnProcessWithoutMain(multiprocessing.context.SpawnProcess):
    @staticmethod
    def _Popen(process_obj: Any) -> _PopenWithoutMain:
        return _PopenWithoutMain(process_obj)


class _SpawnWithoutMain(multiprocessing.context.SpawnContext):
    Process = _SpawnProcessWithoutMain


def wait_for_launches(timeout_s: float) -> bool:
    """Wait (up to timeout_s) until no label process is being launched -> whether none is. A
    process ends a launch once its start-up data (the corrector's copy) is written: a parent
    that exits before then leaves the child a truncated pickle, and its traceback."""
    if not _launch_lock.acquire(timeout=timeout_s):
        return False
    _launch_lock.release()
    return True


class WorkerDied(RuntimeError):
    """A label worker process ended mid-task (killed, out of memory)."""


class CorrectorProcesses:
    """`workers` spawned processes, each holding a copy of `corrector` (pickled once)."""

    def __init__(self, corrector: Corrector, workers: int):
        if workers < 1:
            raise ValueError("workers: must be >= 1")
        blob = pickle.dumps(corrector)
        self.corrector = corrector
        self.workers = int(workers)
        self.key = _fingerprint(corrector, self.workers)
        self.broken = False
        # spawn: a fresh interpreter (forking a process that runs threads can copy held locks)
        self._pool = ProcessPoolExecutor(
            self.workers,
            mp_context=_SpawnWithoutMain(),
            initializer=_init_worker,
            initargs=(blob,),
        )

    def serves(self, corrector: Corrector) -> bool:
        """Whether the processes hold copies of `corrector` (same weights and options)."""
        return corrector is self.corrector or _fingerprint(corrector, self.workers) == self.key

    def warm(self) -> None:
        """Start every process and load its corrector now (a job then pays nothing)."""
        seen: set[int] = set()
        for _ in range(20):  # a process may take two of a batch while another still starts
            seen.update(self.map(_ready, [(0.05,)] * self.workers))
            if len(seen) >= self.workers:
                return

    def map(self, fn: Callable[..., Any], items: Iterable[Sequence[Any]]) -> Iterator[Any]:
        """fn(*item) in the processes, yielded in order. Items are taken one batch ahead (two
        per process, so none waits while this one is used); an item whose fn raised raises
        where it is yielded; closing the iterator early cancels the items not started. A
        process that died raises WorkerDied (and this pool is not used again)."""
        try:
            yield from in_order(
                lambda item: self._pool.submit(fn, *item), items, ahead=2 * self.workers
            )
        except BrokenProcessPool as exc:
            self.broken = True
            raise WorkerDied(f"a label worker process died: {exc}") from exc

    def detections(self, items: Iterable[Sequence[Any]]) -> Iterator[dict]:
        """`detect_view(*item)` per item, in order (`correct_and_refine`'s per-view step)."""
        return self.map(detect_view, items)

    def refined_masks(self, items: Iterable[Sequence[Any]]) -> Iterator[list[LabelMask]]:
        """`refined_view(*item)` per item, in order (the polish)."""
        return self.map(refined_view, items)

    def labelled(self, items: Iterable[Sequence[Any]]) -> Iterator[list[LabelMask]]:
        """`labelled_image(*item)` per item, in order (per-view labelling)."""
        return self.map(labelled_image, items)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def _fingerprint(corrector: Corrector, workers: int) -> str:
    """The same for equal correctors (same weights and options; the pickle itself differs
    from copy to copy: it names tensors by their memory address)."""
    import torch

    h = hashlib.sha256(f"{type(corrector).__qualname__}:{workers}".encode())
    state = corrector.__getstate__() if hasattr(corrector, "__getstate__") else {}
    for key in sorted(state or {}):
        value = state[key]
        h.update(key.encode())
        if isinstance(value, torch.nn.Module):
            for name, t in value.state_dict().items():
                h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
                h.update(t.detach().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
        else:
            h.update(repr(value).encode())
    return h.hexdigest()


_shared: dict[str, CorrectorProcesses] = {}
_shared_lock = threading.Lock()


def shared_processes(corrector: Corrector, workers: int) -> CorrectorProcesses:
    """The process's pool for this corrector (same weights and options) and size, started (and
    its correctors loaded) on first use and kept; a different corrector or size replaces it
    (one pool at a time). Raises where the processes cannot start."""
    key = _fingerprint(corrector, workers)
    with _shared_lock:
        pool = _shared.get("pool")
        if pool is not None and pool.key == key and not pool.broken:
            return pool
        if pool is not None:
            _shared.pop("pool")
            pool.close()
        pool = CorrectorProcesses(corrector, workers)
        try:
            pool.warm()
        except BaseException:
            pool.close()
            raise
        _shared["pool"] = pool
        return pool


def close_shared() -> None:
    """Stop the shared pool (at exit, or to free its memory)."""
    with _shared_lock:
        pool = _shared.pop("pool", None)
    if pool is not None:
        pool.close()


atexit.register(close_shared)


# ----------------------------------------------------------------------------- in the workers

_CORRECTOR: Any = None


def _init_worker(blob: bytes) -> None:
    global _CORRECTOR
    import torch

    parent = multiprocessing.parent_process()
    if parent is not None:  # a worker outlives no parent (killed: its queues never close)
        threading.Thread(target=_exit_with, args=(parent.sentinel,), daemon=True).start()

    torch.set_num_threads(1)  # one torch thread per job worker, as in the threads
    _CORRECTOR = pickle.loads(blob)


def _exit_with(parent_sentinel: int) -> None:
    multiprocessing.connection.wait([parent_sentinel])
    os._exit(1)


def _ready(hold_s: float) -> int:
    """This worker's pid, once its corrector is loaded (held a moment so the batch's other
    items go to the other workers)."""
    if _CORRECTOR is None:
        raise RuntimeError("the worker's corrector did not load")
    time.sleep(hold_s)
    return os.getpid()


def detect_view(
    image: np.ndarray | None,
    intr: Intrinsics,
    T_robot_camera: np.ndarray,
    instances: Sequence[Instance3D],
    single_pass: bool,
) -> dict[int, list[tuple[np.ndarray, np.ndarray]]]:
    """`views.correct_views` of one view with this worker's corrector (single_pass: its
    `single_pass()`); {} without an image."""
    if image is None:
        return {}
    corr = _CORRECTOR.single_pass() if single_pass else _CORRECTOR
    return correct_views([ViewData(image, intr, T_robot_camera)], instances, corr)[0]


def refined_view(
    res: RefineResult, k: int, intr: Intrinsics, image: np.ndarray | None, correct: bool
) -> list[LabelMask]:
    """`views.refined_view_masks` of view k, with this worker's corrector where `correct`."""
    use = correct and image is not None
    return refined_view_masks(
        res, k, intr, image=image if use else None, correct=_CORRECTOR if use else None
    )


def labelled_image(args: dict[str, Any], image: np.ndarray | None) -> list[LabelMask]:
    """`pipeline.label_image(**args)`, with this worker's corrector where there is an image."""
    return label_image(**args, image=image, correct=_CORRECTOR if image is not None else None)
