"""Brute-force protection for the admin token: failed attempts per client in a sliding window.

Every way in counts (the login form, ``Authorization: Bearer``, an unknown admin cookie),
and a client over the limit gets 429 with ``Retry-After`` before its token is even looked
at. A client is its device cookie where it holds a genuine one (a browser or script that
once logged in, OWASP's "device cookies"), else its address: an attacker's failures lock
out their address, never a device that proved the token before.

One ``LoginThrottle`` hangs on ``app.state`` (per worker process). With the default
generated token (24 random bytes) guessing is hopeless anyway; the throttle keeps logs
quiet and stops a weak ``PROTOCOMM_ADMIN_TOKEN`` from being guessed.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field


@dataclass
class LoginThrottle:
    """At most ``max_failures`` failed logins per client in ``window_s`` seconds.

    Example:
        >>> t = LoginThrottle(max_failures=2, window_s=60)
        >>> t.fail("1.2.3.4"); t.fail("1.2.3.4"); t.retry_after("1.2.3.4") > 0
        True
    """

    max_failures: int = 10
    window_s: float = 300.0
    clock: Callable[[], float] = time.monotonic
    max_clients: int = 10_000
    """Clients remembered at once; the oldest are forgotten first (bounded memory)."""
    _failures: dict[str, deque[float]] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def retry_after(self, client: str) -> int:
        """Seconds until ``client`` may try again; 0 when it may try now."""
        with self._lock:
            times = self._recent(client)
            if len(times) < self.max_failures:
                return 0
            return max(1, math.ceil(times[0] + self.window_s - self.clock()))

    def fail(self, client: str) -> None:
        """Record a failed login by ``client``."""
        with self._lock:
            times = self._recent(client)
            times.append(self.clock())
            self._failures[client] = times
            while len(self._failures) > self.max_clients:
                self._failures.pop(next(iter(self._failures)))

    def succeed(self, client: str) -> None:
        """A successful login clears the client's failures."""
        with self._lock:
            self._failures.pop(client, None)

    def _recent(self, client: str) -> deque[float]:
        times = self._failures.get(client, deque())
        cutoff = self.clock() - self.window_s
        while times and times[0] <= cutoff:
            times.popleft()
        return times
