"""The live announcer (app.services.game.live) in one worker's event loop, and through a
real Redis between two announcers as between two workers: a stream follows its
participant's announcements for as long as it is open, so one that comes while it is busy
waits for its next wait; told events are sent without a read only where each continues
from the last one sent."""

from __future__ import annotations

import asyncio
import time

import pytest
import redis

from app.services.game.live import (
    LOOK_AGAIN,
    NEWS,
    Announced,
    Announcer,
    _heard,
    _Told,
    continuing,
)

REDIS_URL = "redis://127.0.0.1:6379/0"


def event(seq: int, after: int, kind: str = "message") -> Announced:
    return Announced(seq, kind, 0, after=after)


def test_told_events_are_sent_only_where_each_continues_from_the_last() -> None:
    told = [event(5, 4), event(7, 5, "read")]
    assert continuing(told, 4) == told
    assert continuing(told, 5) == [told[1]]  # 5 was sent already
    assert continuing(told, 7) == []
    assert continuing(told, 3) is None  # 4 was not told: read the database
    assert continuing([event(5, 4), event(9, 8)], 4) is None  # 6 to 8 were not told
    assert continuing(None, 4) is None
    assert continuing([Announced(5, "message", 0)], 4) is None  # read, not told: no after


def test_an_announcement_while_the_stream_is_busy_waits_for_its_next_wait() -> None:
    async def scenario() -> None:
        announcer = Announcer()
        await announcer.start(None)
        async with announcer.follow(1) as follower:
            first = await follower.wait(5)  # at once: what came before is for the database
            assert first is not None and first.why == NEWS and first.events is None
            # The stream is busy (reading, sending): nobody waits when these come.
            announcer.announce([1], events=[event(5, 4)])
            announcer.announce([2], events=[event(6, 5, "read")], quiet=[1])
            await asyncio.sleep(0.01)
            woken = await follower.wait(5)
            assert woken is not None and woken.why == NEWS
            assert woken.events == [event(5, 4), event(6, 5, "read")]
            assert await follower.wait(0.05) is None  # nothing since
            # Quiet only (the mover's own move): kept, no wake-up.
            announcer.announce([2], events=[event(8, 6)], quiet=[1])
            await asyncio.sleep(0.01)
            assert await follower.wait(0.05) is None
            # A wake-up that tells nothing: the database has it.
            announcer.announce([1], events=[event(9, 8)])
            announcer.announce([1])
            await asyncio.sleep(0.01)
            woken = await follower.wait(5)
            assert woken is not None and woken.events is None
            announcer.announce([1], look=True)
            await asyncio.sleep(0.01)
            woken = await follower.wait(5)
            assert woken is not None and woken.why == LOOK_AGAIN
        announcer.announce([1])  # nobody follows: nothing kept
        await asyncio.sleep(0.01)
        assert not announcer._following
        await announcer.stop()

    asyncio.run(scenario())


def test_an_announcement_crosses_workers_through_redis_with_its_events() -> None:
    try:
        redis.Redis.from_url(REDIS_URL, socket_connect_timeout=1).ping()
    except redis.ConnectionError:
        pytest.skip("no Redis on 127.0.0.1:6379")

    async def scenario() -> None:
        here, there = Announcer(), Announcer()
        await here.start(REDIS_URL)
        await there.start(REDIS_URL)
        deadline = time.monotonic() + 10
        while "redis" not in (here.state, there.state) or here.state != there.state:
            assert time.monotonic() < deadline, (here.state, there.state)
            await asyncio.sleep(0.05)
        async with there.follow(41) as partner, there.follow(42) as mover:
            await partner.wait(1)
            await mover.wait(1)
            here.announce([41], events=[event(12, 11)], quiet=[42])
            woken = await partner.wait(5)
            assert woken is not None and woken.events == [event(12, 11)]
            here.announce([42], events=[event(13, 12, "read")])
            woken = await mover.wait(5)  # the quiet one first, then the one that woke it
            assert woken is not None and woken.events == [event(12, 11), event(13, 12, "read")]
        async with here.follow(43) as local:
            await local.wait(1)
            here.announce([43], events=[event(20, 19)])
            woken = await local.wait(5)  # told at once, in the worker
            assert woken is not None and woken.events == [event(20, 19)]
            assert await local.wait(0.5) is None  # and not again when Redis brings it back
        await here.stop()
        await there.stop()

    asyncio.run(scenario())


def test_a_published_announcement_reads_back_and_a_foreign_one_is_ignored() -> None:
    told = _Told([3], [4], True, (event(7, 6), Announced(8, "away", None, after=7)))
    assert _heard(told.payload("w1")) == ("w1", told)
    assert _heard(told.payload("w1").encode()) == ("w1", told)
    for foreign in ("3,4", "look:3", "{}", '{"wake": "x"}', b"\xff"):
        assert _heard(foreign) == (None, None)
