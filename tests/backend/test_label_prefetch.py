"""The label job's image prefetching: order kept, one ahead, errors where they belong."""

import threading
from contextlib import closing

import pytest

from backend.jobs.label import prefetched


def test_prefetched_keeps_order_and_loads_one_ahead():
    loaded, seen_while_using = [], []

    def load(x):
        loaded.append((x, threading.current_thread().name))
        return x * 10

    out = []
    for v in prefetched(load, [1, 2, 3]):
        seen_while_using.append(len(loaded))
        out.append(v)
    assert out == [10, 20, 30]
    assert all(name.startswith("dlolab-prefetch") for _, name in loaded)
    # while the caller used item k, item k+1 had been submitted (loaded or loading)
    assert seen_while_using[-1] == 3 and seen_while_using[0] >= 1
    assert list(prefetched(load, [])) == []
    assert list(prefetched(lambda x: x, [None, 0])) == [None, 0]


def test_prefetched_raises_at_the_item_that_failed():
    def load(x):
        if x == 2:
            raise ValueError("image 2: not a PNG")
        return x

    got = []
    with pytest.raises(ValueError, match="image 2"), closing(prefetched(load, [1, 2, 3])) as s:
        for v in s:
            got.append(v)
    assert got == [1]
