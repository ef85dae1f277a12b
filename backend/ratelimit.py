"""A small in-process token bucket per caller, for the CPU-heavy routes and failed sign-ins.

Each caller (a user id, or the configured admin token) has a bucket of `per_minute` tokens
that refills continuously at per_minute / 60 a second; a request takes one, and a request that
finds the bucket empty is told how long until the next token (the 429's Retry-After). The
buckets live in the API process: with several API processes each counts on its own.
A bucket that has refilled is the same as none: when there are many, those are dropped (a
client that sends many user names cannot fill the memory).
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


# past this many buckets, the full ones are dropped (then again at twice as many as are left)
PRUNE_AT = 10_000


class RateLimiter:
    """Token buckets keyed by caller; thread-safe (sync routes run in the thread pool)."""

    def __init__(self, per_minute: int, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.per_minute = per_minute
        self.rate = per_minute / 60.0
        self._clock = clock
        self._lock = threading.Lock()
        self._buckets: dict[Hashable, _Bucket] = {}
        self._prune_at = PRUNE_AT

    def take(self, key: Hashable) -> float:
        """Take one token for `key`: 0.0 when granted, else the seconds until one is free."""
        if self.per_minute <= 0:
            return 0.0
        now = self._clock()
        with self._lock:
            bucket = self._buckets.get(key)
            if bucket is None:
                if len(self._buckets) >= self._prune_at:
                    self._prune(now)
                bucket = self._buckets[key] = _Bucket(tokens=float(self.per_minute), at=now)
            bucket.tokens = min(self.per_minute, bucket.tokens + (now - bucket.at) * self.rate)
            bucket.at = now
            if bucket.tokens >= 1.0:
                bucket.tokens -= 1.0
                return 0.0
            return (1.0 - bucket.tokens) / self.rate

    def give_back(self, key: Hashable) -> None:
        """Return the token `take` granted for `key`: the request did not count after all."""
        if self.per_minute <= 0:
            return
        with self._lock:
            bucket = self._buckets.get(key)
            if bucket is not None:
                bucket.tokens = min(float(self.per_minute), bucket.tokens + 1.0)

    def _prune(self, now: float) -> None:
        """Drop the buckets that have refilled (under the lock)."""
        full = [
            key
            for key, b in self._buckets.items()
            if b.tokens + (now - b.at) * self.rate >= self.per_minute
        ]
        for key in full:
            del self._buckets[key]
        self._prune_at = max(PRUNE_AT, 2 * len(self._buckets))


class LoginThrottle:
    """Failed sign-ins, limited per user name and per client address: each has a bucket of
    `per_name` / `per_address` attempts a minute. An attempt takes from both before the
    password is checked (a refused one costs no scrypt), and a successful one gives both back:
    only failures count, so guessing is slow and signing in is not. 0 turns a limit off."""

    def __init__(
        self, *, per_name: int, per_address: int, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.names = RateLimiter(per_name, clock=clock)
        self.addresses = RateLimiter(per_address, clock=clock)

    def attempt(self, name: str, address: str) -> float:
        """Take an attempt for this name and address: 0.0 when it may go on, else the seconds
        until it may (then nothing is taken)."""
        wait_s = self.names.take(name)
        if wait_s > 0:
            return wait_s
        wait_s = self.addresses.take(address)
        if wait_s > 0:
            self.names.give_back(name)
        return wait_s

    def succeeded(self, name: str, address: str) -> None:
        """The attempt signed in: it does not count against the name or the address."""
        self.names.give_back(name)
        self.addresses.give_back(address)


def retry_after_header(wait_s: float) -> str:
    """Retry-After in whole seconds, at least 1."""
    return str(max(1, math.ceil(wait_s)))
