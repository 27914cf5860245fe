"""Sentence-BERT micro-batching across concurrent requests, with an LRU cache of captions.

Each request that needs caption tokens (from a route thread, or awaiting on the event loop)
hands its texts, and what to do with their tokens, to one ``EncodeBatcher``. A single
worker thread takes what is waiting (under load after at most ``max_wait_s`` for more
to arrive, or as soon as ``max_batch`` texts wait), encodes it in one call, runs the
follow-ups, and wakes the callers. While it encodes, new requests queue
up, so under load batches grow by themselves; a lone request (the previous batch held one
text) is encoded at once, without waiting for company. Repeated captions are answered from
the cache without encoding.

Batches are shared fairly among clients (an API key or an address): each batch serves the
clients least recently served first, at most ``max_per_client`` texts each per turn, and
holds at most ``max_batch_chars`` characters, so one batch stays short and a client's flood
of long captions is encoded over many batches while others' requests join the next one.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.services.assets.lru import LruCache

log = logging.getLogger(__name__)

Encode = Callable[[list[str]], np.ndarray]


@dataclass(frozen=True)
class FollowUp:
    """Work on a caller's tokens, done on the worker thread right after the encode (the
    listener). The follow-ups of one batch with the same ``run`` and ``key`` are done in one
    call: ``run(key, [(arg, tokens (n_i, d)), ...])`` returns one result per pair."""

    run: Callable[[Hashable, list[tuple[Any, np.ndarray]]], list[Any]]
    key: Hashable
    arg: Any


@dataclass(frozen=True)
class BatchingConfig:
    """How captions are batched and cached (service tuning, not a paper value)."""

    max_batch: int = 64
    """Most texts in one encode call (MiniLM's CPU throughput flattens out around here)."""
    max_batch_chars: int = 1024
    """Most characters in one encode call (a batch costs about its padded length): a batch
    of long captions stays short, so a request arriving meanwhile soon has its turn."""
    max_per_client: int = 16
    """Most texts of one client in a batch while other clients' texts fit in it too."""
    max_wait_s: float = 0.002
    """Longest a text waits for company before its batch is encoded; only under load (the
    previous batch held several texts), so a lone client never waits."""
    cache_size: int = 4096
    """Captions remembered (each costs a (3,) float32 token and the text)."""
    warmup_batch: int = 32
    """Texts encoded once at start so the first real batch of that size is not slow."""


@dataclass
class _Pending:
    texts: list[str]
    found: list[np.ndarray | None]  # cached or encoded rows; None where still to encode
    then: FollowUp | None = None
    client: Hashable = None  # whose request: batches are shared fairly among clients
    tell: Callable[[], object] | None = None  # besides ``done``: wakes an asyncio caller
    done: threading.Event = field(default_factory=threading.Event)
    result: Any = None
    error: BaseException | None = None

    missing: list[int] = field(init=False)  # indices of the texts to encode, in order
    taken: int = 0  # how many of ``missing`` a batch has taken so far
    last_turn: int = -1  # the turn that last took texts of this request (-1: none yet)

    def __post_init__(self) -> None:
        self.missing = [i for i, row in enumerate(self.found) if row is None]

    @property
    def to_encode(self) -> int:
        """Texts no batch has taken yet."""
        return len(self.missing) - self.taken

    @property
    def next_text(self) -> str:
        return self.texts[self.missing[self.taken]]

    def finish(self) -> None:
        self.done.set()
        if self.tell is not None:
            self.tell()


@dataclass
class _Room:
    """What is left in a batch being formed: at most ``max_texts`` texts and ``max_chars``
    characters, but always the first text, however long."""

    max_texts: int
    max_chars: int
    texts: int = 0
    chars: int = 0
    full: bool = False

    def fits(self, text: str) -> bool:
        """Whether ``text`` fits; if it does, it is counted in; if not, the batch is full."""
        if self.texts and (self.texts >= self.max_texts or self.chars + len(text) > self.max_chars):
            self.full = True
            return False
        self.texts, self.chars = self.texts + 1, self.chars + len(text)
        return True


class EncodeBatcher:
    """One encode call for many waiting requests; thread-safe.

    Every call into the model runs on the batcher's one worker thread: the encode, and a
    caller's ``FollowUp`` on its tokens (the listener), batched like the encode. Torch run
    from many threads is slow here (each thread keeps its own pool of intra-op threads, and
    they compete for two cores), and a follow-up in the same turn costs no second wait.

    Args:
        encode: texts -> tokens, (n, d); called only from the batcher's worker thread.

    Example:
        >>> b = EncodeBatcher(lambda t: np.ones((len(t), 3), np.float32))
        >>> b.embed(["a cat", "a truck"]).shape
        (2, 3)
    """

    def __init__(self, encode: Encode, config: BatchingConfig | None = None) -> None:
        self.encode, self.config = encode, config or BatchingConfig()
        self._cache: LruCache[str, np.ndarray] = LruCache(self.config.cache_size)
        self._queue: list[_Pending] = []
        self._cond = threading.Condition()
        self._worker: threading.Thread | None = None
        self._last_batch_size = 0
        self._turns = 0  # turns taken so far: a turn takes one client's texts for a batch
        self._last_turn: dict[Hashable, int] = {}  # client waiting -> the turn that last served it
        self.encode_calls = 0
        """Encode calls made so far (a batch of many requests counts once)."""
        self.cache_hits = 0

    # --- callers ------------------------------------------------------------------------

    def embed(self, texts: Sequence[str], client: Hashable = None) -> np.ndarray:
        """Tokens of ``texts``, (n, d) float32, in order; raises what ``encode`` raised.

        ``client`` (an API key, an address) is whom the batcher shares batches fairly among.
        """
        pending = self._pending(texts, None, client)
        if pending.to_encode == 0:  # all cached and nothing to run: no trip to the worker
            return _stack(pending.found)
        return self._wait(self._submit(pending))

    def embed_then(self, texts: Sequence[str], then: FollowUp, client: Hashable = None) -> Any:
        """The result of ``then`` on the tokens of ``texts``, done on the worker thread;
        raises what ``encode`` or ``then.run`` raised."""
        return self._wait(self._submit(self._pending(texts, then, client)))

    async def embed_async(self, texts: Sequence[str], client: Hashable = None) -> np.ndarray:
        """``embed`` for an asyncio caller: the event loop waits, no thread does."""
        pending = self._pending(texts, None, client)
        if pending.to_encode == 0:
            return _stack(pending.found)
        result: np.ndarray = await self._wait_async(pending)
        return result

    async def embed_then_async(
        self, texts: Sequence[str], then: FollowUp, client: Hashable = None
    ) -> Any:
        """``embed_then`` for an asyncio caller: the event loop waits, no thread does."""
        return await self._wait_async(self._pending(texts, then, client))

    @property
    def waiting(self) -> int:
        """Texts queued that no batch has taken yet."""
        with self._cond:
            return sum(p.to_encode for p in self._queue)

    def warm_up(self) -> None:
        """Encode a batch of the configured size once, on the worker thread."""
        n = self.config.warmup_batch
        texts = [f"warm up sentence number {i}" for i in range(n)]
        self._wait(self._submit(_Pending(texts, [None] * n)))

    def _pending(self, texts: Sequence[str], then: FollowUp | None, client: Hashable) -> _Pending:
        texts = list(texts)
        if not texts:
            raise ValueError("no texts to embed")
        found = [self._cache.get(text) for text in texts]
        with self._cond:
            self.cache_hits += sum(row is not None for row in found)
        return _Pending(texts, found, then, client)

    def _submit(self, pending: _Pending) -> _Pending:
        with self._cond:
            self._ensure_worker()
            self._queue.append(pending)
            self._cond.notify()
        return pending

    @staticmethod
    def _wait(pending: _Pending) -> Any:
        pending.done.wait()
        return _result(pending)

    async def _wait_async(self, pending: _Pending) -> Any:
        loop = asyncio.get_running_loop()
        woken = asyncio.Event()
        pending.tell = lambda: loop.call_soon_threadsafe(woken.set)  # before the worker sees it
        self._submit(pending)
        await woken.wait()
        return _result(pending)

    # --- the worker -----------------------------------------------------------------------

    def _ensure_worker(self) -> None:
        if self._worker is None or not self._worker.is_alive():
            self._worker = threading.Thread(target=self._loop, name="encode-batcher", daemon=True)
            self._worker.start()

    def _loop(self) -> None:
        while True:
            batch = self._next_batch()
            self._run(batch)

    def _next_batch(self) -> list[_Chunk]:
        """Wait for work, then (under load) up to ``max_wait_s`` more for company; take a
        fair batch."""
        cfg = self.config
        with self._cond:
            while not self._queue:
                self._cond.wait()
            if self._last_batch_size > 1:
                self._cond.wait_for(
                    lambda: sum(p.to_encode for p in self._queue) >= cfg.max_batch,
                    cfg.max_wait_s,
                )
            return self._take()

    def _take(self) -> list[_Chunk]:
        """Texts for one batch, in turns until it is full: each turn goes to the client
        served least recently (a new one first; of those, the one with fewest texts waiting)
        and takes up to ``max_per_client`` of its texts, from its requests in the same order.
        The requests with nothing left to encode (cached texts, a follow-up to run) come
        along. Called with the lock held."""
        cfg = self.config
        taken: dict[int, _Chunk] = {id(p): (p, []) for p in self._queue if not p.to_encode}
        room = _Room(cfg.max_batch, cfg.max_batch_chars)
        while not room.full:
            by_client: dict[Hashable, list[_Pending]] = {}
            for p in self._queue:
                if p.to_encode:
                    by_client.setdefault(p.client, []).append(p)
            if not by_client:
                break
            client = min(
                by_client,
                key=lambda c: (self._last_turn.get(c, -1), sum(p.to_encode for p in by_client[c])),
            )
            self._turns += 1
            turn = 0
            for p in sorted(by_client[client], key=lambda p: (p.last_turn, p.to_encode)):
                while p.to_encode and turn < cfg.max_per_client and room.fits(p.next_text):
                    taken.setdefault(id(p), (p, []))[1].append(p.missing[p.taken])
                    p.taken, p.last_turn, turn = p.taken + 1, self._turns, turn + 1
            if not turn:  # the batch is full
                break
            self._last_turn[client] = self._turns
        self._queue = [p for p in self._queue if p.to_encode]
        waiting = {p.client for p in self._queue}
        self._last_turn = {c: n for c, n in self._last_turn.items() if c in waiting}
        self._last_batch_size = room.texts
        return list(taken.values())

    def _run(self, batch: list[_Chunk]) -> None:
        unique = sorted({p.texts[i] for p, rows in batch for i in rows})
        try:
            fresh = self._encode(unique)
        except Exception as exc:  # handed to every caller of this batch, the loop goes on
            self._fail([p for p, _ in batch], exc)
            return
        follow: dict[tuple[object, Hashable], list[tuple[_Pending, FollowUp]]] = {}
        complete = []
        for p, rows in batch:
            for i in rows:
                p.found[i] = fresh[p.texts[i]]
            if p.to_encode or p.done.is_set():  # more to come in a later batch, or failed
                continue
            complete.append(p)
            try:
                p.result = _stack(p.found)
            except Exception as exc:
                p.error = exc
                continue
            if p.then is not None:
                follow.setdefault((p.then.run, p.then.key), []).append((p, p.then))
        for group in follow.values():
            then = group[0][1]
            try:
                results = then.run(then.key, [(job.arg, p.result) for p, job in group])
                for (p, _), result in zip(group, results, strict=True):
                    p.result = result
            except Exception as exc:  # every caller of the failed follow-up hears of it
                for p, _ in group:
                    p.error = exc
        for p in complete:
            p.finish()

    def _fail(self, failed: list[_Pending], exc: BaseException) -> None:
        """Hand ``exc`` to the callers of ``failed``, and drop what they still had queued."""
        with self._cond:
            self._queue = [p for p in self._queue if all(p is not f for f in failed)]
        for p in failed:
            if not p.done.is_set():
                p.error = exc
                p.finish()

    def _encode(self, texts: list[str]) -> dict[str, np.ndarray]:
        if not texts:
            return {}
        tokens = np.asarray(self.encode(texts), dtype=np.float32)  # (u, d)
        if tokens.ndim != 2 or len(tokens) != len(texts):
            raise ValueError(f"encode must return ({len(texts)}, d), got {tokens.shape}")
        self.encode_calls += 1
        for text, row in zip(texts, tokens, strict=True):
            self._cache.put(text, row)
        return dict(zip(texts, tokens, strict=True))


_Chunk = tuple[_Pending, list[int]]
"""A request and the indices of its texts that one batch encodes."""


def _stack(rows: Sequence[np.ndarray | None]) -> np.ndarray:
    return np.stack(rows).astype(np.float32)  # type: ignore[arg-type]  # (n, d)


def _result(pending: _Pending) -> Any:
    if pending.error is not None:
        raise pending.error
    return pending.result
