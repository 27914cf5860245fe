"""Adaptive partners: a condition with ``adapt`` learns each participant's words as they play.

The pilot test: simulated speakers who use a private vocabulary (one everyday word per
class, unrelated to the classes) play a committed team through the real service with the
real Sentence-BERT; the static listener stays near chance, the adaptive one rises. The
adaptive state is rebuilt from the rounds log: a restarted service continues with the same
state, and every round's logged hash is the replayed state's.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from game_fixtures import (  # noqa: F401 - game_client (client) and game_models are fixtures
    LISTENS_AND_SPEAKS,
    app_on,
    game_client,
    game_models,
)
from sqlalchemy import select
from study_helpers import ADMIN_TOKEN
from test_game_study import create_game, export, next_round, refusal, rounds_of, send, start
from test_game_study import trial_of as round_of

from app.models import Participant, Round
from app.services.assets.lru import LruCache
from app.services.game import adaptation, play
from app.services.participation import runs
from app.services.pilot import find_study, run_pilot

PRIVATE = {
    "airplane": "banana",
    "automobile": "violin",
    "bird": "pencil",
    "cat": "river",
    "deer": "candle",
    "dog": "mountain",
    "frog": "umbrella",
    "horse": "ladder",
    "ship": "garden",
    "truck": "coffee",
}
"""One private word per class, none of them a class name or related to one."""
ROUNDS, BLOCK, PEOPLE = 30, 10, 12
sqlite_only = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)


def private_captions(tmp_path: Path) -> Path:
    path = tmp_path / "private.csv"
    path.write_text("class,text\n" + "".join(f"{c},{w}\n" for c, w in PRIVATE.items()))
    return path


def two_groups(client: TestClient, admin: dict[str, str], **spec: object) -> dict:
    return create_game(
        client,
        admin,
        conditions=[
            {"name": "static", "team": LISTENS_AND_SPEAKS},
            {"name": "adaptive", "team": LISTENS_AND_SPEAKS, "adapt": True},
        ],
        **spec,
    )


@sqlite_only
def test_an_adaptive_listener_learns_a_private_vocabulary(
    client: TestClient, admin: dict[str, str], tmp_path: Path
) -> None:
    study = two_groups(client, admin, trials_per_participant=ROUNDS, candidates=2)
    app = client.app
    with app.state.sessions() as session:  # type: ignore[attr-defined]
        made = find_study(session, study["slug"])
        res = app.state.resources  # type: ignore[attr-defined]
        report = run_pilot(session, made, res, 2 * PEOPLE, captions=private_captions(tmp_path))
    assert report.participants == 2 * PEOPLE and report.trials == 2 * PEOPLE * ROUNDS
    played = export_rounds(client, admin, study)
    assert {r["message"] for r in played} == set(PRIVATE.values())
    first, last = block_accuracy(played, 0), block_accuracy(played, ROUNDS // BLOCK - 1)
    figures = f"first block {first}, last block {last}"
    # Chance is 1/2: the static listener does not understand the words and stays near it.
    assert abs(last["static"] - 0.5) <= 0.15 and abs(first["static"] - 0.5) <= 0.15, figures
    # The adaptive one learns them as it plays: it rises over the rounds, far above chance.
    assert last["adaptive"] >= first["adaptive"] + 0.2, figures
    assert last["adaptive"] >= last["static"] + 0.3, figures
    assert all(r["adaptation_sha256"] for r in played if r["group"] == "adaptive")
    assert not any(r["adaptation_sha256"] for r in played if r["group"] == "static")


NONSENSE = {
    "airplane": "tove",
    "automobile": "gimble",
    "bird": "zup",
    "cat": "plonk",
    "deer": "vorn",
    "dog": "snib",
    "frog": "quell",
    "horse": "mox",
    "ship": "tarp",
    "truck": "bev",
}
"""Made-up syllables, one per class (the benchmark's are other ones)."""


def pilot_accuracy(
    client: TestClient, admin: dict[str, str], captions: Path, people: int
) -> tuple[list[dict], list[dict[str, float]]]:
    """A pilot of ``people`` per group, static and adaptive, speaking ``captions``; the
    rounds and the accuracy of each block."""
    study = two_groups(client, admin, trials_per_participant=ROUNDS, candidates=2)
    app = client.app
    with app.state.sessions() as session:  # type: ignore[attr-defined]
        made = find_study(session, study["slug"])
        res = app.state.resources  # type: ignore[attr-defined]
        run_pilot(session, made, res, 2 * people, captions=captions)
    played = export_rounds(client, admin, study)
    return played, [block_accuracy(played, b) for b in range(ROUNDS // BLOCK)]


@sqlite_only
def test_an_adaptive_listener_learns_nonsense_syllables(
    client: TestClient, admin: dict[str, str], tmp_path: Path
) -> None:
    path = tmp_path / "nonsense.csv"
    path.write_text("class,text\n" + "".join(f"{c},{w}\n" for c, w in NONSENSE.items()))
    played, blocks = pilot_accuracy(client, admin, path, people=6)
    assert {r["message"] for r in played} == set(NONSENSE.values())
    first, last = blocks[0], blocks[-1]
    # The team cannot read made-up words (chance is 1/2); the memory of the text can.
    assert abs(last["static"] - 0.5) <= 0.2, blocks
    assert last["adaptive"] >= first["adaptive"] + 0.15, blocks
    assert last["adaptive"] >= last["static"] + 0.25, blocks


@sqlite_only
def test_ordinary_captions_are_not_hurt(client: TestClient, admin: dict[str, str]) -> None:
    captions = Path(__file__).resolve().parents[2] / "bench/data/captions-test.csv"
    _, blocks = pilot_accuracy(client, admin, captions, people=6)
    static, adaptive = (float(np.mean([b[group] for b in blocks])) for group in blocks[0])
    # Both groups read captions well; the groups are different people (other pictures and
    # captions), so 0.05 of slack, about the spread of 180 rounds at 0.95.
    assert static >= 0.85 and adaptive >= static - 0.05, blocks


def export_rounds(client: TestClient, admin: dict[str, str], study: dict) -> list[dict]:
    url = f"/api/v1/studies/{study['id']}/export/rounds.csv?include_pilot=true"
    response = client.get(url, headers=admin)
    assert response.status_code == 200, response.text
    return list(csv.DictReader(io.StringIO(response.text)))


def block_accuracy(rows: list[dict], block: int) -> dict[str, float]:
    """Accuracy per group over the rounds of one block of ``BLOCK`` rounds."""
    shown = [r for r in rows if int(r["round"]) // BLOCK == block]
    return {
        group: round(float(np.mean([r["correct"] == "1" for r in shown if r["group"] == group])), 3)
        for group in ("static", "adaptive")
    }


# --- the state: replayed from the log, kept across a restart and between workers ------------


def speak_privately(client: TestClient, html: str) -> str:
    """Play the round ``html`` shows with the target's private word; returns the next page."""
    trial = round_of(client, html)
    return next_round(client, send(client, html, message=PRIVATE[str(trial.target_class)]))


def fresh_worker(monkeypatch: pytest.MonkeyPatch) -> tuple[object, object]:
    """Give the adaptation module empty caches, as a restarted or another worker has;
    returns the caches it had."""
    had = (adaptation.MEMORIES, adaptation.ADAPTIVE)
    monkeypatch.setattr(adaptation, "MEMORIES", LruCache(8))
    monkeypatch.setattr(adaptation, "ADAPTIVE", LruCache(8))
    return had


def test_the_state_is_rebuilt_from_the_log_after_a_restart(
    client: TestClient,
    admin: dict[str, str],
    installed: tuple[Path, Path],
    game_models: Path,  # noqa: F811
    database_url: str,
    embedder: object,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    study = create_game(
        client,
        admin,
        trials_per_participant=8,
        candidates=3,
        conditions=[{"name": "adaptive", "team": LISTENS_AND_SPEAKS, "adapt": True}],
    )
    page, html = start(client, study["slug"], "learner")
    token = page.rsplit("/", 1)[1]
    for number in range(5):
        played = round_of(client, html)
        html = speak_privately(client, html)
        if number == 2:  # a second submit of a played round teaches nothing twice
            again = client.post(f"{page}/trial/{played.public_id}", data={"message": "ship"})
            assert again.status_code == 200 and "/feedback/" in str(again.url)
    # What this worker would answer in round 5: its cached state, up to date.
    res = client.app.state.resources  # type: ignore[attr-defined]
    assert adaptation.MEMORIES.get(token) is not None
    trial = round_of(client, html)
    word = PRIVATE[str(trial.target_class)]
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        run = runs.by_token(session, token)
        memory = adaptation.memory_before(session, run.id, token, 5, res)
        assert memory is not None and memory.through == 5
        team = res.teams[LISTENS_AND_SPEAKS]
        classes = [res.image_class(i) for i in trial.image_ids]
        heard = play.listen(res, team, word, run.trials[5], classes, np.zeros(3))
        expected = play.adapted(heard, memory, run.trials[5], res)
    assert expected.probabilities != heard.probabilities  # the state changes the answer
    # A restarted service on the same database plays round 5 exactly so.
    client.app.state.engine.dispose()  # type: ignore[attr-defined]
    first_worker = fresh_worker(monkeypatch)
    with app_on(installed, game_models, database_url, embedder) as restarted:
        html = restarted.get(page).text
        assert round_of(restarted, html).public_id == trial.public_id
        html = speak_privately(restarted, html)
        fifth = rounds_of(restarted)[-1]
        assert fifth.index == 5 and fifth.probabilities == expected.probabilities
        assert fifth.adaptation_sha256 == memory.sha256
        # The first worker, which missed round 5, catches up from the log in round 6.
        monkeypatch.setattr(adaptation, "MEMORIES", first_worker[0])
        monkeypatch.setattr(adaptation, "ADAPTIVE", first_worker[1])
        speak_privately(restarted, html)
        assert_log_replays(restarted, token)
    restarted.app.state.engine.dispose()  # type: ignore[attr-defined]


def assert_log_replays(client: TestClient, token: str) -> None:
    """Every logged round's state hash is the state replayed from the rounds before it."""
    res = client.app.state.resources  # type: ignore[attr-defined]
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        participant = session.scalars(select(Participant).where(Participant.token == token)).one()
        played = session.scalars(
            select(Round).where(Round.participant_id == participant.id).order_by(Round.index)
        ).all()
        assert [r.index for r in played] == list(range(7))
        hashes = [adaptation.replay(session, participant.id, r.index, res).sha256 for r in played]
        assert [r.adaptation_sha256 for r in played] == hashes
        assert len(set(hashes)) == len(hashes)  # every speaker round taught it something
        assert len(adaptation.replay(session, participant.id, 7, res).heard) == 7


# --- the setting --------------------------------------------------------------------------------


@sqlite_only
def test_adapt_is_a_condition_setting_of_game_studies(
    client: TestClient, admin: dict[str, str]
) -> None:
    made = two_groups(client, admin, roles="alternate")
    assert [c["adapt"] for c in made["conditions"]] == [False, True]
    assert "roles 'listener' has none" in refusal(
        client,
        admin,
        roles="listener",
        conditions=[{"name": "a", "team": LISTENS_AND_SPEAKS, "adapt": True}],
    )
    token_study = {
        "name": "T",
        "kind": "token",
        "conditions": [{"name": "b", "baseline": True, "adapt": True}],
    }
    refused = client.post("/api/v1/studies", json=token_study, headers=admin)
    assert refused.status_code == 422 and "adapt applies to game studies" in refused.text
    # An edit may turn it off (or on) until someone starts.
    url = f"/api/v1/studies/{made['id']}"
    off = [{"name": n, "team": LISTENS_AND_SPEAKS} for n in ("static", "adaptive")]
    edited = client.patch(url, json={"conditions": off}, headers=admin)
    assert edited.status_code == 200, edited.text
    assert [c["adapt"] for c in edited.json()["conditions"]] == [False, False]
    # The admin form: a group line ends in ", adapt".
    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200
    assert "Add adaptive" in client.get("/admin").text
    form = {"name": "Form", "kind": "game", "roles": "speaker", "trials_per_participant": "4"}
    lines = f"plain = {LISTENS_AND_SPEAKS}\r\nlearns = {LISTENS_AND_SPEAKS}, adapt"
    page = client.post("/admin/studies", data={**form, "conditions": lines})
    assert page.status_code == 200 and 'id="adapt-learns"' in page.text
    assert 'id="adapt-plain"' not in page.text and f"{LISTENS_AND_SPEAKS}, adapt" in page.text
    wrong = client.post(
        "/admin/studies", data={**form, "conditions": f"x = {LISTENS_AND_SPEAKS}, fast"}
    )
    assert wrong.status_code == 422 and "only &#39;adapt&#39; may follow" in wrong.text


@sqlite_only
def test_static_rounds_log_no_state_and_adaptive_ones_export_it(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = two_groups(client, admin, trials_per_participant=2)
    for worker in ("one", "two"):
        page, html = start(client, study["slug"], worker)
        for _ in range(2):
            html = speak_privately(client, html)
    by_group: dict[str, list[str]] = {}
    for row in export(client, admin, study, "rounds"):
        by_group.setdefault(row["group"], []).append(row["adaptation_sha256"])
    assert by_group["static"] == ["", ""]
    empty, after_one = by_group["adaptive"]
    assert empty == adaptation.EMPTY.sha256 and after_one not in ("", empty)
