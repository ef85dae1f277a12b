"""A small in-process token bucket per caller, for the CPU-heavy routes.

Each caller (a user id, or the configured admin token) has a bucket of `per_minute` tokens
that refills continuously at per_minute / 60 a second; a request takes one, and a request that
finds the bucket empty is told how long until the next token (the 429's Retry-After). The
buckets live in the API process: with several API processes each counts on its own.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass


@dataclass
class _Bucket:
    tokens: float
    at: float


class RateLimiter:
    """Token buckets keyed by caller; thread-safe (sync routes run in the thread pool)."""

    def __init__(self, per_minute: int, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.per_minute = per_minute
        self.rate = per_minute / 60.0
        self._clock = clock
        self._lock = threading.Lock()
        self._buckets: dict[Hashable, _Bucket] = {}

    def take(self, key: Hashable) -> float:
        """Take one token for `key`: 0.0 when granted, else the seconds until one is free."""
        if self.per_minute <= 0:
            return 0.0
        now = self._clock()
        with self._lock:
            bucket = self._buckets.get(key)
            if bucket is None:
                bucket = self._buckets[key] = _Bucket(tokens=float(self.per_minute), at=now)
            bucket.tokens = min(self.per_minute, bucket.tokens + (now - bucket.at) * self.rate)
            bucket.at = now
            if bucket.tokens >= 1.0:
                bucket.tokens -= 1.0
                return 0.0
            return (1.0 - bucket.tokens) / self.rate


def retry_after_header(wait_s: float) -> str:
    """Retry-After in whole seconds, at least 1."""
    return str(max(1, math.ceil(wait_s)))
