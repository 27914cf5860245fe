"""Caption quotas of the listener, embed API: captions per key and per address, in a window.

The unit is a caption heard over one pair of pictures (or embedded): a predict counts 1, a
batch of 256 captions 256, a choose among k pictures k(k-1)/2 (its listener hears every
pair), and a speaker map 1. The counts live in the ``limits`` storage named by
``PROTOCOMM_QUOTA_STORAGE``: ``memory://`` (the default) counts in each worker process on
its own, ``redis://host:6379`` shares the counts among every worker and replica.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import limits
from limits.storage import storage_from_string
from limits.strategies import MovingWindowRateLimiter

from app.services.errors import Invalid, ServiceError

ADMIN = "admin"
"""The key id of requests made with the admin token (or an admin login): never counted."""


@dataclass(frozen=True)
class ApiClient:
    """Who sends an API request: its key's id (None without one), its address, and
    whether it is an experimenter (the admin token or login, or a key without origins),
    whom the API tells what open studies hide (``app.services.agent_api.disclosure``)."""

    key: str | None
    address: str
    experimenter: bool = False

    @property
    def fair_share(self) -> str:
        """Whom the caption batcher shares batches fairly among: a key, else an address."""
        return f"key {self.key}" if self.key else f"address {self.address}"


class QuotaExceeded(ServiceError):
    """More captions than the client's quota allows now; ``retry_after`` in seconds."""

    status = 429

    def __init__(self, message: str, retry_after: int) -> None:
        super().__init__(message)
        self.retry_after = retry_after


class CaptionQuota:
    """Captions allowed per key and per address, as ``limits`` rates (``"600/minute"``,
    several separated by ``;``); an empty rate counts nothing.

    Example:
        >>> quota = CaptionQuota(per_key="", per_address="10/minute")
        >>> quota.charge(ApiClient(None, "10.0.0.1"), 10)
        >>> try:
        ...     quota.charge(ApiClient(None, "10.0.0.1"), 1)
        ... except QuotaExceeded as exc:
        ...     print(exc)
        caption quota exceeded: at most 10 per 1 minute per address; retry in 60 s
    """

    def __init__(self, per_key: str, per_address: str, storage: str = "memory://") -> None:
        self.per_key = limits.parse_many(per_key) if per_key else []
        self.per_address = limits.parse_many(per_address) if per_address else []
        self._limiter = MovingWindowRateLimiter(storage_from_string(storage))

    def charge(self, client: ApiClient, captions: int) -> None:
        """Count ``captions`` (units, as the module says) against ``client``'s quotas, or
        count nothing and raise ``QuotaExceeded`` (``Invalid`` when one request alone is
        more than a quota allows)."""
        if client.key == ADMIN:
            return
        rates = [(rate, "address", client.address) for rate in self.per_address]
        if client.key:
            rates += [(rate, "key", client.key) for rate in self.per_key]
        for rate, kind, _ in rates:
            if captions > rate.amount:
                raise Invalid(
                    f"this request counts {captions} captions (one per caption and pair of "
                    f"pictures heard), more than the quota of {rate} per {kind} allows at "
                    f"once: send at most {rate.amount}"
                )
        for rate, kind, who in rates:
            if not self._limiter.test(rate, kind, who, cost=captions):
                reset = self._limiter.get_window_stats(rate, kind, who).reset_time
                wait = max(1, math.ceil(reset - time.time()))
                raise QuotaExceeded(
                    f"caption quota exceeded: at most {rate} per {kind}; retry in {wait} s", wait
                )
        for rate, kind, who in rates:
            self._limiter.hit(rate, kind, who, cost=captions)
