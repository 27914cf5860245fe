"""The counterbalanced design: balance of classes, pairs, targets and positions over slots
(pure functions, fast), reproducibility from the seed, and slots as the service assigns them."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session
from study_helpers import create_study, enter, start_at_once

from agents import data
from app.models import Condition, Participant, Study
from app.schemas import DEFAULT_PAIRS
from app.services import design, start
from app.services.participation import entry, runs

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
        assert set(row.classes) <= set(row.pair) and len(row.classes) == 6
        # Slots s and s + 4 interpret the same pair, a block of two: opposite targets.
        partner = next(r for r in rows if r.group == row.group and r.slot == row.slot ^ 4)
        assert partner.pair == row.pair
        assert all(a != b for a, b in zip(row.classes, partner.classes, strict=True))
    a_pairs = [r.pair for r in rows if r.group == "A"]
    assert Counter(a_pairs) == Counter({p: 2 for p in DEFAULT_PAIRS})
    assert a_pairs == [r.pair for r in rows if r.group == "B"]  # groups matched slot by slot


# --- answers: balanced across participants, independent within one ---------------------------

HOLDOUT = ("cat", "truck")
SEEN = [c for c in data.CLASSES if c not in HOLDOUT]
Trials = list[tuple[Sequence[Any], Any]]
"""One participant's answered trials: (the candidates shown, in screen order; the answer)."""


def _game(k: int, rounds: int, roles: str = "listener", seed: int = 3) -> Study:
    config = {"roles": roles, "candidates": k, "block_rounds": 4, "seed": seed}
    return Study(kind="game", trials_per_participant=rounds, config=config)


def _token(trials: int, pairs: Sequence[tuple[str, str]] = DEFAULT_PAIRS, seed: int = 3) -> Study:
    config = {"seed": seed, "pairs": [list(p) for p in pairs]}
    return Study(kind="token", trials_per_participant=trials, config=config)


def _shows_pair(r: design.GameRound) -> bool:
    return set(HOLDOUT) <= set(r.classes)


def _block_slots(block: int, m: int, shares: int = 1, design_index: int = 0) -> list[int]:
    """The slots of block ``block`` of m participants who share a design: their slots are
    ``design_index``, ``design_index + shares``, ... (alternating roles: shares = 2)."""
    return [(block * m + member) * shares + design_index for member in range(m)]


@pytest.mark.parametrize("roles", ["listener", "alternate"])
@pytest.mark.parametrize("k", [2, 3, 5])
def test_game_positions_are_balanced_over_each_block_of_k(k: int, roles: str) -> None:
    study, rounds, blocks = _game(k, 9, roles), 9, 3
    shares = 2 if roles == "alternate" else 1
    totals: Counter[tuple[str, int]] = Counter()
    for parity in range(shares):
        for block in range(blocks):
            slots = _block_slots(block, k, shares, parity)
            played = [design.game_order(study, 0, slot, HOLDOUT) for slot in slots]
            for r in range(rounds):
                assert len({p[r].role for p in played}) == 1  # one design: one role pattern
                assert sorted(p[r].target_position for p in played) == list(range(k))
            totals.update((p[r].role, p[r].target_position) for p in played for r in range(rounds))
    for role in {role for role, _ in totals}:
        assert spread(totals, [(role, i) for i in range(k)]) == 0, totals


@pytest.mark.parametrize("k", [2, 4])
def test_game_target_classes_are_balanced_over_blocks(k: int) -> None:
    """The j-th seen target of the 8 participants of a block covers the seen classes; the
    j-th Out round of a block of k picks each of the pair's classes once (the rest seen)."""
    study, blocks = _game(k, 12), 3
    seen_totals: Counter[str] = Counter()
    for block in range(blocks):
        played = [design.game_order(study, 0, s, HOLDOUT) for s in _block_slots(block, 8)]
        seen_targets = [[r.target for r in p if not r.held_out] for p in played]
        for j in range(min(len(t) for t in seen_targets)):
            column = [t[j] for t in seen_targets]
            assert sorted(column) == sorted(SEEN), (block, j)
            seen_totals.update(column)
    assert spread(seen_totals, SEEN) == 0
    pair_totals: Counter[str] = Counter()
    for block in range(blocks):
        played = [design.game_order(study, 0, s, HOLDOUT) for s in _block_slots(block, k)]
        outs = [[r for r in p if _shows_pair(r)] for p in played]
        assert all(len(o) == 6 for o in outs)  # half of the 12 rounds
        for j in range(6):
            kinds = Counter(o[j].target if o[j].held_out else "seen" for o in outs)
            assert kinds == Counter({"cat": 1, "truck": 1, "seen": k - 2}), (block, j)
            pair_totals.update(o[j].target for o in outs if o[j].held_out)
    assert pair_totals["cat"] == pair_totals["truck"] == blocks * 6


def test_all_class_game_targets_are_balanced_over_blocks_of_ten() -> None:
    study = _game(2, 7)
    for block in range(2):
        played = [design.game_order(study, 0, s, None) for s in _block_slots(block, 10)]
        for r in range(7):
            assert sorted(p[r].target for p in played) == sorted(data.CLASSES)
            assert not any(p[r].held_out for p in played)


@pytest.mark.parametrize("n_pairs", [1, 2, 4])
def test_token_classes_and_positions_are_balanced_over_each_pairs_participants(
    n_pairs: int,
) -> None:
    pairs = list(DEFAULT_PAIRS[:n_pairs])
    study, trials, blocks = _token(9, pairs), 9, 3
    for index in range(n_pairs):
        kinds: Counter[str] = Counter()
        places: Counter[bool] = Counter()
        for block in range(blocks):
            slots = _block_slots(block, 2, n_pairs, index)
            planned = [design.token_order(study, 0, s, pairs) for s in slots]
            (pair,) = {p for p, _ in planned}
            for t in range(trials):
                a, b = (trial[t] for _, trial in planned)
                assert {a.target, b.target} == set(pair) == {a.distractor, b.distractor}
                assert a.target_first != b.target_first
            kinds.update(_kind(trial.target) for _, ts in planned for trial in ts)
            places.update(trial.target_first for _, ts in planned for trial in ts)
        assert kinds["animal"] == kinds["vehicle"] == places[True] == places[False] == 27


def _kind(cls: str) -> str:
    return "vehicle" if cls in data.VEHICLES else "animal"


def test_one_participants_answers_are_not_balanced() -> None:
    """Exact balance within a participant is what feedback gives away; here the counts vary
    from participant to participant (only Out rounds stay half, visible anyway)."""
    study = _game(2, 10)
    firsts: Counter[int] = Counter()  # participants by how many targets were first
    pair_firsts: Counter[int] = Counter()  # ... by how many targets were the pair's cat
    outs: Counter[int] = Counter()  # ... by how many rounds showed the pair
    for slot in range(100):
        played = design.game_order(study, 0, slot, HOLDOUT)
        firsts[sum(r.target_position == 0 for r in played)] += 1
        pair_firsts[sum(r.target == "cat" for r in played)] += 1
        outs[sum(_shows_pair(r) for r in played)] += 1
    assert len(firsts) >= 4 and len(pair_firsts) >= 3, (firsts, pair_firsts)
    assert outs == Counter({5: 100})
    tokens = Counter(
        sum(
            _kind(t.target) == "animal"
            for t in design.token_order(_token(10), 0, s, DEFAULT_PAIRS)[1]
        )
        for s in range(0, 400, 4)
    )
    assert len(tokens) >= 4, tokens


def counting_score(participants: Sequence[Trials], m: int) -> tuple[int, int]:
    """(right, trials) of a participant who counts: trusting that their trials hold each of
    m answers equally often, they pick the candidate with the most trials left (the first
    on a tie) and learn the answer after each trial, as game feedback tells them."""
    right = total = 0
    for trials in participants:
        quota = -(-len(trials) // m)
        met: Counter[Any] = Counter()
        for candidates, answer in trials:
            right += max(candidates, key=lambda c: quota - met[c]) == answer
            total += 1
            met[answer] += 1
    return right, total


def old_dealing(levels: Sequence[Any], n: int, k: int, people: int) -> list[Trials]:
    """The design this one replaced: each participant's n answers run through the levels in
    turn (``[j % m for j in range(n)]``, from a random start), shuffled; the other k - 1
    candidates are random other levels, all in random screen order."""
    rng = np.random.default_rng(0)
    dealt = []
    for _ in range(people):
        start = int(rng.integers(len(levels)))
        trials: Trials = []
        for j in rng.permutation(n):
            answer = levels[(start + int(j)) % len(levels)]
            others = [level for level in levels if level != answer]
            picked = [others[int(i)] for i in rng.choice(len(others), k - 1, replace=False)]
            shown = [answer, *picked]
            trials.append(([shown[int(i)] for i in rng.permutation(k)], answer))
        dealt.append(trials)
    return dealt


PEOPLE = 80


def _game_rounds(m: int, holdout: tuple[str, str] | None, keep: Any) -> list[Trials]:
    """(candidates, answer) of the kept listener rounds of one participant per block of m
    (slots 0, m, 2m, ...: members of one block are not independent of each other)."""
    study = _game(2, 20)
    return [
        [kept for r in design.game_order(study, 0, slot, holdout) if (kept := keep(r))]
        for slot in range(0, PEOPLE * m, m)
    ]


def _token_trials(keep: Any) -> list[Trials]:
    study = _token(10, [HOLDOUT])
    return [
        [keep(t) for t in design.token_order(study, 0, s, [HOLDOUT])[1]]
        for s in range(0, 2 * PEOPLE, 2)
    ]


COUNTED: dict[str, tuple[int, Any, Any]] = {
    # name: (m, the real design's trials, the old dealing's)
    "game position": (
        2,
        lambda: _game_rounds(2, None, lambda r: ((0, 1), r.target_position)),
        lambda: old_dealing([0, 1], 20, 2, PEOPLE),
    ),
    "game held-out class": (
        2,
        lambda: _game_rounds(2, HOLDOUT, lambda r: (r.classes, r.target) if r.held_out else None),
        lambda: old_dealing(list(HOLDOUT), 10, 2, PEOPLE),
    ),
    "game seen class": (
        8,
        lambda: _game_rounds(8, HOLDOUT, lambda r: None if r.held_out else (r.classes, r.target)),
        lambda: old_dealing(SEEN, 10, 2, PEOPLE),
    ),
    "token class": (
        2,
        lambda: _token_trials(lambda t: (HOLDOUT, t.target)),
        lambda: old_dealing(list(HOLDOUT), 10, 2, PEOPLE),
    ),
    "token position": (
        2,
        lambda: _token_trials(lambda t: ((True, False), t.target_first)),
        lambda: old_dealing([True, False], 10, 2, PEOPLE),
    ),
}


@pytest.mark.parametrize("name", list(COUNTED))
def test_counting_what_came_up_picks_at_chance(name: str) -> None:
    """The reporter's strategy scored 102 of 160 at k = 2 on positions; on this design it
    stays within the binomial 99.9% interval of chance (1/2), on the old dealing far above."""
    m, real, old = COUNTED[name]
    right, total = counting_score(real(), m)
    assert total >= 160
    half_width = 3.29 * math.sqrt(total / 4)
    assert abs(right - total / 2) <= half_width, (name, right, total)
    right, total = counting_score(old(), m)
    assert right > total / 2 + half_width, (name, right, total)


def test_k4_out_rounds_make_every_picture_equally_likely_the_target() -> None:
    """Out rounds show both of the pair's classes; the target is either of them or either
    seen picture equally often, wherever they sit on screen."""
    study, k = _game(4, 10), 4
    ranks: Counter[int] = Counter()
    positions: Counter[int] = Counter()
    for slot in range(200):
        for r in design.game_order(study, 0, slot, HOLDOUT):
            assert len(set(r.classes)) == k and r.classes[r.target_position] == r.target
            assert r.held_out == (r.target in HOLDOUT)
            if not _shows_pair(r):
                assert not set(r.classes) & set(HOLDOUT)
                continue
            # The pictures ranked: the pair's in screen order, then the seen ones.
            ranked = [c for c in r.classes if c in HOLDOUT] + [
                c for c in r.classes if c not in HOLDOUT
            ]
            ranks[ranked.index(r.target)] += 1
            positions[r.target_position] += 1
    n = sum(ranks.values())
    assert n == 1000
    for counts in (ranks, positions):
        for i in range(k):
            assert abs(counts[i] - n / k) <= 3.29 * math.sqrt(n / k * (1 - 1 / k)), counts


def test_game_and_token_designs_are_functions_of_the_seed() -> None:
    for roles in ("listener", "alternate"):
        rounds = [design.game_order(_game(3, 8, roles), 1, s, HOLDOUT) for s in range(6)]
        assert rounds == [design.game_order(_game(3, 8, roles), 1, s, HOLDOUT) for s in range(6)]
        assert rounds != [
            design.game_order(_game(3, 8, roles, seed=4), 1, s, HOLDOUT) for s in range(6)
        ]
    planned = [design.token_order(_token(6), 0, s, DEFAULT_PAIRS) for s in range(8)]
    assert planned == [design.token_order(_token(6), 0, s, DEFAULT_PAIRS) for s in range(8)]
    assert planned != [design.token_order(_token(6, seed=4), 0, s, DEFAULT_PAIRS) for s in range(8)]
    settings = {"roles": "alternate", "candidates": 2, "block_rounds": 2}
    rows = design.plan(_study("game", 6, 5, **settings), res=None, slots=4)  # type: ignore[arg-type]
    assert rows == design.plan(_study("game", 6, 5, **settings), res=None, slots=4)  # type: ignore[arg-type]
    game = _study("game", 6, 5, **settings)
    for row in rows:
        group = next(c.position for c in game.conditions if c.name == row.group)
        played = design.game_order(game, group, row.slot, None)
        assert row.classes == [r.target for r in played]
        assert row.roles == tuple(r.role for r in played)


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
            ids = entry.PlatformIds("pilot", f"pilot-{i}")
            p = entry.enter(session, study_row, ids, salt=None, pilot=True)
            run = runs.by_token(session, p.token)
            start.consent(session, run, agree=True)
            start.start(session, run, res)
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
    start_at_once(engine, res, pages)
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
