"""Sentence-BERT micro-batching across concurrent requests, with an LRU cache of captions.

The service's routes run in a thread pool; each request that needs caption tokens hands its
texts to one ``EncodeBatcher``. A single worker thread takes everything waiting (under
load after at most ``max_wait_s`` for more to arrive, or as soon as ``max_batch`` texts
wait), encodes it in one call, and wakes the callers. While it encodes, new requests queue
up, so under load batches grow by themselves; a lone request (the previous batch held one
text) is encoded at once, without waiting for company. Repeated captions are answered from
the cache without encoding.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)

Encode = Callable[[list[str]], np.ndarray]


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
    done: threading.Event = field(default_factory=threading.Event)
    tokens: np.ndarray | None = None
    error: BaseException | None = None


class EncodeBatcher:
    """One encode call for many waiting requests; thread-safe.

    Args:
        encode: texts -> tokens, (n, d); called only from the batcher's worker thread.

    Example:
        >>> b = EncodeBatcher(lambda t: np.ones((len(t), 3), np.float32))
        >>> b.embed(["a cat", "a truck"]).shape
        (2, 3)
    """

    def __init__(self, encode: Encode, config: BatchingConfig | None = None) -> None:
        self.encode, self.config = encode, config or BatchingConfig()
        self._cache: OrderedDict[str, np.ndarray] = OrderedDict()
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
        texts = list(texts)
        if not texts:
            raise ValueError("no texts to embed")
        found = self._cached(texts)
        missing = sorted({t for t, row in zip(texts, found, strict=True) if row is None})
        fresh = dict(zip(missing, self._submit(missing), strict=True)) if missing else {}
        rows = [row if row is not None else fresh[t] for t, row in zip(texts, found, strict=True)]
        return np.stack(rows).astype(np.float32)  # (n, d)

    def warm_up(self) -> None:
        """Encode a batch of the configured size once, outside the cache."""
        n = self.config.warmup_batch
        self.encode([f"warm up sentence number {i}" for i in range(n)])

    def _cached(self, texts: list[str]) -> list[np.ndarray | None]:
        with self._cond:
            rows = []
            for text in texts:
                row = self._cache.get(text)
                if row is not None:
                    self._cache.move_to_end(text)
                    self.cache_hits += 1
                rows.append(row)
            return rows

    def _submit(self, texts: list[str]) -> np.ndarray:
        pending = _Pending(texts)
        with self._cond:
            self._ensure_worker()
            self._queue.append(pending)
            self._cond.notify()
        pending.done.wait()
        if pending.error is not None:
            raise pending.error
        assert pending.tokens is not None
        return pending.tokens  # (len(texts), d)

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
        max_batch."""
        cfg = self.config
        with self._cond:
            while not self._queue:
                self._cond.wait()
            if self._last_batch_size > 1:
                self._cond.wait_for(
                    lambda: sum(len(p.texts) for p in self._queue) >= cfg.max_batch,
                    cfg.max_wait_s,
                )
            batch: list[_Pending] = []
            size = 0
            while self._queue and (not batch or size + len(self._queue[0].texts) <= cfg.max_batch):
                item = self._queue.pop(0)
                batch.append(item)
                size += len(item.texts)
            self._last_batch_size = size
            return batch

    def _run(self, batch: list[_Pending]) -> None:
        unique = sorted({t for p in batch for t in p.texts})
        try:
            tokens = np.asarray(self.encode(unique), dtype=np.float32)  # (u, d)
            if tokens.ndim != 2 or len(tokens) != len(unique):
                raise ValueError(f"encode must return ({len(unique)}, d), got {tokens.shape}")
        except Exception as exc:  # handed to every caller of this batch, the loop goes on
            for p in batch:
                p.error = exc
                p.done.set()
            return
        self.encode_calls += 1
        index = {t: i for i, t in enumerate(unique)}
        with self._cond:
            for text, row in zip(unique, tokens, strict=True):
                self._cache[text] = row
                self._cache.move_to_end(text)
            while len(self._cache) > self.config.cache_size:
                self._cache.popitem(last=False)
        for p in batch:
            p.tokens = tokens[[index[t] for t in p.texts]]
            p.done.set()
