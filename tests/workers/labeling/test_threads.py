"""ordered_map: results in order, work ahead in background threads, errors where they belong."""

import threading
import time
from contextlib import closing

import pytest

from workers.labeling.threads import default_threads, ordered_map


def test_ordered_map_keeps_order_and_works_one_ahead():
    loaded, seen_while_using = [], []

    def load(x):
        loaded.append((x, threading.current_thread().name))
        return x * 10

    out = []
    for v in ordered_map(load, [1, 2, 3], name="dlolab-prefetch"):
        seen_while_using.append(len(loaded))
        out.append(v)
    assert out == [10, 20, 30]
    assert all(name.startswith("dlolab-prefetch") for _, name in loaded)
    # while the caller used item k, item k+1 had been submitted (loaded or loading)
    assert seen_while_using[-1] == 3 and seen_while_using[0] >= 1
    assert list(ordered_map(load, [])) == []
    assert list(ordered_map(lambda x: x, [None, 0])) == [None, 0]


def test_ordered_map_runs_items_at_once_with_threads():
    """Two threads: two items are in fn at the same time (a barrier they both must reach),
    and slow early items still come out first."""
    barrier = threading.Barrier(2, timeout=10)

    def work(x):
        if x < 2:
            barrier.wait()  # deadlocks (BrokenBarrierError) unless items 0 and 1 overlap
        time.sleep(0.02 * (3 - x))
        return x

    assert list(ordered_map(work, range(4), threads=2)) == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="threads"):
        list(ordered_map(work, [1], threads=0))
    assert 1 <= default_threads() <= 4


def test_ordered_map_raises_at_the_item_that_failed_and_stops_early():
    started = []

    def load(x):
        started.append(x)
        if x == 2:
            raise ValueError("image 2: not a PNG")
        return x

    got = []
    with pytest.raises(ValueError, match="image 2"), closing(ordered_map(load, range(1, 50))) as s:
        for v in s:
            got.append(v)
    assert got == [1]
    assert max(started) <= 4  # closing cancelled the rest
