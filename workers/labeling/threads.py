"""Work on a sequence of images in a few threads, results in order.

The label steps spend their time in torch, OpenCV, NumPy and SciPy kernels that release the GIL,
so a few threads (each with one torch thread) use a few cores on one job."""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")

MAX_THREADS = 4


def available_cores() -> int:
    """The CPU cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def default_threads() -> int:
    """Threads for one job: the CPU cores this process may use, at most MAX_THREADS."""
    return min(available_cores(), MAX_THREADS)


def in_order(submit: Callable[[T], Future[R]], items: Iterable[T], *, ahead: int) -> Iterator[R]:
    """submit(item) -> Future for every item, at most `ahead` pending while the caller uses a
    result, results yielded in order. An item whose work raised raises where it is yielded;
    closing the iterator early cancels the items not started (threads and worker processes,
    `workers.labeling.processes`, share this)."""
    it, end = iter(items), object()
    pending: deque[Future[R]] = deque()

    def fill() -> None:
        while len(pending) < ahead:
            nxt = next(it, end)
            if nxt is end:
                return
            pending.append(submit(nxt))

    try:
        fill()
        while pending:
            fut = pending.popleft()
            fill()
            yield fut.result()
    finally:
        for fut in pending:
            fut.cancel()


def ordered_map(
    fn: Callable[[T], R], items: Iterable[T], *, threads: int = 1, name: str = "dlolab-work"
) -> Iterator[R]:
    """fn(item) for every item, yielded in order; `threads` background threads compute the next
    ones while the caller uses this one (threads=1: one item ahead). An item whose fn raised
    raises where it is yielded; closing the iterator early cancels the items not started."""
    if threads < 1:
        raise ValueError("threads: must be >= 1")
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix=name) as pool:
        yield from in_order(lambda x: pool.submit(fn, x), items, ahead=threads)
