"""The Sentence-BERT micro-batcher: same tokens as a direct encode, fewer encode calls under
concurrency, an LRU cache of captions, errors handed to the callers of the failed batch."""

from __future__ import annotations

import asyncio
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import anyio.to_thread
import httpx
import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from app.services.assets.batching import BatchingConfig, EncodeBatcher, FollowUp


class Counting:
    """The real embedder's encode, counting calls and texts."""

    def __init__(self, embedder: object) -> None:
        self.embedder, self.calls, self.sizes = embedder, 0, []
        self.lock = threading.Lock()

    def __call__(self, texts: list[str]) -> np.ndarray:
        with self.lock:
            self.calls += 1
            self.sizes.append(len(texts))
        return np.asarray(self.embedder.embed(texts))  # type: ignore[attr-defined]


CAPTIONS = [f"a small {w} on the {p}" for w in ("cat", "dog", "truck", "ship") for p in "abcdefgh"]


def test_tokens_equal_a_direct_encode(embedder: object) -> None:
    batcher = EncodeBatcher(Counting(embedder))
    direct = np.asarray(embedder.embed(CAPTIONS[:5]))  # type: ignore[attr-defined]
    got = batcher.embed(CAPTIONS[:5])
    assert got.shape == (5, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, direct, atol=1e-5)
    again = batcher.embed([CAPTIONS[4], CAPTIONS[0], CAPTIONS[4]])  # order and repeats kept
    np.testing.assert_allclose(again, direct[[4, 0, 4]], atol=1e-5)


def test_concurrent_requests_share_encode_calls(embedder: object) -> None:
    encode = Counting(embedder)
    batcher = EncodeBatcher(encode, BatchingConfig(max_batch=64, max_wait_s=0.02))
    barrier = threading.Barrier(len(CAPTIONS))

    def one(caption: str) -> np.ndarray:
        barrier.wait()
        return batcher.embed([caption])[0]

    with ThreadPoolExecutor(len(CAPTIONS)) as pool:
        tokens = np.stack(list(pool.map(one, CAPTIONS)))  # (32, 3)
    assert encode.calls < len(CAPTIONS) / 2, encode.sizes  # many requests per encode
    assert sum(encode.sizes) == len(CAPTIONS)
    np.testing.assert_allclose(tokens, np.asarray(embedder.embed(CAPTIONS)), atol=1e-5)  # type: ignore[attr-defined]


def test_a_lone_request_does_not_wait_for_company(embedder: object) -> None:
    # A wait of a minute would only be spent if the batcher waited for company at low load.
    batcher = EncodeBatcher(Counting(embedder), BatchingConfig(max_wait_s=60.0))
    for caption in CAPTIONS[:3]:  # one at a time, as a single client sends them
        with ThreadPoolExecutor(1) as pool:
            assert pool.submit(batcher.embed, [caption]).result(timeout=30).shape == (1, 3)


def test_lru_cache_hits_and_eviction(embedder: object) -> None:
    encode = Counting(embedder)
    batcher = EncodeBatcher(encode, BatchingConfig(cache_size=3))
    batcher.embed(CAPTIONS[:3])
    batcher.embed(CAPTIONS[:3])
    assert encode.calls == 1 and batcher.cache_hits == 3
    batcher.embed([CAPTIONS[0]])  # refresh 0; then 3 evicts the least recent (1)
    batcher.embed([CAPTIONS[3]])
    calls = encode.calls
    batcher.embed([CAPTIONS[0], CAPTIONS[2], CAPTIONS[3]])
    assert encode.calls == calls
    batcher.embed([CAPTIONS[1]])
    assert encode.calls == calls + 1


def test_errors_reach_the_callers_and_the_batcher_goes_on() -> None:
    def encode(texts: list[str]) -> np.ndarray:
        if any("boom" in t for t in texts):
            raise RuntimeError("encoder failed")
        return np.ones((len(texts), 3), np.float32)

    batcher = EncodeBatcher(encode)
    with pytest.raises(RuntimeError, match="encoder failed"):
        batcher.embed(["boom"])
    assert batcher.embed(["fine"]).shape == (1, 3)
    with pytest.raises(ValueError, match="no texts"):
        batcher.embed([])
    bad = EncodeBatcher(lambda texts: np.ones((1, 3)))
    with pytest.raises(ValueError, match="encode must return"):
        bad.embed(["a", "b"])


def test_follow_ups_run_on_the_worker_thread_even_for_cached_captions(embedder: object) -> None:
    """Every model call (encode and the listener after it) runs on the batcher's thread."""
    batcher = EncodeBatcher(Counting(embedder))
    seen: list[str] = []

    def total(_key: object, jobs: list[tuple[object, np.ndarray]]) -> list[float]:
        seen.append(threading.current_thread().name)
        return [float(tokens.sum()) for _, tokens in jobs]

    then = FollowUp(total, "sum", None)
    direct = np.asarray(embedder.embed(CAPTIONS[:2]))  # type: ignore[attr-defined]
    assert batcher.embed_then(CAPTIONS[:2], then) == pytest.approx(float(direct.sum()), abs=1e-4)
    calls = batcher.encode.calls  # type: ignore[attr-defined]
    batcher.embed_then(CAPTIONS[:2], then)  # cached: no encode, still on the worker
    assert batcher.encode.calls == calls  # type: ignore[attr-defined]
    assert seen == ["encode-batcher", "encode-batcher"]
    with pytest.raises(ZeroDivisionError):
        batcher.embed_then(CAPTIONS[:1], FollowUp(lambda key, jobs: [1 / 0], "boom", None))
    assert batcher.embed(CAPTIONS[2:3]).shape == (1, 3)  # the worker goes on


def test_the_event_loop_waits_and_follow_ups_are_batched_too(embedder: object) -> None:
    encode = Counting(embedder)
    batcher = EncodeBatcher(encode, BatchingConfig(max_batch=64, max_wait_s=0.02))
    follow_calls: list[int] = []

    def first_rows(
        _key: object, jobs: list[tuple[int, np.ndarray]]
    ) -> list[tuple[int, np.ndarray]]:
        follow_calls.append(len(jobs))
        return [(number, tokens[0]) for number, tokens in jobs]

    async def many() -> list[tuple[int, np.ndarray]]:
        jobs = [
            batcher.embed_then_async([c], FollowUp(first_rows, "rows", i))
            for i, c in enumerate(CAPTIONS)
        ]
        return await asyncio.gather(*jobs)

    results = asyncio.run(many())
    assert [number for number, _ in results] == list(range(len(CAPTIONS)))  # each its own
    tokens = np.stack([row for _, row in results])  # (32, 3)
    np.testing.assert_allclose(tokens, np.asarray(embedder.embed(CAPTIONS)), atol=1e-5)  # type: ignore[attr-defined]
    assert encode.calls < len(CAPTIONS) / 2, encode.sizes
    assert len(follow_calls) == encode.calls and sum(follow_calls) == len(CAPTIONS)


def test_api_clients_wait_for_the_batcher_without_holding_route_threads(
    client: TestClient, teams: dict[str, str]
) -> None:
    """With one route thread, 16 concurrent embed and batch-predict requests still share
    encode calls: none of them holds the thread while its captions wait (a route that did
    would make them one encode each, in turn)."""
    app = client.app
    assert isinstance(app, FastAPI)
    batcher = app.state.resources.caption_batcher()
    pair = ["test-00001", "test-00008"]

    async def many() -> list[httpx.Response]:
        anyio.to_thread.current_default_thread_limiter().total_tokens = 1
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as http:
            embeds = [
                http.post("/api/v1/embed", json={"texts": [f"a lone heron {i}"]}) for i in range(8)
            ]
            item = {"image_ids": pair, "team": teams["zero-shot"]}
            batches = [
                http.post(
                    "/api/v1/listener/predict/batch",
                    json={"items": [{**item, "caption": f"a rusty tractor {i}"}]},
                )
                for i in range(8)
            ]
            return await asyncio.gather(*embeds, *batches)

    before = batcher.encode_calls
    answers = asyncio.run(many())
    assert [a.status_code for a in answers] == [200] * 16, [a.text for a in answers]
    assert batcher.encode_calls - before < 8


class Gated:
    """An encode that records each batch's texts and holds the first until released."""

    def __init__(self) -> None:
        self.batches: list[list[str]] = []
        self.started, self.release = threading.Event(), threading.Event()

    def __call__(self, texts: list[str]) -> np.ndarray:
        self.batches.append(list(texts))
        self.started.set()
        self.release.wait(timeout=30)
        return np.array([[len(t), 0.0, 1.0] for t in texts], np.float32)  # (n, 3)


def _wait_until(condition: object, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():  # type: ignore[operator]
        assert time.monotonic() < deadline, "the batcher never got there"
        time.sleep(0.001)


FLOODS = {
    name: [f"{name} {i:03d} " + "a very long caption " * 24 for i in range(256)]  # 492 chars
    for name in ("flood-a", "flood-b", "flood-c")
}
LONE = "a lone red truck"


def _floods_and_a_lone_caption(clients: dict[str, object]) -> tuple[Gated, list[np.ndarray]]:
    """flood-a's first batch is encoding while flood-b and flood-c queue 256 long captions
    each and then a lone caption arrives; ``clients`` maps each request to its client."""
    encode = Gated()
    config = BatchingConfig(max_batch=64, max_batch_chars=2000, max_per_client=4)
    batcher = EncodeBatcher(encode, config)
    with ThreadPoolExecutor(4) as pool:
        first = pool.submit(batcher.embed, FLOODS["flood-a"], clients["flood-a"])
        encode.started.wait(timeout=30)
        later = [pool.submit(batcher.embed, FLOODS[n], clients[n]) for n in ("flood-b", "flood-c")]
        _wait_until(lambda: batcher.waiting == 252 + 2 * 256)
        lone = pool.submit(batcher.embed, [LONE], clients["lone"])
        _wait_until(lambda: batcher.waiting == 252 + 2 * 256 + 1)
        encode.release.set()
        results = [f.result(timeout=60) for f in (first, *later, lone)]
    assert results[-1].tolist() == [[float(len(LONE)), 0.0, 1.0]]
    for name, result in zip(FLOODS, results, strict=False):  # each flood got its own tokens
        assert result[:, 0].tolist() == [float(len(t)) for t in FLOODS[name]]
    for batch in encode.batches:  # never past 2000 characters, never 5 texts of one flood
        assert sum(map(len, batch)) <= 2000
        assert max(sum(t.startswith(n) for t in batch) for n in FLOODS) <= 4
    return encode, results


def test_a_lone_client_is_served_in_the_next_batch_and_floods_take_turns() -> None:
    encode, _ = _floods_and_a_lone_caption({n: n for n in (*FLOODS, "lone")})
    assert encode.batches[0] == FLOODS["flood-a"][:4]  # what was encoding
    # Never served and one text waiting: first in the next batch, then the next new client.
    assert encode.batches[1] == [LONE, *FLOODS["flood-b"][:4]]
    owners = [batch[0].split()[0] for batch in encode.batches[2:8]]
    assert owners == ["flood-c", "flood-a", "flood-b"] * 2  # then round-robin
    assert len(encode.batches) == 3 * 64  # 4 long captions a batch, the lone one beside 4


def test_requests_of_one_client_take_turns_too() -> None:
    """Anonymous clients behind one address are one client: its requests take turns, so the
    lone caption still goes in the next batch."""
    encode, _ = _floods_and_a_lone_caption({n: "127.0.0.1" for n in (*FLOODS, "lone")})
    assert encode.batches[1][0] == LONE
    assert {t.split()[0] for t in encode.batches[1][1:]} <= {"flood-b", "flood-c"}
