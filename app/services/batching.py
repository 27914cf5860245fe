"""Sentence-BERT micro-batching across concurrent requests, with an LRU cache of captions.

Each request that needs caption tokens (from a route thread, or awaiting on the event loop)
hands its texts, and what to do with their tokens, to one ``EncodeBatcher``. A single
worker thread takes everything waiting (under load after at most ``max_wait_s`` for more
to arrive, or as soon as ``max_batch`` texts wait), encodes it in one call, runs the
follow-ups, and wakes the callers. While it encodes, new requests queue
up, so under load batches grow by themselves; a lone request (the previous batch held one
text) is encoded at once, without waiting for company. Repeated captions are answered from
the cache without encoding.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.services.lru import LruCache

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
    found: list[np.ndarray | None]  # cached rows; None where the text must be encoded
    then: FollowUp | None = None
    tell: Callable[[], object] | None = None  # besides ``done``: wakes an asyncio caller
    done: threading.Event = field(default_factory=threading.Event)
    result: Any = None
    error: BaseException | None = None

    to_encode: int = field(init=False)  # texts missing from the cache

    def __post_init__(self) -> None:
        self.to_encode = sum(row is None for row in self.found)

    def finish(self) -> None:
        self.done.set()
        if self.tell is not None:
            self.tell()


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
        self.encode_calls = 0
        """Encode calls made so far (a batch of many requests counts once)."""
        self.cache_hits = 0

    # --- callers ------------------------------------------------------------------------

    def embed(self, texts: Sequence[str]) -> np.ndarray:
        """Tokens of ``texts``, (n, d) float32, in order; raises what ``encode`` raised."""
        pending = self._pending(texts, None)
        if pending.to_encode == 0:  # all cached and nothing to run: no trip to the worker
            return _stack(pending.found)
        return self._wait(self._submit(pending))

    def embed_then(self, texts: Sequence[str], then: FollowUp) -> Any:
        """The result of ``then`` on the tokens of ``texts``, done on the worker thread;
        raises what ``encode`` or ``then.run`` raised."""
        return self._wait(self._submit(self._pending(texts, then)))

    async def embed_async(self, texts: Sequence[str]) -> np.ndarray:
        """``embed`` for an asyncio caller: the event loop waits, no thread does."""
        pending = self._pending(texts, None)
        if pending.to_encode == 0:
            return _stack(pending.found)
        result: np.ndarray = await self._wait_async(pending)
        return result

    async def embed_then_async(self, texts: Sequence[str], then: FollowUp) -> Any:
        """``embed_then`` for an asyncio caller: the event loop waits, no thread does."""
        return await self._wait_async(self._pending(texts, then))

    def warm_up(self) -> None:
        """Encode a batch of the configured size once, on the worker thread."""
        n = self.config.warmup_batch
        texts = [f"warm up sentence number {i}" for i in range(n)]
        self._wait(self._submit(_Pending(texts, [None] * n)))

    def _pending(self, texts: Sequence[str], then: FollowUp | None) -> _Pending:
        texts = list(texts)
        if not texts:
            raise ValueError("no texts to embed")
        found = [self._cache.get(text) for text in texts]
        with self._cond:
            self.cache_hits += sum(row is not None for row in found)
        return _Pending(texts, found, then)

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

    def _next_batch(self) -> list[_Pending]:
        """Wait for work, then (under load) up to ``max_wait_s`` more for company; take up to
        max_batch texts to encode."""
        cfg = self.config
        with self._cond:
            while not self._queue:
                self._cond.wait()
            if self._last_batch_size > 1:
                self._cond.wait_for(
                    lambda: sum(p.to_encode for p in self._queue) >= cfg.max_batch,
                    cfg.max_wait_s,
                )
            batch: list[_Pending] = []
            size = 0
            while self._queue and (not batch or size + self._queue[0].to_encode <= cfg.max_batch):
                item = self._queue.pop(0)
                batch.append(item)
                size += item.to_encode
            self._last_batch_size = size
            return batch

    def _run(self, batch: list[_Pending]) -> None:
        unique = sorted(
            {t for p in batch for t, row in zip(p.texts, p.found, strict=True) if row is None}
        )
        try:
            fresh = self._encode(unique)
        except Exception as exc:  # handed to every caller of this batch, the loop goes on
            for p in batch:
                p.error = exc
                p.finish()
            return
        follow: dict[tuple[object, Hashable], list[tuple[_Pending, FollowUp]]] = {}
        for p in batch:
            try:
                rows = zip(p.texts, p.found, strict=True)
                p.result = _stack([fresh[t] if row is None else row for t, row in rows])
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
        for p in batch:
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


def _stack(rows: Sequence[np.ndarray | None]) -> np.ndarray:
    return np.stack(rows).astype(np.float32)  # type: ignore[arg-type]  # (n, d)


def _result(pending: _Pending) -> Any:
    if pending.error is not None:
        raise pending.error
    return pending.result
