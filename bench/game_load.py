"""Latency benchmark of the live reference game: players against a real `protocomm serve`.

For each database (SQLite, PostgreSQL) and adaptation setting (conditions without and with
``adapt``) it starts the server itself (loopback only, ``--workers`` workers), creates a
game study (alternating roles in blocks of 5 by default) with two conditions, committed
teams that partner both roles, and lets ``--players`` simulated players at once play it end
to end over HTTP, ``--participants`` in all: entry, consent, start, then per round the round
page and its pictures, a submit (a message never sent before when they speak, so no cache
answers it; a picture at random when they listen), the feedback page and *Next round*.

Players pause as people do, only faster: before each submit and each *Next round* a pause
of ``--think`` seconds on average (uniform, half to one and a half times it); a person
typing a message and reading the feedback takes several seconds a round. ``--think 0``
makes every player ask again the moment an answer arrives: the server's capacity, reached
with the machine saturated.

What a participant waits for after a submit is timed from the moment the form is sent to
the moment the feedback page has arrived whole. Half the players post as ``static/study.js``
does (one request answered with the feedback page itself); the other half as a browser
without JavaScript (the post, its 303, and the redirect's GET of the feedback page): both
are reported, per role and together. Then the database is checked: every acknowledged round
is in ``rounds`` exactly once with what was sent, no round twice, every player finished.

    PROTOCOMM_DATA_DIR=/path/with/cifar10 .venv/bin/python bench/game_load.py \\
        [--db sqlite postgres] [--adapt off on] [--workers 2] [--players 32] \\
        [--participants 96] [--rounds 20] [--candidates 2] [--roles alternate] [--think 1]

The CIFAR-10 images must be imported first (``protocomm data import ARCHIVE``). The last
line is ``lost: N, duplicated: M, unfinished: U, 5xx: K`` summed over every run.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import os
import re
import sys
import tempfile
import time
import zlib
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import protocomm_client as pc
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "app"))
sys.path.insert(0, str(REPO))

from live_server import LiveServer, server_env  # noqa: E402

from agents import data  # noqa: E402
from app.models import Participant, Round, Trial  # noqa: E402
from bench.http1 import Connection, Reply  # noqa: E402
from bench.serve_load import (  # noqa: E402
    CHOICE,
    INLINE,
    NOUNS,
    TOKEN,
    TRIAL_FORM,
    WORDS,
    Stats,
    begin,
    drop_database,
    make_database,
    percentiles,
    run_watching_spread,
    server_cpu_s,
)

TEAMS = ("teams/proto-bert-direct-cat-truck-s0", "teams/proto-bert-cat-truck-s0")
"""The conditions: committed 3-D Sentence-BERT teams, which partner both roles."""
IMAGE = re.compile(r'src="(/p/[^"]+/img/[^"]+\.png)"')
NEXT = re.compile(r'id="next" href="(/p/[^"]+)"')
MODES = ("study.js", "plain form")
"""How a player posts: one request answered with the feedback page, or post + redirect."""


@dataclass
class GameStats(Stats):
    """``Stats`` plus the waits from submit to feedback page, by (mode, role)."""

    waits: dict[tuple[str, str], list[float]] = field(default_factory=lambda: defaultdict(list))
    refused: int = 0
    """Submits not answered with the feedback page (nothing to acknowledge)."""


async def player(
    conn: Connection,
    slug: str,
    worker: str,
    mode: str,
    think_s: float,
    messages: itertools.count[int],
    st: GameStats,
) -> None:
    """One participant's whole game, as a browser makes it; ``think_s`` is the mean pause
    before each submit and each *Next round* (uniform, 0.5 to 1.5 times it)."""
    rng = np.random.default_rng(zlib.crc32(worker.encode()))
    shown = await begin(conn, slug, worker, st)
    while shown is not None and shown.status_code == 200:
        form = TRIAL_FORM.search(shown.text)
        if form is None:  # the done page
            return
        for url in IMAGE.findall(shown.text):
            await st.call(conn, "GET picture", "GET", url)
        await pause(rng, think_s)
        role, body = answer(shown.text, rng, next(messages))
        feedback = await submit(conn, form.group(1), body, role, mode, st)
        link = NEXT.search(feedback.text) if feedback is not None else None
        if link is None:
            st.refused += 1
            return
        st.acked[form.group(1).rsplit("/", 1)[1]] = (role, next(iter(body.values())))
        await pause(rng, think_s)
        shown = await st.call(conn, "GET round", "GET", link.group(1))


def answer(html: str, rng: np.random.Generator, number: int) -> tuple[str, dict[str, str]]:
    """(role, form) for a round page: a message never sent before (so no cache answers it),
    or a picture at random."""
    choices = CHOICE.findall(html)
    if choices:
        return "listener", {"choice": str(rng.choice(choices))}
    words = " ".join(str(w) for w in rng.choice(WORDS, 2, replace=False))
    return "speaker", {"message": f"the {words} {rng.choice(NOUNS)} number {number}"}


async def submit(
    conn: Connection, url: str, body: dict[str, str], role: str, mode: str, st: GameStats
) -> Reply | None:
    """Post a round and get its feedback page; the wait is what the participant sees."""
    start = time.perf_counter()
    if mode == "study.js":
        reply = await st.call(conn, f"POST round ({mode})", "POST", url, data=body, headers=INLINE)
    else:
        posted = await st.call(conn, f"POST round ({mode})", "POST", url, data=body)
        if posted is None or posted.status_code != 303:
            return None
        reply = await st.call(conn, "GET feedback", "GET", posted.headers["location"])
    if reply is None or reply.status_code != 200:
        return None
    st.waits[mode, role].append(time.perf_counter() - start)
    return reply


async def pause(rng: np.random.Generator, mean_s: float) -> None:
    if mean_s > 0:
        await asyncio.sleep(mean_s * rng.uniform(0.5, 1.5))


async def run_players(
    port: int, slug: str, args: argparse.Namespace, tag: str, st: GameStats
) -> float:
    """``args.participants`` players, at most ``args.players`` at once, each slot on its
    keep-alive connection; returns the wall time."""
    pool: asyncio.Queue[Connection] = asyncio.Queue()
    for _ in range(args.players):
        pool.put_nowait(Connection("127.0.0.1", port))
    messages = itertools.count()

    async def one(i: int) -> None:
        conn = await pool.get()
        try:
            worker = f"bench-{tag}-{i}"
            await player(conn, slug, worker, MODES[i % 2], args.think, messages, st)
        finally:
            pool.put_nowait(conn)

    start = time.perf_counter()
    await asyncio.gather(*(one(i) for i in range(args.participants)))
    wall = time.perf_counter() - start
    while not pool.empty():
        pool.get_nowait().close()
    return wall


def create_study(base: str, args: argparse.Namespace, adapt: bool) -> str:
    """A game study of ``args.roles``, one condition per team; returns its slug.

    Raises: SystemExit with the server's sentence when it refuses the study (a version
    without adaptation refuses ``adapt``)."""
    conditions = [
        {"name": team.split("/")[1], "team": team, **({"adapt": True} if adapt else {})}
        for team in TEAMS
    ]
    body = {
        "name": "bench game",
        "kind": "game",
        "roles": args.roles,
        "block_rounds": 5,
        "trials_per_participant": args.rounds,
        "candidates": args.candidates,
        "completion_code": "BENCH",
        "conditions": conditions,
    }
    try:
        with pc.Client(base, key=TOKEN) as client:
            created = client.create_study(body)
    except pc.ClientError as exc:
        raise SystemExit(f"the server refused the game study: {exc.detail}") from None
    if any(c.adapt != adapt for c in created.conditions):
        raise SystemExit(f"the server ignored adapt={adapt}: {created.conditions}")
    return created.slug


@dataclass
class Check:
    """What the database holds against what the server acknowledged."""

    acked: int = 0
    lost: int = 0
    """Acknowledged rounds missing from ``rounds``, or stored with other than what was sent."""
    duplicated: int = 0
    """Rows beyond the first for one round."""
    unacknowledged: int = 0
    """Rows of rounds the client never saw acknowledged (a reply lost in transport)."""
    unfinished: int = 0
    """Players not done with all their rounds, or never entered."""


def verify(url: str, st: GameStats, players: int, rounds: int) -> Check:
    engine = create_engine(url)
    check = Check(acked=len(st.acked))
    try:
        with Session(engine) as session:
            trials = {t.public_id: t for t in session.scalars(select(Trial))}
            stored: dict[int, list[Round]] = defaultdict(list)
            for row in session.scalars(select(Round)):
                stored[row.trial_id].append(row)
            for public_id, (role, value) in st.acked.items():
                trial = trials.get(public_id)
                rows = stored.get(trial.id, []) if trial is not None else []
                check.lost += not rows or not _holds(rows[0], trial, role, value)
            check.duplicated = sum(len(rows) - 1 for rows in stored.values())
            acked_ids = {trials[p].id for p in st.acked if p in trials}
            check.unacknowledged = sum(1 for trial_id in stored if trial_id not in acked_ids)
            per_player = Counter(row.participant_id for rows in stored.values() for row in rows)
            entered = list(session.scalars(select(Participant)))
            check.unfinished = players - len(entered)
            for p in entered:
                check.unfinished += p.state != "done" or per_player[p.id] != rounds
    finally:
        engine.dispose()
    return check


def _holds(row: Round, trial: Trial | None, role: str, value: str) -> bool:
    """Whether the stored round is the one sent: its role and message, or its pick."""
    if trial is None or row.role != role:
        return False
    if role == "speaker":
        return row.message == value
    return row.choice == trial.image_ids[trial.image_keys.index(value)]


def report(st: GameStats, wall: float, server_ms: float, client_ms: float, spread: str) -> None:
    """Rounds/s, CPU per round, the waits per (mode, role) and every endpoint's latency."""
    played = max(len(st.acked), 1)
    both, cores = (server_ms + client_ms) / played, os.cpu_count() or 1
    print(
        f"{len(st.acked)} rounds in {wall:.1f} s = {len(st.acked) / wall:.1f} rounds/s; CPU per "
        f"round (its pages and pictures included): server {server_ms / played:.1f} ms, this "
        f"client {client_ms / played:.1f} ms: {cores * 1000 / both:.0f} rounds/s if both had "
        f"the {cores} cores to themselves; connections per worker {spread}"
    )
    print("submit -> feedback page, what the participant waits for:")
    every = [w for waits in st.waits.values() for w in waits]
    print(f"  {'every round':34s} n={len(every):5d}  {percentiles(every)}")
    for mode in MODES:
        for role in ("speaker", "listener"):
            waits = st.waits.get((mode, role), [])
            if waits:
                name = f"{mode}, participant {role}s"
                print(f"  {name:34s} n={len(waits):5d}  {percentiles(waits)}")
    print("per request:")
    for name, values in sorted(st.latency.items()):
        print(f"  {name:34s} n={len(values):5d}  {percentiles(values)}")


def play_once(
    db: str, url: str, folder: Path, adapt: bool, args: argparse.Namespace, st: GameStats
) -> None:
    """Start the server on database ``url``, create the study, play it, report, stop."""
    env = server_env(args.data_dir, REPO / "models", url, TOKEN)
    env["PROTOCOMM_PRELOAD_EMBEDDER"] = "true"
    server = LiveServer(env, workers=args.workers, log_path=folder / "server.log")
    try:
        root = server.start(timeout_s=300).process
        assert root is not None
        slug = create_study(server.url, args, adapt)
        print(
            f"\n== {db}, adapt {'on' if adapt else 'off'}, "
            f"{args.workers} worker(s): {args.participants} players x {args.rounds} rounds, "
            f"{args.players} at once, roles {args.roles}, k = {args.candidates}, think "
            f"{args.think:g} s; load {os.getloadavg()[0]:.1f} =="
        )
        cpu0, client0 = server_cpu_s(root.pid), time.process_time()
        wall, spread = run_watching_spread(
            server, run_players(server.port, slug, args, f"{int(adapt)}", st)
        )
        server_ms = (server_cpu_s(root.pid) - cpu0) * 1000
        report(st, wall, server_ms, (time.process_time() - client0) * 1000, spread)
    finally:
        server.stop()


def run_config(db: str, adapt: bool, args: argparse.Namespace) -> tuple[Check, int]:
    """One server, one study, one game phase and its check; returns the check and the 5xx."""
    st = GameStats()
    with tempfile.TemporaryDirectory() as folder:
        url, pg_name = make_database(db, Path(folder))
        try:
            play_once(db, url, Path(folder), adapt, args, st)
            check = verify(url, st, args.participants, args.rounds)
        finally:
            drop_database(pg_name)
    print(
        f"checked {check.acked} acknowledged rounds: lost {check.lost}, duplicated "
        f"{check.duplicated}, stored unacknowledged {check.unacknowledged}, unfinished "
        f"players {check.unfinished}, refused submits {st.refused}, 5xx {st.errors_5xx}, "
        f"transport failures {st.failures}; load {os.getloadavg()[0]:.1f}"
    )
    return check, st.errors_5xx


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--db", nargs="+", default=["sqlite", "postgres"], choices=["sqlite", "postgres"]
    )
    parser.add_argument(
        "--adapt",
        nargs="+",
        default=["off", "on"],
        choices=["off", "on"],
        help="conditions without and with the adaptive partner",
    )
    parser.add_argument("--workers", type=int, default=2, help="server workers (one per core)")
    parser.add_argument("--players", type=int, default=32, help="players at once")
    parser.add_argument("--participants", type=int, default=96, help="players in all")
    parser.add_argument("--rounds", type=int, default=20, help="rounds per player")
    parser.add_argument("--candidates", type=int, default=2, help="pictures per round (k)")
    parser.add_argument(
        "--roles",
        default="alternate",
        choices=["speaker", "listener", "alternate"],
        help="the participants' role (alternate: blocks of 5 rounds)",
    )
    parser.add_argument(
        "--think",
        type=float,
        default=1.0,
        help="mean seconds a player pauses before each submit and each Next round (0: none)",
    )
    args = parser.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    args.data_dir = Path(os.environ.get("PROTOCOMM_DATA_DIR", data.data_dir()))
    if not data.cache_dir(args.data_dir).is_dir():
        raise SystemExit(
            f"no CIFAR-10 images in {args.data_dir}: import them first with `protocomm data import "
            "ARCHIVE` (or point PROTOCOMM_DATA_DIR at a folder that has them)"
        )
    print(f"load: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores at start")
    totals: Counter[str] = Counter()
    for db in args.db:
        for adapt in args.adapt:
            check, errors = run_config(db, adapt == "on", args)
            totals.update(
                lost=check.lost,
                duplicated=check.duplicated,
                unfinished=check.unfinished,
                errors=errors,
            )
    print(
        f"lost: {totals['lost']}, duplicated: {totals['duplicated']}, unfinished: "
        f"{totals['unfinished']}, 5xx: {totals['errors']}"
    )
    return 0 if not +totals else 1


if __name__ == "__main__":
    raise SystemExit(main())
