"""Flood benchmark: a lone client's one-caption predicts while three clients flood the embedder.

It starts `protocomm serve` itself (1 worker, a throwaway SQLite database, loopback only),
then measures ``POST /api/v1/listener/predict`` with one new caption at a time from one
client, first with the server idle, then while three other clients each keep posting
``POST /api/v1/embed`` with 256 long (500-character), never-repeated captions. Prints the
lone predict's p50/p99 idle and under the flood, their ratio, the floods' captions/s, and
every answer that was not 200.

    .venv/bin/python bench/caption_flood.py [--predicts 200] [--floods 3] [--captions 256] \\
        [--keys]

All clients come from 127.0.0.1, so without ``--keys`` they are one address to the server
(the hostile probe as written); with ``--keys`` each has its own API key
(``PROTOCOMM_API_ACCESS=keys``).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "app"))
sys.path.insert(0, str(REPO))

from live_server import LiveServer, server_env  # noqa: E402

from bench.http1 import Connection  # noqa: E402
from bench.serve_load import NOUNS, WORDS  # noqa: E402

TOKEN = "bench-admin-token-0123456789"
PAIR = ["test-00001", "test-05001"]


def long_caption(rng: np.random.Generator, number: int, chars: int = 500) -> str:
    """A caption of ``chars`` characters that no other call returns (``number`` leads)."""
    words = [f"caption {number}:"]
    while sum(len(w) + 1 for w in words) < chars:
        words.append(f"{rng.choice(WORDS)} {rng.choice(NOUNS)}")
    return " ".join(words)[:chars]


async def lone_predicts(port: int, n: int, start: int, headers: dict[str, str]) -> list[float]:
    """``n`` predicts one after another, each with a new caption: their latencies (s)."""
    conn, latencies, refused = Connection("127.0.0.1", port), [], Counter[int]()
    for i in range(n):
        body = {"caption": f"a small red truck number {start + i}", "image_ids": PAIR}
        began = time.perf_counter()
        reply = await conn.request(
            "POST", "/api/v1/listener/predict", json_body=body, headers=headers
        )
        latencies.append(time.perf_counter() - began)
        if reply.status_code != 200:
            refused[reply.status_code] += 1
    conn.close()
    if refused:
        print(f"lone predicts not answered 200: {dict(refused)}")
    return latencies


async def flood(
    port: int, captions: int, seed: int, headers: dict[str, str], until: asyncio.Event
) -> tuple[int, Counter[int]]:
    """Post embed requests of ``captions`` long captions until ``until`` is set:
    (captions answered, statuses other than 200)."""
    conn, rng = Connection("127.0.0.1", port, 600), np.random.default_rng(seed)
    done, number, refused = 0, 0, Counter[int]()
    while not until.is_set():
        texts = [long_caption(rng, seed * 10**7 + number + i) for i in range(captions)]
        number += captions
        reply = await conn.request(
            "POST", "/api/v1/embed", json_body={"texts": texts}, headers=headers
        )
        if reply.status_code == 200:
            done += captions
        else:
            refused[reply.status_code] += 1
    conn.close()
    return done, refused


def percentiles(latencies: list[float]) -> tuple[float, float]:
    p50, p99 = np.percentile(np.asarray(latencies) * 1000, [50, 99])
    return float(p50), float(p99)


def slowest(latencies: list[float]) -> str:
    return ", ".join(f"{v * 1000:.0f}" for v in sorted(latencies)[-3:]) + " ms"


async def measure(port: int, args: argparse.Namespace, keys: list[str]) -> None:
    auth = [{"Authorization": f"Bearer {k}"} for k in keys] or [{}] * (args.floods + 1)
    await lone_predicts(port, 10, 10**6, auth[0])  # warm up the route and the listener
    idle = await lone_predicts(port, args.predicts, 0, auth[0])
    until = asyncio.Event()
    began = time.perf_counter()
    floods = [
        asyncio.create_task(flood(port, args.captions, i + 1, auth[i + 1], until))
        for i in range(args.floods)
    ]
    await asyncio.sleep(args.head_start_s)  # every flood has requests queued
    flooded = await lone_predicts(port, args.predicts, args.predicts, auth[0])
    until.set()
    results = await asyncio.gather(*floods)
    wall = time.perf_counter() - began
    (i50, i99), (f50, f99) = percentiles(idle), percentiles(flooded)
    print(
        f"lone predict, idle:          p50 {i50:7.1f} ms  p99 {i99:7.1f} ms  "
        f"(n={len(idle)}; slowest {slowest(idle)})"
    )
    print(
        f"lone predict, {args.floods} floods:      p50 {f50:7.1f} ms  p99 {f99:7.1f} ms  "
        f"(n={len(flooded)}; slowest {slowest(flooded)})"
    )
    print(f"ratio flood / idle:          p50 {f50 / i50:7.2f}     p99 {f99 / i99:7.2f}")
    captions = sum(done for done, _ in results)
    print(
        f"floods: {captions} captions answered in {wall:.1f} s = {captions / wall:.1f} captions/s "
        f"({args.floods} clients x {args.captions} captions per request; the last requests "
        "still running when the predicts ended count only once answered)"
    )
    refused = sum((r for _, r in results), Counter[int]())
    if refused:
        print(f"flood requests not answered 200: {dict(refused)}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--predicts", type=int, default=200, help="lone predicts per phase")
    parser.add_argument("--floods", type=int, default=3, help="flooding clients")
    parser.add_argument("--captions", type=int, default=256, help="captions per embed request")
    parser.add_argument("--head-start-s", type=float, default=1.0)
    parser.add_argument("--keys", action="store_true", help="each client with its own API key")
    args = parser.parse_args(argv)
    print(f"load: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores at start")
    keys = [f"bench-key-{i}-0123456789abcdef" for i in range(args.floods + 1)] if args.keys else []
    with tempfile.TemporaryDirectory() as folder:
        env = server_env(
            Path(folder) / "data", REPO / "models", f"sqlite:///{folder}/bench.db", TOKEN
        )
        env["PROTOCOMM_PRELOAD_EMBEDDER"] = "true"
        if keys:
            env["PROTOCOMM_API_ACCESS"] = "keys"
            env["PROTOCOMM_API_KEYS"] = "[" + ", ".join(f'"{k}"' for k in keys) + "]"
        server = LiveServer(env, log_path=Path(folder) / "server.log")
        try:
            server.start(timeout_s=300)
            asyncio.run(measure(server.port, args, keys))
        finally:
            server.stop()
    print(f"load: {os.getloadavg()[0]:.1f} at the end")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
