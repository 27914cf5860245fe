"""Slots of participants who abandon go back to the next starter, so those who finish stay
balanced; a first holder who comes back late loses nothing (SQLite and PostgreSQL)."""

from __future__ import annotations

import csv
import io
import random
import re
from collections import Counter
from datetime import timedelta
from typing import Any

import pytest
from alembic import command
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, select, text, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from study_helpers import (
    ADMIN_TOKEN,
    answer_token_trial,
    consent_and_start,
    create_study,
    enter,
    start_at_once,
)

from agents import data
from app import db
from app.models import Participant, Study, Trial, utcnow
from app.services import start
from app.services.game import play
from app.services.participation import entry, runs

ABANDON = 30
"""The studies' abandon_after (minutes)."""
TWO_GROUPS = [{"name": "A", "baseline": True}, {"name": "B", "baseline": True}]


def _engine(client: TestClient) -> Any:
    return client.app.state.engine  # type: ignore[attr-defined]


def _res(client: TestClient) -> Any:
    return client.app.state.resources  # type: ignore[attr-defined]


def begin(session: Session, study_id: int, worker: str, res: Any) -> runs.Run:
    """Enter, consent and start a participant (the service's own steps)."""
    study = session.get(Study, study_id)
    assert study is not None
    p = entry.enter(session, study, entry.PlatformIds("direct", worker), salt=None)
    run = runs.by_token(session, p.token)
    start.consent(session, run, agree=True)
    start.start(session, run, res)
    return run


def answer(session: Session, run: runs.Run, res: Any) -> None:
    """Answer the run's current trial (a choice or three labels)."""
    trial = runs.current_trial(session, run)
    assert trial is not None
    if run.study.kind == "token":
        runs.submit_choice(session, run, trial.public_id, trial.image_keys[0])
    elif run.study.kind == "game":  # the participant speaks to the baseline's listener
        play.play(session, run, trial.public_id, res, message="the one on the left")
    else:
        runs.submit_labels(session, run, trial.public_id, ["one", "two", "three"], 60)


def time_out(session: Session, participant_id: int) -> None:
    """Let the study's abandon_after pass for this run: its start moves back in time."""
    moved = utcnow() - timedelta(minutes=ABANDON + 1)
    session.execute(
        update(Participant).where(Participant.id == participant_id).values(started_at=moved)
    )
    session.commit()


def holder(session: Session, participant_id: int) -> Participant:
    session.expire_all()
    p = session.get(Participant, participant_id)
    assert p is not None
    return p


def test_an_abandoned_slot_goes_to_the_next_starter(client: TestClient, admin: dict) -> None:
    study = create_study(client, admin, trials_per_participant=2, abandon_after=ABANDON)
    with Session(_engine(client)) as session:
        first, second = (begin(session, study["id"], w, _res(client)) for w in ("w1", "w2"))
        third = begin(session, study["id"], "w3", _res(client))  # nobody abandoned yet
        assert [holder(session, r.id).slot for r in (first, second, third)] == [0, 1, 2]
        time_out(session, second.id)
        time_out(session, first.id)
        fourth = begin(session, study["id"], "w4", _res(client))
        fifth = begin(session, study["id"], "w5", _res(client))
        sixth = begin(session, study["id"], "w6", _res(client))
        # The lowest abandoned slot first; a new slot once none is left.
        assert [holder(session, r.id).slot for r in (fourth, fifth, sixth)] == [0, 1, 3]
        assert holder(session, first.id).slot_released_at is not None
        assert holder(session, second.id).slot_released_at is not None
        assert holder(session, third.id).slot_released_at is None
        # The new holder's trials are the slot's design, as the first holder's were.
        assert _classes(session, fourth.id) == _classes(session, first.id)


def _classes(session: Session, participant_id: int) -> list[str | None]:
    rows = session.scalars(
        select(Trial.target_class)
        .where(Trial.participant_id == participant_id)
        .order_by(Trial.index)
    )
    return list(rows)


def test_without_abandon_after_slots_are_kept(client: TestClient, admin: dict) -> None:
    study = create_study(client, admin, trials_per_participant=2, abandon_after=None)
    with Session(_engine(client)) as session:
        first = begin(session, study["id"], "w1", _res(client))
        time_out(session, first.id)
        later = begin(session, study["id"], "w2", _res(client))
        assert (holder(session, first.id).slot, holder(session, later.id).slot) == (0, 1)
        assert holder(session, first.id).slot_released_at is None


def test_abandon_after_must_be_a_positive_number_of_minutes(
    client: TestClient, admin: dict
) -> None:
    body = {"name": "S", "kind": "caption", "abandon_after": 0}
    response = client.post("/api/v1/studies", json=body, headers=admin)
    assert response.status_code == 422 and "abandon_after" in response.text


def simulate(
    session: Session, study_id: int, res: Any, completions: int, seed: int
) -> tuple[int, int]:
    """An MTurk-like run of a study: ``completions`` places; a fifth of the starters leave
    midway, and their place is offered again when their time is up (as MTurk re-offers an
    assignment past its duration, which is what abandon_after is set to). Participants
    overlap: each step starts someone or moves one of those in progress on by a trial.

    Returns: (starters, abandoned).
    """
    rng = random.Random(seed)
    places, started = completions, 0
    active: list[tuple[runs.Run, int | None]] = []  # (run, the trial they leave at)
    gone: list[tuple[int, int]] = []  # (participant id, steps until their time is up)
    abandoned = 0
    while places or active or gone:
        for pid, _ in [g for g in gone if g[1] == 0]:
            time_out(session, pid)
            places += 1
        gone = [(pid, left - 1) for pid, left in gone if left > 0]
        if places and (not active or rng.random() < 0.4):
            places -= 1
            run = begin(session, study_id, f"sim-{started}", res)
            leaves = rng.randrange(len(run.trials)) if started % 5 == 4 else None
            started += 1
            active.append((run, leaves))
            continue
        if not active:
            continue
        run, leaves = active.pop(rng.randrange(len(active)))
        if leaves is not None and sum(run.answered) == leaves:
            abandoned += 1
            gone.append((run.id, rng.randint(2, 10)))
            continue
        answer(session, run, res)
        if run.state != "done":
            active.append((run, leaves))
    return started, abandoned


def _finished(session: Session, study_id: int) -> dict[int, list[list[Trial]]]:
    """The completed participants' trials, by group."""
    people = session.scalars(
        select(Participant).where(Participant.study_id == study_id, Participant.state == "done")
    )
    groups: dict[int, list[list[Trial]]] = {}
    for p in people:
        assert p.condition_id is not None
        groups.setdefault(p.condition_id, []).append(list(p.trials))
    return groups


def spread(counts: Counter[Any], keys: list[Any]) -> int:
    return max(counts[k] for k in keys) - min(counts[k] for k in keys)


def balance_faults(groups: dict[int, list[list[Trial]]], kind: str) -> list[str]:
    """Where the completed participants break the design's balance (empty: none).

    Groups' sizes within one; caption studies: each group's class counts within one; token
    studies: each group's held-out pair counts within one, and per pair and trial the
    target's class and position within one (blocks of two complete but the last).
    """
    faults = []
    sizes = [len(people) for people in groups.values()]
    if max(sizes) - min(sizes) > 1:
        faults.append(f"group sizes {sizes}")
    for group, people in groups.items():
        if kind == "game":
            faults += _game_faults(group, people)
            continue
        if kind == "caption":
            classes = Counter(t.target_class for trials in people for t in trials)
            if spread(classes, [str(c) for c in classes] or [""]) > 1 or len(classes) < 10:
                faults.append(f"group {group} classes {dict(classes)}")
            continue
        pairs = Counter(frozenset((ts[0].target_class, ts[0].distractor_class)) for ts in people)
        if len(pairs) < 4 or spread(pairs, list(pairs)) > 1:
            faults.append(f"group {group} pairs {dict(pairs)}")
        for pair in pairs:
            of_pair = [ts for ts in people if {ts[0].target_class, ts[0].distractor_class} == pair]
            for index in range(len(of_pair[0])):
                animal = sum(ts[index].target_class == min(pair) for ts in of_pair)
                first = sum(ts[index].image_ids[0] == ts[index].target_image for ts in of_pair)
                for n in (animal, first):
                    if abs(2 * n - len(of_pair)) > 1:
                        faults.append(f"group {group} pair {sorted(pair)} trial {index}")
    return faults


def _game_faults(group: int, people: list[list[Trial]]) -> list[str]:
    """Game studies (the participant speaks, two pictures, all ten classes): per round,
    the target's position within one over the participants (blocks of two) and its class
    within one over them (blocks of ten)."""
    faults = []
    for index in range(len(people[0])):
        rounds = [trials[index] for trials in people]
        places = Counter(r.image_ids.index(str(r.target_image)) for r in rounds)
        classes = Counter(r.target_class for r in rounds)
        if spread(places, [0, 1]) > 1 or spread(classes, list(data.CLASSES)) > 1:
            faults.append(f"group {group} round {index}: {dict(places)} {dict(classes)}")
    return faults


@pytest.mark.parametrize("kind", ["caption", "token", "game"])
def test_a_fifth_abandoning_leaves_those_who_finished_balanced(
    client: TestClient, admin: dict, kind: str
) -> None:
    spec: dict[str, Any] = {"kind": kind, "trials_per_participant": 4, "conditions": TWO_GROUPS}
    if kind == "caption":
        spec["conditions"] = []  # one group: caption studies compare no conditions
    if kind == "game":
        spec.update(roles="speaker", completion_code=None)
    kept = create_study(client, admin, name="given back", abandon_after=ABANDON, **spec)
    held = create_study(client, admin, name="never given back", abandon_after=None, **spec)
    with Session(_engine(client)) as session:
        starters, abandoned = simulate(session, kept["id"], _res(client), 24, seed=4)
        assert abandoned >= starters // 5 - 1 and abandoned >= 5  # a fifth of those who started
        assert balance_faults(_finished(session, kept["id"]), kind) == []
        # The same dropouts without slots given back: those who finished drift off balance
        # (so the check above can fail).
        simulate(session, held["id"], _res(client), 24, seed=4)
        assert balance_faults(_finished(session, held["id"]), kind) != []


def test_racing_starters_reuse_one_abandoned_slot_once(client: TestClient, admin: dict) -> None:
    """Two workers (threads with their own sessions) starting at once: one takes the
    abandoned slot, the others new ones; the one-holder index is never violated."""
    study = create_study(client, admin, trials_per_participant=1, abandon_after=ABANDON)
    engine, res = _engine(client), _res(client)
    with Session(engine) as session:
        gone = begin(session, study["id"], "gone", res)
        time_out(session, gone.id)
    pages = [enter(client, study["slug"], participant=f"r{i}") for i in range(5)]
    for page in pages:
        assert client.post(f"{page}/consent", data={"agree": "yes"}).status_code == 200
    start_at_once(engine, res, pages)
    with Session(engine) as session:
        rows = session.execute(
            select(Participant.slot, Participant.slot_released_at.is_not(None)).where(
                Participant.study_id == study["id"], Participant.worker_key != "direct:gone"
            )
        ).all()
        assert sorted(slot for slot, _ in rows) == [0, 1, 2, 3, 4]
        assert not any(released for _, released in rows)
        assert holder(session, gone.id).slot_released_at is not None


def _page_token(page: str) -> str:
    return page.rsplit("/", 1)[1]


def test_a_first_holder_back_late_loses_nothing(client: TestClient, admin: dict) -> None:
    study = create_study(client, admin, trials_per_participant=4, abandon_after=ABANDON)
    late = enter(client, study["slug"], participant="late")
    consent_and_start(client, late)
    answer_token_trial(client, late)
    answer_token_trial(client, late)
    with Session(_engine(client)) as session:
        first = runs.by_token(session, _page_token(late))
        before = session.execute(
            select(Trial.id, Trial.chosen_image, Trial.submitted_at).where(
                Trial.participant_id == first.id, Trial.submitted_at.is_not(None)
            )
        ).all()
        assert len(before) == 2
        time_out(session, first.id)
    taker = enter(client, study["slug"], participant="taker")
    consent_and_start(client, taker)
    # The first holder comes back while the slot's new holder plays, and both finish.
    for page in (taker, late, taker, late, taker, taker):
        answer_token_trial(client, page)
    with Session(_engine(client)) as session:
        first_row = holder(session, first.id)
        second_row = holder(session, runs.by_token(session, _page_token(taker)).id)
        assert (first_row.state, second_row.state) == ("done", "done")
        assert (first_row.slot, second_row.slot) == (0, 0)  # both on the slot's design
        assert first_row.slot_released_at is not None and second_row.slot_released_at is None
        after = session.execute(
            select(Trial.id, Trial.chosen_image, Trial.submitted_at).where(
                Trial.participant_id == first.id, Trial.submitted_at.is_not(None)
            )
        ).all()
        assert len(after) == 4 and set(before) <= set(after)  # the early answers, untouched
        # A slot someone finished is not given out again, even when a holder abandoned it.
        nobody = begin(session, study["id"], "next", _res(client))
        assert holder(session, nobody.id).slot == 1
    rows = _export(client, admin, study["id"])
    marked = {(r["worker_id"], r["slot"], r["slot_reassigned"]) for r in rows}
    assert marked == {("late", "0", "1"), ("taker", "0", "0")}
    assert sum(r["worker_id"] == "late" for r in rows) == 4


def _export(client: TestClient, admin: dict, study_id: int) -> list[dict[str, str]]:
    response = client.get(f"/api/v1/studies/{study_id}/export/responses.csv", headers=admin)
    assert response.status_code == 200, response.text
    return list(csv.DictReader(io.StringIO(response.text)))


def test_the_plan_shows_each_slots_history(client: TestClient, admin: dict) -> None:
    study = create_study(client, admin, trials_per_participant=1, abandon_after=ABANDON)
    with Session(_engine(client)) as session:
        first = begin(session, study["id"], "first", _res(client))
        stays = begin(session, study["id"], "stays", _res(client))
        time_out(session, first.id)
        time_out(session, stays.id)
        taker = begin(session, study["id"], "taker", _res(client))
        answer(session, taker, _res(client))
        answer(session, first, _res(client))  # back late, and finishes
    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200
    html = client.get(f"/admin/studies/{study['id']}").text
    cell = re.search(r'data-group="BERT" data-slot="0">(.*?)</td>', html, re.S)
    assert cell, html
    held = re.findall(r'data-participant="(\d+)" data-state="(\w+)"', cell.group(1))
    assert held == [(str(first.id), "late"), (str(taker.id), "done")]
    assert "gave it back" in cell.group(1) and "(late)" in cell.group(1)
    waiting = re.search(r'data-group="BERT" data-slot="1">(.*?)</td>', html, re.S)
    assert waiting and "the next starter takes the slot" in waiting.group(1)
    assert re.search(r'data-group="BERT" data-slot="2">–</td>', html)
    assert "30 minutes after starting" in html


def test_games_between_people_keep_their_slots(client: TestClient, admin: dict) -> None:
    """A pair's design is drawn when it forms; the dropout policy handles who leaves."""
    study = create_study(
        client,
        admin,
        name="People",
        kind="game",
        roles="alternate",
        block_rounds=2,
        conditions=[{"name": "people", "partner": "human"}],
        abandon_after=ABANDON,
    )
    with Session(_engine(client)) as session:
        waiting = begin(session, study["id"], "w1", _res(client))
        assert holder(session, waiting.id).state == "lobby"
        time_out(session, waiting.id)
        session.execute(
            update(Participant).where(Participant.id == waiting.id).values(state="task")
        )
        session.commit()
        later = begin(session, study["id"], "w2", _res(client))
        assert holder(session, later.id).slot == 1
        assert holder(session, waiting.id).slot_released_at is None


def test_the_migration_keeps_existing_studies_and_their_slots(database_url: str) -> None:
    """Upgrading a database with a study under way: its participants keep their slots and
    the study keeps its slots (no abandon_after); a slot given back survives a downgrade."""
    cfg = db.alembic_config(database_url)
    command.upgrade(cfg, "0009-1")
    engine = create_engine(database_url)
    with engine.begin() as connection:
        connection.execute(
            text(
                "INSERT INTO studies (id, slug, name, kind, status, trials_per_participant,"
                " attention_checks, config, created_at) VALUES (1, 's', 'S', 'token', 'open',"
                " 2, 0, :config, :now)"
            ),
            {"config": '{"seed": 3}', "now": utcnow()},
        )
        connection.execute(
            text(
                "INSERT INTO conditions (id, study_id, name, source, position, adapt)"
                " VALUES (1, 1, 'BERT', 'baseline', 0, false)"
            )
        )
        for pid, slot in ((1, 0), (2, 1)):
            connection.execute(
                text(
                    "INSERT INTO participants (id, study_id, token, worker_key, platform,"
                    " condition_id, state, slot, pilot, created_at) VALUES (:id, 1, :token,"
                    " :worker, 'direct', 1, 'task', :slot, false, :now)"
                ),
                {
                    "id": pid,
                    "token": f"t{pid}",
                    "worker": f"direct:w{pid}",
                    "slot": slot,
                    "now": utcnow(),
                },
            )
    command.upgrade(cfg, "0009")
    with Session(engine) as session:
        study = session.get(Study, 1)
        assert study is not None and study.config == {"seed": 3, "abandon_after": None}
        assert [p.slot for p in session.scalars(select(Participant).order_by(Participant.id))] == [
            0,
            1,
        ]
        session.execute(
            update(Participant).where(Participant.id == 1).values(slot_released_at=utcnow())
        )
        session.execute(
            text(
                "INSERT INTO participants (id, study_id, token, worker_key, platform,"
                " condition_id, state, slot, pilot, created_at) VALUES (3, 1, 't3',"
                " 'direct:w3', 'direct', 1, 'task', 0, false, :now)"
            ),
            {"now": utcnow()},
        )
        session.commit()  # the one-holder index allows a second participant on slot 0
        with pytest.raises(IntegrityError):  # but never two holders
            session.execute(update(Participant).where(Participant.id == 2).values(slot=0))
            session.commit()
        session.rollback()
    command.downgrade(cfg, "0009-1")
    with engine.connect() as connection:
        slots = connection.execute(text("SELECT id, slot FROM participants ORDER BY id")).all()
    assert [tuple(r) for r in slots] == [(1, None), (2, 1), (3, 0)]
    engine.dispose()
