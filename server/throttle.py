"""Failed-authentication throttling: a client (by address) that fails to authenticate
`max_failures` times within `window_s` is refused for the rest of the window, with 429 and
Retry-After, before any token is looked up. Guessing a 256-bit token is hopeless anyway; this
keeps a guessing loop from costing the server a database query per try.

In memory, per process: each server process counts its own clients' failures.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque

from core.errors import TooManyRequests


class FailureThrottle:
    def __init__(self, max_failures: int, window_s: float, max_clients: int = 100_000) -> None:
        self.max_failures = max_failures
        self.window_s = window_s
        self.max_clients = max_clients
        self._failures: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def _recent(self, client: str, now: float) -> deque[float] | None:
        times = self._failures.get(client)
        if times is None:
            return None
        while times and times[0] <= now - self.window_s:
            times.popleft()
        if not times:
            del self._failures[client]
            return None
        return times

    def check(self, client: str) -> None:
        """TooManyRequests while `client` is over its failures."""
        now = time.monotonic()
        with self._lock:
            times = self._recent(client, now)
            if times is not None and len(times) >= self.max_failures:
                retry = math.ceil(times[0] + self.window_s - now)
                raise TooManyRequests(
                    f"{len(times)} failed authentications from this client in the last {self.window_s:g} s: "
                    f"retry in {retry} s with a valid token (create one with 'foodvol token create')",
                    retry_after_s=retry,
                )

    def failed(self, client: str) -> None:
        now = time.monotonic()
        with self._lock:
            if client not in self._failures and len(self._failures) >= self.max_clients:
                # Under a flood of addresses, forget the quietest rather than grow without bound.
                for stale in [c for c, t in self._failures.items() if not t or t[-1] <= now - self.window_s]:
                    del self._failures[stale]
                if len(self._failures) >= self.max_clients:
                    self._failures.pop(next(iter(self._failures)))
            times = self._failures.setdefault(client, deque())
            times.append(now)
            if len(times) > self.max_failures:
                times.popleft()
