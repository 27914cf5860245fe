"""The counterbalanced design: balance of classes, pairs, targets and positions over slots
(pure functions, fast), reproducibility from the seed, and slots as the service assigns them."""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Sequence
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session
from study_helpers import create_study, enter

from agents import data
from app.models import Condition, Participant, Study
from app.schemas import DEFAULT_PAIRS
from app.services import design, participants

TRIAL_COUNTS = range(1, 26)
PARTICIPANTS = 200


def spread(counts: Counter[Any], keys: Sequence[Any]) -> int:
    """max - min of the counts over ``keys`` (absent keys count 0)."""
    values = [counts[k] for k in keys]
    return max(values) - min(values)


@pytest.mark.parametrize(
    "classes",
    [
        list(data.CLASSES),
        ["cat", "ship", "frog"],
        ["dog", "truck", "bird", "ship", "cat", "deer", "horse"],
    ],
    ids=["all-10", "three", "seven"],
)
def test_caption_classes_balanced_over_participants_and_within_each(classes: list[str]) -> None:
    for trials in TRIAL_COUNTS:
        overall: Counter[str] = Counter()
        for slot in range(PARTICIPANTS):
            own = Counter(design.caption_classes(classes, trials, slot, seed=7))
            assert sum(own.values()) == trials
            assert set(own) <= set(classes)
            assert spread(own, classes) <= 1, (trials, slot, own)
            overall.update(own)
            # Every number of participants (1-200) sees every class equally often.
            assert spread(overall, classes) <= 1, (trials, slot + 1, overall)


def test_five_caption_trials_cover_every_class_over_two_participants() -> None:
    """The reported bug: with 5 trials everybody saw the first five classes."""
    seen = set()
    for slot in range(2):
        seen |= set(design.caption_classes(list(data.CLASSES), 5, slot, seed=0))
    assert seen == set(data.CLASSES)


@pytest.mark.parametrize("n_pairs", [1, 2, 3, 4])
def test_token_pairs_targets_and_positions_balanced(n_pairs: int) -> None:
    pairs = list(DEFAULT_PAIRS[:n_pairs])
    for trials in TRIAL_COUNTS:
        pair_count: Counter[tuple[str, str]] = Counter()
        kind_count: Counter[str] = Counter()  # "animal" / "vehicle" targets, all slots
        kind_per_pair: dict[tuple[str, str], Counter[str]] = {p: Counter() for p in pairs}
        first_count: Counter[str] = Counter()  # target shown "first" / "second"
        for slot in range(PARTICIPANTS):
            pair = design.held_out_pair(pairs, slot, seed=3)
            planned = design.pair_trials(pair, trials, slot, len(pairs))
            assert len(planned) == trials
            assert all({t.target, t.distractor} == set(pair) for t in planned)
            kinds = Counter(_kind(t.target) for t in planned)
            places = Counter(_place(t) for t in planned)
            crossed = Counter((_kind(t.target), _place(t)) for t in planned)
            assert spread(kinds, ["animal", "vehicle"]) <= 1
            assert spread(places, ["first", "second"]) <= 1
            combos = [(k, p) for k in ("animal", "vehicle") for p in ("first", "second")]
            assert spread(crossed, combos) <= 1, (trials, slot, crossed)
            pair_count[pair] += 1
            kind_count.update(kinds)
            kind_per_pair[pair].update(kinds)
            first_count.update(places)
            assert spread(pair_count, pairs) <= 1, (trials, slot)
            assert spread(kind_count, ["animal", "vehicle"]) <= 1, (trials, slot, kind_count)
            assert spread(kind_per_pair[pair], ["animal", "vehicle"]) <= 1, (trials, slot)
            assert spread(first_count, ["first", "second"]) <= 1, (trials, slot, first_count)


def _kind(cls: str) -> str:
    return "vehicle" if cls in data.VEHICLES else "animal"


def _place(trial: design.PairTrial) -> str:
    return "first" if trial.target_first else "second"


def _study(kind: str, trials: int, seed: int, **config: object) -> Study:
    study = Study(
        id=1,
        kind=kind,
        trials_per_participant=trials,
        attention_checks=0,
        config={
            "seed": seed,
            "classes": list(data.CLASSES),
            "pairs": [list(p) for p in DEFAULT_PAIRS],
            **config,
        },
    )
    study.conditions = [
        Condition(name="A", source="baseline", position=0),
        Condition(name="B", source="baseline", position=1),
    ]
    return study


def test_the_design_is_a_function_of_the_seed() -> None:
    study = _study("caption", 4, seed=11)
    rows = design.plan(study, res=None, slots=12)  # type: ignore[arg-type]
    assert rows == design.plan(_study("caption", 4, seed=11), res=None, slots=12)  # type: ignore[arg-type]
    assert rows != design.plan(_study("caption", 4, seed=12), res=None, slots=12)  # type: ignore[arg-type]
    assert [(r.group, r.slot) for r in rows[:2]] == [("A", 0), ("A", 1)] and len(rows) == 24
    for row in rows:
        slot_classes = design.caption_classes(list(data.CLASSES), 4, row.slot, seed=11)
        assert sorted(row.classes) == sorted(slot_classes) and row.pair is None
    # Each participant sees their classes in their own order.
    orders = {tuple(r.classes) for r in rows}
    assert len(orders) > 12


def test_token_plan_lists_one_pair_per_slot() -> None:
    rows = design.plan(_study("token", 6, seed=5), res=None, slots=8)  # type: ignore[arg-type]
    for row in rows:
        assert row.pair in DEFAULT_PAIRS
        assert set(row.classes) == set(row.pair)
        assert Counter(row.classes)[row.pair[0]] == 3
    a_pairs = [r.pair for r in rows if r.group == "A"]
    assert Counter(a_pairs) == Counter({p: 2 for p in DEFAULT_PAIRS})
    assert a_pairs == [r.pair for r in rows if r.group == "B"]  # groups matched slot by slot


def test_preview_map_is_made_up_and_seeded() -> None:
    study = _study("token", 6, seed=5)
    labeled, token = design.preview_map(study)
    assert len(labeled) == design.PREVIEW_LABELS and labeled == design.preview_map(study)[0]
    assert token not in labeled.values()
    assert design.preview_map(_study("token", 6, seed=6))[0] != labeled


def test_slots_count_up_per_group_and_pilots_apart(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_study(
        client,
        admin,
        trials_per_participant=2,
        conditions=[{"name": "A", "baseline": True}, {"name": "B", "baseline": True}],
    )
    for worker in ("w1", "w2", "w3", "w4", "w5"):
        page = enter(client, study["slug"], participant=worker)
        assert client.post(f"{page}/consent", data={"agree": "yes"}).status_code == 200
        assert client.post(f"{page}/start").status_code == 200
        assert client.post(f"{page}/start").status_code == 200  # a second start changes nothing
    engine = client.app.state.engine  # type: ignore[attr-defined]
    res = client.app.state.resources  # type: ignore[attr-defined]
    with Session(engine) as session:
        study_row = session.get(Study, study["id"])
        assert study_row is not None
        for i in range(3):
            ids = participants.PlatformIds("pilot", f"pilot-{i}")
            p = participants.enter(session, study_row, ids, salt=None, pilot=True)
            run = participants.by_token(session, p.token)
            participants.consent(session, run, agree=True)
            participants.start(session, run, res)
        assert _slots(session, study["id"]) == {
            ("A", False): [0, 1, 2],
            ("B", False): [0, 1],
            ("A", True): [0, 1],
            ("B", True): [0],
        }


def test_simultaneous_starts_take_distinct_slots(client: TestClient, admin: dict[str, str]) -> None:
    """Starters racing for the same slot: the constraint refuses all but one, the rest retry."""
    study = create_study(client, admin, trials_per_participant=1)
    pages = [enter(client, study["slug"], participant=f"r{i}") for i in range(6)]
    for page in pages:
        assert client.post(f"{page}/consent", data={"agree": "yes"}).status_code == 200
    engine = client.app.state.engine  # type: ignore[attr-defined]
    res = client.app.state.resources  # type: ignore[attr-defined]
    barrier = threading.Barrier(len(pages))
    errors: list[BaseException] = []

    def start(page: str) -> None:
        with Session(engine) as session:
            run = participants.by_token(session, page.rsplit("/", 1)[1])
            barrier.wait()
            try:
                participants.start(session, run, res)
            except BaseException as exc:  # reported below, not lost in the thread
                errors.append(exc)

    threads = [threading.Thread(target=start, args=(page,)) for page in pages]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors
    with Session(engine) as session:
        assert _slots(session, study["id"]) == {("BERT", False): [0, 1, 2, 3, 4, 5]}


def _slots(session: Session, study_id: int) -> dict[tuple[str, bool], list[int | None]]:
    rows = session.execute(
        select(Condition.name, Participant.pilot, Participant.slot)
        .join(Condition, Participant.condition_id == Condition.id)
        .where(Participant.study_id == study_id)
        .order_by(Participant.slot)
    )
    slots: dict[tuple[str, bool], list[int | None]] = {}
    for name, pilot, slot in rows:
        slots.setdefault((name, bool(pilot)), []).append(slot)
    return slots
