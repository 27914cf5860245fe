"""Wake-ups for the pages' event streams: "something happened to participant N". The
database is the truth; an announcement may carry the events it tells of (``Announced``,
each with the pair's event before it), and a stream sends them without reading the
database only where they continue from the last event it sent. A lost announcement costs
only latency (every stream also re-reads on a timer).

A stream follows its participant's announcements for as long as it is open
(``Announcer.follow``): one that comes while the stream reads or sends waits for its next
wait, none is lost between two. Within a worker the announcer wakes the following streams
at once; across worker processes and hosts it publishes the announcement on a Redis channel
(``PROTOCOMM_REDIS_URL``) that every worker subscribes to. Without Redis, or while it is
unreachable, the streams poll (``POLL_S``) and ``state`` says so on /health.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import secrets
from collections import defaultdict
from collections.abc import AsyncIterator, Iterable, Sequence
from dataclasses import dataclass

import redis.asyncio as aioredis

log = logging.getLogger(__name__)

CHANNEL = "protocomm:live"
POLL_S = 1.0
"""How often a stream re-reads the database when announcements cannot cross workers."""
IDLE_S = 10.0
"""How often a stream re-reads it anyway while Redis carries the announcements."""
RETRY_S = 2.0


@dataclass(frozen=True)
class Announced:
    """An event as the pages' stream sends it: no content, only what happened. ``after``:
    the pair's event before it (read under the pair's lock), where an announcement carries
    it; None where the database was read."""

    seq: int
    kind: str
    round: int | None
    after: int | None = None


class Announcer:
    """One per worker process: the following streams by participant id, and the Redis link."""

    def __init__(self) -> None:
        self._following: defaultdict[int, set[Follower]] = defaultdict(set)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._redis: aioredis.Redis | None = None
        self._task: asyncio.Task[None] | None = None
        self._publishing: set[asyncio.Future[None]] = set()
        self._origin = secrets.token_hex(8)
        """This announcer's mark on what it publishes: its own, heard back, it told already."""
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
                            origin, heard = _heard(message["data"])
                            if heard is not None and origin != self._origin:
                                self._tell(heard)
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # noqa: BLE001 - any Redis failure: poll and retry
                if self.state == "redis":
                    log.warning("live announcements: Redis lost (%s); pages poll", exc)
                self.state = "redis unavailable"
                await asyncio.sleep(RETRY_S)

    def announce(
        self,
        ids: Iterable[int],
        look: bool = False,
        events: Sequence[Announced] = (),
        quiet: Iterable[int] = (),
    ) -> None:
        """Wake these participants' streams on every worker; callable from any thread.
        ``look``: what changed is not an event (a partner's link closed), so the streams
        look at everything again, where a wake-up otherwise reads only the new events.
        ``events``: the events told of, each with its ``after``; ``quiet``: participants
        whose streams keep them without waking (the mover, whose page shows its move)."""
        told = _Told([int(i) for i in ids], [int(i) for i in quiet], look, tuple(events))
        if not (told.wake or told.quiet) or self._loop is None:
            return
        try:  # one hand-over to the loop, not two: each wakes it from another thread
            self._loop.call_soon_threadsafe(self._announced, told)
        except RuntimeError:  # the loop has closed: the worker is stopping
            return

    def _announced(self, told: _Told) -> None:
        """In the loop: tell this worker's streams, and publish to the others."""
        self._tell(told)
        if self._redis is not None and self.state == "redis":
            task = asyncio.ensure_future(self._publish(told.payload(self._origin)))
            self._publishing.add(task)  # held until done: the loop keeps only a weak reference
            task.add_done_callback(self._publishing.discard)

    async def _publish(self, payload: str) -> None:
        assert self._redis is not None
        try:
            await self._redis.publish(CHANNEL, payload)
        except Exception as exc:  # noqa: BLE001 - the listener notices and reports the loss
            log.debug("live announcement not published: %s", exc)

    def _tell(self, told: _Told) -> None:
        for pid in told.wake:
            for follower in self._following.get(pid, ()):
                follower.tell(told.events, wake=True, look=told.look)
        for pid in told.quiet:
            for follower in self._following.get(pid, ()):
                follower.tell(told.events, wake=False, look=False)

    @contextlib.asynccontextmanager
    async def follow(self, participant_id: int) -> AsyncIterator[Follower]:
        """A stream's announcements while it is open. Its first wait returns at once and
        tells nothing (``events`` None): what came before it began is for the database."""
        follower = Follower()
        self._following[participant_id].add(follower)
        try:
            yield follower
        finally:
            following = self._following[participant_id]
            following.discard(follower)
            if not following:
                del self._following[participant_id]


NEWS = "news"
LOOK_AGAIN = "look again"


@dataclass(frozen=True)
class Woken:
    """What a follower's wait brought: ``NEWS`` or ``LOOK_AGAIN`` (what changed is not an
    event), and the events told of since the last wait, in order (None: not all of them
    were told, read the database)."""

    why: str
    events: list[Announced] | None


class Follower:
    """One open stream's wake-ups, kept between its waits."""

    def __init__(self) -> None:
        self._woken = asyncio.Event()
        self._woken.set()  # the first wait reads the database: what came before following
        self._look = False
        self._told: dict[int, Announced] | None = None  # None: not all told since the last wait

    def tell(self, events: Sequence[Announced], wake: bool, look: bool) -> None:
        if not events:  # a wake-up that tells nothing: the database has it
            self._told = None if wake else self._told
        elif self._told is not None:
            self._told.update((event.seq, event) for event in events)
        if wake:
            self._look = self._look or look
            self._woken.set()

    async def wait(self, timeout: float) -> Woken | None:
        """Until an announcement wakes this stream (or one has since its last wait), or
        ``timeout`` seconds (None)."""
        if not self._woken.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._woken.wait(), timeout)
        told, self._told = self._told, {}
        if not self._woken.is_set():
            return None
        look, self._look = self._look, False
        self._woken.clear()
        events = None if told is None else [told[seq] for seq in sorted(told)]
        return Woken(LOOK_AGAIN if look else NEWS, events)


def continuing(events: Sequence[Announced] | None, last: int) -> list[Announced] | None:
    """The told ``events`` a stream that sent everything up to ``last`` has not sent, where
    each continues from the one before (its ``after``); None where one does not: an event
    between them was not told (the stream reads the database)."""
    if events is None:
        return None
    new: list[Announced] = []
    for event in events:
        if event.seq <= last:
            continue  # sent already
        if event.after != last:
            return None
        new.append(event)
        last = event.seq
    return new


@dataclass(frozen=True)
class _Told:
    """One announcement: whom it wakes, whom it tells quietly, and what."""

    wake: list[int]
    quiet: list[int]
    look: bool
    events: tuple[Announced, ...]

    def payload(self, origin: str) -> str:
        """As published (``origin``: the announcer's mark)."""
        rows = [[e.after, e.seq, e.kind, e.round] for e in self.events]
        body = {"wake": self.wake, "quiet": self.quiet, "look": self.look, "events": rows}
        return json.dumps({"from": origin, **body})


def _heard(data: bytes | str) -> tuple[str | None, _Told | None]:
    """A published announcement and its announcer's mark (None, logged: not one of ours)."""
    try:
        body = json.loads(data)
        events = tuple(
            Announced(int(seq), str(kind), None if r is None else int(r), int(after))
            for after, seq, kind, r in body["events"]
        )
        wake = [int(i) for i in body["wake"]]
        told = _Told(wake, [int(i) for i in body["quiet"]], bool(body["look"]), events)
        return str(body["from"]), told
    except (ValueError, TypeError, KeyError) as exc:
        log.warning("live announcements: not one of ours on %s (%s)", CHANNEL, exc)
        return None, None


announcer = Announcer()
"""The worker's announcer (started by the app's lifespan)."""
