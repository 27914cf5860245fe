"""Load benchmark of the study service: `protocomm serve`, 1 and 2 workers, SQLite and PostgreSQL.

For each configuration it starts the server itself (loopback only), creates a token study
and a caption study, drives concurrent simulated participants through whole studies, then
API clients posting captions to the zero-shot listener; prints requests/s and p50/p95/p99
per endpoint, raw batched ``SentenceTransformer.encode`` throughput, and the service's own
encoder's, measured in the same run (with the predict endpoint's throughput as a ratio of
each), and checks in the database that every
acknowledged response is stored exactly once. Bounded in count and time. Each ``--encoder``
(``PROTOCOMM_ENCODER``: ``onnx``, ``onnx-int8``, ``torch``) runs every configuration once,
side by side against the same raw ``SentenceTransformer.encode``.

    PROTOCOMM_DATA_DIR=/work/data .venv/bin/python bench/serve_load.py \\
        [--db sqlite postgres] [--workers 1 2] [--clients 32] [--participants 256] \\
        [--predict 1024] [--rounds 3] [--predict-clients 32 64] [--encoder onnx torch]

The last line is ``lost: N, duplicated: M, 5xx: K`` summed over every configuration.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import re
import sys
import tempfile
import threading
import time
import uuid
import zlib
from collections import defaultdict
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import protocomm_client as pc
from sqlalchemy import create_engine, select, text
from sqlalchemy.orm import Session

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "app"))
sys.path.insert(0, str(REPO))

from live_server import LiveServer, connections_per_process, server_env  # noqa: E402

from agents import data  # noqa: E402
from app.models import Participant, Trial  # noqa: E402
from bench.http1 import Connection, Reply  # noqa: E402

PG_ADMIN_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
TOKEN = "bench-admin-token-0123456789"
INLINE = {"X-Next-Page": "inline"}  # what static/study.js sends: the next page, not a redirect
TRIAL_FORM = re.compile(r'action="(/p/[^"]+/trial/[^"]+)"')
CHOICE = re.compile(r'name="choice" value="([^"]+)"')
CHECK = re.compile(r"type the word <strong>(\w+)</strong>")
WORDS = [
    "small",
    "red",
    "blue",
    "dark",
    "furry",
    "metal",
    "wet",
    "fast",
    "old",
    "tiny",
    "big",
    "striped",
    "shiny",
    "wooden",
]
NOUNS = [
    "cat",
    "dog",
    "bird",
    "truck",
    "car",
    "ship",
    "plane",
    "frog",
    "horse",
    "deer",
    "boat",
    "animal",
    "thing",
]


@dataclass
class Stats:
    """Latencies per endpoint, 5xx count and what the server acknowledged."""

    latency: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    errors_5xx: int = 0
    failures: int = 0
    lost: int = 0
    duplicated: int = 0
    acked: dict[str, tuple[str, str]] = field(default_factory=dict)  # trial id -> (kind, key)

    async def call(
        self, conn: Connection, name: str, method: str, url: str, **kw: object
    ) -> Reply | None:
        start = time.perf_counter()
        try:
            response = await conn.request(method, url, **kw)  # type: ignore[arg-type]
        except (OSError, asyncio.IncompleteReadError, TimeoutError):
            self.failures += 1
            return None
        self.latency[name].append(time.perf_counter() - start)
        if response.status_code >= 500:
            self.errors_5xx += 1
        return response


async def begin(conn: Connection, slug: str, worker: str, st: Stats) -> Reply | None:
    """Entry, consent and start, one request each as study.js makes them; returns the
    first task page, or None where the entry did not redirect to a run."""
    entry = await st.call(conn, "GET /s/{slug}", "GET", f"/s/{slug}?workerId={worker}")
    if entry is None or entry.status_code != 303:
        return None
    page = entry.headers["location"]
    await st.call(
        conn, "POST consent", "POST", f"{page}/consent", data={"agree": "yes"}, headers=INLINE
    )
    return await st.call(conn, "POST start", "POST", f"{page}/start", headers=INLINE)


async def participant(conn: Connection, slug: str, worker: str, kind: str, st: Stats) -> None:
    """One whole run as the browser's study.js makes it: entry, then one request per form
    (consent, start, each answer), each answered with the next page."""
    rng = np.random.default_rng(zlib.crc32(worker.encode()))
    shown = await begin(conn, slug, worker, st)
    for _ in range(500):
        if shown is None or shown.status_code != 200:
            return
        form = TRIAL_FORM.search(shown.text)
        if form is None:
            return
        if kind == "token":
            key = str(rng.choice(CHOICE.findall(shown.text)))
            body = {"choice": key}
        else:
            check = CHECK.search(shown.text)
            # Three different labels (the service refuses repeats), the check word first.
            pool = [w for w in WORDS if not check or w != check.group(1)]
            words = [str(w) for w in rng.choice(pool, 3, replace=False)]
            if check:
                words[0] = check.group(1)
            key = "|".join(words)
            body = {f"label_{i + 1}": w for i, w in enumerate(words)}
        name = f"POST save ({kind})"
        shown = await st.call(conn, name, "POST", form.group(1), data=body, headers=INLINE)
        if shown is not None and shown.status_code == 200:
            st.acked[form.group(1).rsplit("/", 1)[1]] = (kind, key)


async def run_participants(
    port: int, studies: dict[str, str], n: int, clients: int, st: Stats
) -> float:
    """``n`` participants, at most ``clients`` at once, each slot on its keep-alive connection."""
    pool: asyncio.Queue[Connection] = asyncio.Queue()
    for _ in range(clients):
        pool.put_nowait(Connection("127.0.0.1", port))

    async def one(i: int) -> None:
        kind = "token" if i % 2 == 0 else "caption"
        conn = await pool.get()
        try:
            await participant(conn, studies[kind], f"bench-{kind}-{i}", kind, st)
        finally:
            pool.put_nowait(conn)

    start = time.perf_counter()
    await asyncio.gather(*(one(i) for i in range(n)))
    wall = time.perf_counter() - start
    while not pool.empty():
        pool.get_nowait().close()
    return wall


def captions(n: int, seed: int) -> list[str]:
    """``n`` distinct captions (so the LRU cache does not flatter the listener)."""
    rng = np.random.default_rng(seed)
    out = set()
    while len(out) < n:
        out.add(f"a {' '.join(rng.choice(WORDS, 2))} {rng.choice(NOUNS)} number {len(out)}")
    return sorted(out)


async def run_predict(
    port: int, pairs: list[list[str]], texts: list[str], clients: int, st: Stats, name: str
) -> float:
    queue = list(enumerate(texts))

    async def worker() -> None:
        conn = Connection("127.0.0.1", port)
        while queue:
            i, caption = queue.pop()
            body = {"caption": caption, "image_ids": pairs[i % len(pairs)]}
            await st.call(conn, name, "POST", "/api/v1/listener/predict", json_body=body)
        conn.close()

    start = time.perf_counter()
    await asyncio.gather(*(worker() for _ in range(clients)))
    return time.perf_counter() - start


def server_cpu_s(root: int) -> float:
    """CPU seconds (user + system) used so far by the uvicorn process ``root`` and its workers.

    CPU time, unlike wall time, does not depend on what else the shared machine runs.
    """
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        pid, ppid = int(stat.parent.name), int(fields[1])
        if root in (pid, ppid):
            total += (int(fields[11]) + int(fields[12])) / tick
    return total


def connections_per_worker(server: LiveServer) -> str:
    """How the kernel spread the open keep-alive connections over the workers ("17/15")."""
    counts = connections_per_process(server.port, server.worker_pids())
    return "/".join(str(n) for _, n in counts.most_common()) or "none"


def run_watching_spread(server: LiveServer, phase: Coroutine[Any, Any, float]) -> tuple[float, str]:
    """Run ``phase`` (returns its wall time) and note the connection spread half a second in."""
    spread = ["unknown"]
    timer = threading.Timer(0.5, lambda: spread.__setitem__(0, connections_per_worker(server)))
    timer.start()
    wall = asyncio.run(phase)
    timer.join()
    return wall, spread[0]


def load_embedder(backend: str) -> object:
    """The service's own Sentence-BERT + PCA embedder on ``backend``, loaded in this process
    (on torch's threads: the two cores), its ONNX export cached where the server's is."""
    from agents import language

    config = language.EncoderConfig(backend=backend)  # type: ignore[arg-type]
    embedder = language.load_embedder("bert", REPO / "models", language.SentenceEncoder(config))
    for encode in raw_encoders(embedder).values():
        encode(captions(RAW_BATCH, 99))  # warm-up
    return embedder


RAW_BATCH = 64


def raw_encoders(embedder: Any) -> dict[str, Callable[[list[str]], object]]:
    """The baselines, called directly with batches of ``RAW_BATCH``: the library call the
    target names (torch), and the service's own encoder (ONNX Runtime or a trace of the same
    model, plus the PCA)."""
    return {
        "SentenceTransformer.encode": lambda texts: embedder.encoder.library_encode(
            texts, RAW_BATCH
        ),
        f"the service's encoder ({embedder.encoder.backend})": embedder.embed,
    }


def raw_encode_rate(
    encode: Callable[[list[str]], object], texts: list[str], seconds: float = 3.0
) -> tuple[float, float]:
    """(captions/s, CPU ms per caption) of ``encode`` called with batches of ``RAW_BATCH``
    of ``texts`` (cycled; made before the clock starts)."""
    n = RAW_BATCH
    batches = [texts[i : i + n] for i in range(0, len(texts) - n + 1, n)]
    done, start, cpu = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - start < seconds:
        encode(batches[done // n % len(batches)])
        done += n
    return done / (time.perf_counter() - start), (time.process_time() - cpu) * 1000 / done


def caption_pool(n: int, seed: int) -> list[str]:
    """``captions(n, seed)`` in random order, so that any slice holds the same mix of
    lengths (sorted, a slice of "number 1234" captions is shorter than one of "number 12345")."""
    pool = captions(n, seed)
    np.random.default_rng(seed).shuffle(pool)
    return pool


def predict_rounds(
    server: LiveServer,
    pairs: list[list[str]],
    args: argparse.Namespace,
    embedder: object,
    st: Stats,
) -> list[str]:
    """Raw encode, then the predict endpoint at each of ``args.predict_clients``, ``args.rounds``
    times; the lines to print, a median ratio per client count last.

    Raw encode is measured in this process while the (idle) server holds its model: the
    machine state the predict phase right after it sees. The shared host's speed drifts by
    a third within minutes, so each ratio compares neighbors and the median is reported.
    Both encode texts from one shuffled pool: the same mix of lengths, so the same padding
    (a batch is padded to its longest text).
    """
    lines: list[str] = []
    encoders = raw_encoders(embedder)
    ratios: dict[tuple[int, str], list[float]] = defaultdict(list)
    raw_texts = 100 * RAW_BATCH
    pool = caption_pool(args.predict * args.rounds * len(args.predict_clients) + raw_texts, 2)
    raw_pool, texts = pool[:raw_texts], iter(pool[raw_texts:])
    for r in range(args.rounds):
        raw = {name: raw_encode_rate(encode, raw_pool) for name, encode in encoders.items()}
        for clients in args.predict_clients:
            mine = [next(texts) for _ in range(args.predict)]  # never seen before: no cache hits
            cpu0 = server_cpu_s(server.process.pid)  # type: ignore[union-attr]
            name = f"POST predict ({clients} clients)"
            wall, spread = run_watching_spread(
                server, run_predict(server.port, pairs, mine, clients, st, name)
            )
            cpu = (server_cpu_s(server.process.pid) - cpu0) * 1000 / len(mine)  # type: ignore[union-attr]
            rate = len(mine) / wall
            for base, (base_rate, _) in raw.items():
                ratios[clients, base].append(rate / base_rate)
            against = "; ".join(
                f"{rate / base_rate:.2f} x {base} ({base_rate:.0f}/s, {base_cpu:.1f} ms CPU per "
                "caption)"
                for base, (base_rate, base_cpu) in raw.items()
            )
            lines.append(
                f"  round {r + 1}, {clients} clients: predict {rate:.0f} captions/s, {cpu:.1f} ms "
                f"server CPU per request (everything included) = {against}; connections per "
                f"worker {spread}"
            )
    for (clients, base), values in ratios.items():
        lines.append(
            f"predict at {clients} clients: {float(np.median(values)):.2f} x raw batched {base} "
            f"(median of {args.rounds} rounds: {', '.join(f'{x:.2f}' for x in values)})"
        )
    return lines


def percentiles(values: list[float]) -> str:
    ms = np.asarray(values) * 1000
    p50, p95, p99 = np.percentile(ms, [50, 95, 99])
    return f"p50 {p50:7.1f}  p95 {p95:7.1f}  p99 {p99:7.1f} ms"


def verify(url: str, st: Stats) -> tuple[int, int]:
    """(lost, duplicated): acknowledged answers missing or changed; trials answered twice."""
    engine = create_engine(url)
    lost = duplicated = 0
    try:
        with Session(engine) as session:
            trials = {t.public_id: t for t in session.scalars(select(Trial))}
            for trial_id, (kind, key) in st.acked.items():
                trial = trials.get(trial_id)
                if trial is None or trial.submitted_at is None:
                    lost += 1
                elif kind == "token":
                    lost += trial.chosen_image != trial.image_ids[trial.image_keys.index(key)]
                else:
                    lost += "|".join(trial.labels or []) != key
            for p in session.scalars(select(Participant)):
                indices = [t.index for t in p.trials]
                duplicated += len(indices) - len(set(indices))
            rows = session.execute(
                text("SELECT participant_id, COUNT(*) FROM trials GROUP BY participant_id")
            ).all()
            expected = {
                p.id: p.study.trials_per_participant + p.study.attention_checks
                for p in session.scalars(select(Participant))
            }
            duplicated += sum(max(0, n - expected[pid]) for pid, n in rows)
    finally:
        engine.dispose()
    return lost, duplicated


def make_database(kind: str, folder: Path) -> tuple[str, str | None]:
    if kind == "sqlite":
        return f"sqlite:///{folder / 'bench.db'}", None
    name = f"protocomm_bench_{uuid.uuid4().hex[:10]}"
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    admin.dispose()
    return f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}", name


def drop_database(name: str | None) -> None:
    if name is None:
        return
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


def setup_studies(base: str, trials: int) -> dict[str, str]:
    with pc.Client(base, key=TOKEN) as client:
        token = client.create_study(
            name="bench token",
            kind="token",
            trials_per_participant=trials,
            attention_checks=1,
            completion_code="BENCH",
            conditions=[{"name": "BERT", "baseline": True}],
        )
        caption = client.create_study(
            name="bench captions",
            kind="caption",
            trials_per_participant=trials,
            attention_checks=1,
            completion_code="BENCH",
        )
    return {"token": token.slug, "caption": caption.slug}


def image_pairs(base: str, n: int) -> list[list[str]]:
    with pc.Client(base) as client:
        cats, trucks = client.images("cat", limit=n), client.images("truck", limit=n)
    return [[a.id, b.id] for a, b in zip(cats, trucks, strict=False)]


def run_config(
    db: str, workers: int, encoder: str, args: argparse.Namespace, embedder: object
) -> Stats:
    st = Stats()
    with tempfile.TemporaryDirectory() as folder:
        url, pg_name = make_database(db, Path(folder))
        env = server_env(
            Path(os.environ.get("PROTOCOMM_DATA_DIR", data.data_dir())), REPO / "models", url, TOKEN
        )
        env["PROTOCOMM_PRELOAD_EMBEDDER"] = "true"
        env["PROTOCOMM_ENCODER"] = encoder
        server = LiveServer(env, workers=workers, log_path=Path(folder) / "server.log")
        try:
            server.start(timeout_s=300)
            base = server.url
            studies = setup_studies(base, args.trials)
            cpu0, client0 = server_cpu_s(server.process.pid), time.process_time()  # type: ignore[union-attr]
            wall, spread = run_watching_spread(
                server,
                run_participants(server.port, studies, args.participants, args.clients, st),
            )
            cpu_ms = (server_cpu_s(server.process.pid) - cpu0) * 1000  # type: ignore[union-attr]
            client_ms = (time.process_time() - client0) * 1000
            saves = sum(len(v) for k, v in st.latency.items() if k.startswith("POST save"))
            print(
                f"\n== {db}, {workers} worker(s), encoder {encoder}: {args.participants} "
                f"participants x {args.trials + 1} trials, {args.clients} concurrent clients =="
            )
            print(
                f"whole studies: {saves} saved responses in {wall:.1f} s = "
                f"{saves / wall:.0f} saves/s ({sum(map(len, st.latency.values())) / wall:.0f}"
                f" requests/s, entry, consent and start included); connections per worker {spread}"
            )
            requests = sum(map(len, st.latency.values()))
            per_request = cpu_ms / requests
            print(
                f"server CPU: {per_request:.1f} ms per request ({cpu_ms / saves:.1f} ms per saved "
                f"response and the next page): {2000 / per_request:.0f} requests/s = "
                f"{2000 * saves / cpu_ms:.0f} saves/s if the server had both cores to itself"
            )
            print(
                f"client CPU (this process, sharing the cores): {client_ms / requests:.1f} ms "
                f"per request; server + client {(cpu_ms + client_ms) / saves:.1f} ms per save"
            )
            pairs = image_pairs(base, 20)
            low = Stats()
            asyncio.run(
                run_predict(server.port, pairs, captions(100, 1), 1, low, "predict 1 client")
            )
            rounds = predict_rounds(server, pairs, args, embedder, st)
            st.latency["predict 1 client"] = low.latency["predict 1 client"]
            st.errors_5xx += low.errors_5xx
            for name, values in sorted(st.latency.items()):
                print(f"  {name:26s} n={len(values):5d}  {percentiles(values)}")
            for line in rounds:
                print(line)
            lone = float(np.median(low.latency["predict 1 client"])) * 1000
            print(f"lone-caption predict (1 client, encoder {encoder}): p50 {lone:.1f} ms")
        finally:
            server.stop()
        st.lost, st.duplicated = verify(url, st)
        print(
            f"checked {len(st.acked)} acknowledged responses: lost {st.lost}, duplicated "
            f"{st.duplicated}, 5xx {st.errors_5xx}, transport failures {st.failures}"
        )
        drop_database(pg_name)
    return st


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--db", nargs="+", default=["sqlite", "postgres"], choices=["sqlite", "postgres"]
    )
    parser.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--clients", type=int, default=32, help="concurrent participants")
    parser.add_argument("--participants", type=int, default=256)
    parser.add_argument("--trials", type=int, default=10, help="trials per participant (+1 check)")
    parser.add_argument("--predict", type=int, default=1024, help="predict requests per round")
    parser.add_argument("--rounds", type=int, default=3, help="raw encode + predict rounds")
    parser.add_argument(
        "--predict-clients", nargs="+", type=int, default=[32, 64], help="concurrent API clients"
    )
    parser.add_argument(
        "--encoder",
        nargs="+",
        default=["onnx"],
        choices=["onnx", "onnx-int8", "torch"],
        help="the server's PROTOCOMM_ENCODER; each runs every configuration",
    )
    args = parser.parse_args(argv)
    if not data.is_imported(Path(os.environ.get("PROTOCOMM_DATA_DIR", data.data_dir()))):
        parser.error("CIFAR-10 is not imported, so no study can run: `protocomm data import PATH`")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    print(f"load: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores at start")
    embedders = {encoder: load_embedder(encoder) for encoder in args.encoder}
    lost = dup = errors = 0
    for db in args.db:
        for workers in args.workers:
            for encoder, embedder in embedders.items():
                st = run_config(db, workers, encoder, args, embedder)
                lost, dup, errors = lost + st.lost, dup + st.duplicated, errors + st.errors_5xx
    print(f"load: {os.getloadavg()[0]:.1f} at the end")
    print(f"lost: {lost}, duplicated: {dup}, 5xx: {errors}")
    return 0 if lost == dup == errors == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
