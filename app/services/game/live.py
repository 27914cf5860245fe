"""Wake-ups for the pages' event streams: "something happened to participant N, read the
database". The database is the truth; an announcement carries no content, so a lost one
costs only latency (every stream also re-reads on a timer).

Within a worker the announcer sets the waiting streams' asyncio events. Across worker
processes and hosts it publishes the ids on a Redis channel (``PROTOCOMM_REDIS_URL``) that
every worker subscribes to (``look:`` before them: what changed is not an event, and the
streams look at everything again). Without Redis, or while it is unreachable, the streams poll
(``POLL_S``) and ``state`` says so on /health.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import defaultdict
from collections.abc import Iterable

import redis.asyncio as aioredis

log = logging.getLogger(__name__)

CHANNEL = "protocomm:live"
LOOK = "look:"
POLL_S = 1.0
"""How often a stream re-reads the database when announcements cannot cross workers."""
IDLE_S = 10.0
"""How often a stream re-reads it anyway while Redis carries the announcements."""
RETRY_S = 2.0


class Announcer:
    """One per worker process: waiting streams by participant id, and the Redis link."""

    def __init__(self) -> None:
        self._waiting: defaultdict[int, set[_Waiter]] = defaultdict(set)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._redis: aioredis.Redis | None = None
        self._task: asyncio.Task[None] | None = None
        self._publishing: set[asyncio.Future[None]] = set()
        self.state = "local"
        """"local" (no Redis configured: streams poll), "redis", or "redis unavailable"."""

    @property
    def wait_s(self) -> float:
        """How long a stream waits for an announcement before it reads the database anyway."""
        return IDLE_S if self.state == "redis" else POLL_S

    async def start(self, redis_url: str | None) -> None:
        """Begin (in the worker's event loop); subscribe when a Redis URL is given."""
        self._loop = asyncio.get_running_loop()
        if redis_url:
            self._redis = aioredis.Redis.from_url(redis_url, socket_connect_timeout=2)
            self.state = "redis unavailable"
            self._task = asyncio.create_task(self._listen(), name="protocomm-live")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self._redis is not None:
            await self._redis.aclose()

    async def _listen(self) -> None:
        assert self._redis is not None
        while True:
            try:
                async with self._redis.pubsub() as pubsub:
                    await pubsub.subscribe(CHANNEL)
                    if self.state != "redis":
                        log.info("live announcements: Redis connected")
                    self.state = "redis"
                    async for message in pubsub.listen():
                        if message.get("type") == "message":
                            self._wake(*_heard(message["data"]))
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # noqa: BLE001 - any Redis failure: poll and retry
                if self.state == "redis":
                    log.warning("live announcements: Redis lost (%s); pages poll", exc)
                self.state = "redis unavailable"
                await asyncio.sleep(RETRY_S)

    def announce(self, ids: Iterable[int], look: bool = False) -> None:
        """Wake these participants' streams on every worker; callable from any thread.
        ``look``: what changed is not an event (a partner's link closed), so the streams
        look at everything again, where a wake-up otherwise reads only the new events."""
        wanted = [int(i) for i in ids]
        if not wanted or self._loop is None:
            return
        try:  # one hand-over to the loop, not two: each wakes it from another thread
            self._loop.call_soon_threadsafe(self._announced, wanted, look)
        except RuntimeError:  # the loop has closed: the worker is stopping
            return

    def _announced(self, ids: list[int], look: bool) -> None:
        """In the loop: wake this worker's streams, and publish to the others."""
        self._wake(ids, look)
        if self._redis is not None and self.state == "redis":
            payload = (LOOK if look else "") + ",".join(map(str, ids))
            task = asyncio.ensure_future(self._publish(payload))
            self._publishing.add(task)  # held until done: the loop keeps only a weak reference
            task.add_done_callback(self._publishing.discard)

    async def _publish(self, payload: str) -> None:
        assert self._redis is not None
        try:
            await self._redis.publish(CHANNEL, payload)
        except Exception as exc:  # noqa: BLE001 - the listener notices and reports the loss
            log.debug("live announcement not published: %s", exc)

    def _wake(self, ids: Iterable[int], look: bool = False) -> None:
        for pid in ids:
            for waiter in self._waiting.get(pid, ()):
                waiter.look = waiter.look or look
                waiter.set()

    async def wait(self, participant_id: int, timeout: float) -> str | None:
        """Until an announcement for this participant (``NEWS``, or ``LOOK_AGAIN`` where
        what changed is not an event), or ``timeout`` seconds (None)."""
        waiter = _Waiter()
        self._waiting[participant_id].add(waiter)
        try:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(waiter.wait(), timeout)
            if not waiter.is_set():
                return None
            return LOOK_AGAIN if waiter.look else NEWS
        finally:
            waiting = self._waiting[participant_id]
            waiting.discard(waiter)
            if not waiting:
                del self._waiting[participant_id]


NEWS = "news"
LOOK_AGAIN = "look again"


class _Waiter(asyncio.Event):
    """A waiting stream's wake-up, and whether it is to look at everything again."""

    def __init__(self) -> None:
        super().__init__()
        self.look = False


def _heard(data: bytes | str) -> tuple[list[int], bool]:
    """The ids of a published announcement, and whether the streams are to look again."""
    text = data.decode() if isinstance(data, bytes) else data
    look = text.startswith(LOOK)
    text = text.removeprefix(LOOK)
    return [int(part) for part in text.split(",") if part.strip().isdigit()], look


announcer = Announcer()
"""The worker's announcer (started by the app's lifespan)."""
