"""Messages the agent cannot read (issue 33, item 3): the real Sentence-BERT scores what a
message means to the agent; a game sends an unreadable message back once (a stored refusal,
not a round), plays the second as it is, and exports the refusals."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from game_fixtures import LISTENS_AND_SPEAKS, game_client, game_models  # noqa: F401 - fixtures
from sqlalchemy import select
from study_helpers import TRIAL_FORM, enter
from test_game_study import create_game, export, rounds_of, start

from agents import evaluation, language
from app.models import REFUSAL_EVENT, GameEvent

PLAYED = (
    "dog",
    "cat",
    "a red car",
    "a small black cat",
    "a smal blak cat",
    "truck 3",
    "42 cars",
    "automobile",
    "7",
    "the one on the left",
    "brwn horse",
)
"""English, short, misspelt, numbers, class names: the agent reads them."""
ASKED = (
    "🦌",
    "🐸🐸",
    "猫",
    "猫が雪の上にいる",
    "кошка на снегу",
    "Лошадь",
    "سيارة حمراء",
    "un gato negro en la nieve",
    "el perro corre en el parque",
    "eine kleine schwarze Katze",
    "der Hund läuft",
    "le chat noir",
    "Hund",
    "asdf qwer",
    "qwertyuiop",
    "lorem ipsum",
)
"""Emoji, other scripts, other languages, random letters: it hardly can."""


def test_the_measure_passes_english_and_catches_what_minilm_cannot_read(
    embedder: language.BertEmbedder,
) -> None:
    scores = embedder.readability([*PLAYED, *ASKED])
    read = dict(zip([*PLAYED, *ASKED], scores, strict=True))
    assert [t for t in PLAYED if not read[t].readable] == []
    assert [t for t in ASKED if read[t].readable] == []
    # Emoji and Chinese all become "[UNK]": no word the vocabulary knows.
    assert read["🦌"].known_words == read["猫"].known_words == 0
    assert read["dog"].similarity == pytest.approx(1.0, abs=1e-4)  # a PCA sentence itself


def test_the_captions_shipped_with_the_project_are_all_read(
    embedder: language.BertEmbedder,
) -> None:
    captions = evaluation.load_captions(Path(__file__).parents[1] / "data" / "captions.csv")
    texts = [text for per_class in captions.values() for text in per_class]
    assert texts and all(score.readable for score in embedder.readability(texts))


@pytest.fixture
def client(game_client: TestClient) -> TestClient:  # noqa: F811
    return game_client


def refusals(client: TestClient) -> list[GameEvent]:
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        found = list(session.scalars(select(GameEvent).where(GameEvent.kind == REFUSAL_EVENT)))
        session.expunge_all()
        return found


def test_an_unreadable_message_is_sent_back_once_then_played_as_it_is(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_game(client, admin, trials_per_participant=2)
    page, html = start(client, study["slug"], "russian")
    action = TRIAL_FORM.search(html)
    assert action
    asked = client.post(action.group(1), data={"message": "кошка на снегу"})
    assert asked.status_code == 422
    assert "The agent reads English only" in asked.text
    assert 'value="кошка на снегу"' in asked.text  # the form keeps it, to edit or resend
    assert rounds_of(client) == []
    (refusal,) = refusals(client)
    assert refusal.round == 0 and refusal.pair_id is None
    assert refusal.data is not None and refusal.data["message"] == "кошка на снегу"
    assert refusal.data["similarity"] < language.READABLE_SIMILARITY
    # Sent again, it is played as it is: the participant was told once.
    again = client.post(action.group(1), data={"message": "кошка на снегу"}, follow_redirects=False)
    assert again.status_code == 303 and "/feedback/" in again.headers["location"]
    (played,) = rounds_of(client)
    assert played.message == "кошка на снегу"
    assert len(refusals(client)) == 1
    # The next round asks afresh; English is played at once.
    html = client.get(page).text
    action = TRIAL_FORM.search(html)
    assert action
    assert client.post(action.group(1), data={"message": "🐸"}).status_code == 422
    done = client.post(action.group(1), data={"message": "a frog"}, follow_redirects=False)
    assert done.status_code == 303
    assert [r.message for r in rounds_of(client)] == ["кошка на снегу", "a frog"]
    rows = export(client, admin, study, "refusals")
    assert [(r["round"], r["message"]) for r in rows] == [("0", "кошка на снегу"), ("1", "🐸")]
    assert rows[0]["worker_id"] == "russian" and rows[0]["completed"] == "1"
    assert float(rows[0]["similarity"]) < float(rows[0]["threshold"])


def test_the_instructions_say_which_language_the_agent_reads(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_game(client, admin)
    page = enter(client, study["slug"], participant="reader-2")
    shown = client.post(f"{page}/consent", data={"agree": "yes"}).text
    said = re.sub(r"\s+", " ", shown)
    assert "Write your messages in English." in said and "reads English only" in said
    assert "MiniLM" not in said and "BERT" not in said  # the model could tell the group
    listening = create_game(client, admin, roles="listener")
    page = enter(client, listening["slug"], participant="reader-3")
    shown = client.post(f"{page}/consent", data={"agree": "yes"}).text
    assert "Write your messages in English." not in shown  # nothing to write: nothing to say


def test_a_person_who_listens_gets_the_message_as_it_is_written(client: TestClient) -> None:
    from test_paired_games import arrive, other_browser, people_study

    study = people_study(client)
    b = other_browser(client)
    page_a, page_b = arrive(client, study["slug"], "A"), arrive(b, study["slug"], "B")
    speaker, page = (
        (client, page_a) if "Tell your partner" in client.get(page_a).text else (b, page_b)
    )
    listener, listener_page = (b, page_b) if speaker is client else (client, page_a)
    html = speaker.get(page).text
    action = TRIAL_FORM.search(html)
    assert action
    sent = speaker.post(action.group(1), data={"message": "кошка на снегу"}, follow_redirects=False)
    assert sent.status_code == 303  # sent at once: a person reads it
    assert "кошка на снегу" in listener.get(listener_page).text
    assert refusals(client) == []


def test_an_adaptive_listener_plays_every_message(
    client: TestClient, admin: dict[str, str]
) -> None:
    # It learns the participant's own words, in whatever language.
    adaptive = [{"name": "adaptive", "team": LISTENS_AND_SPEAKS, "adapt": True}]
    study = create_game(client, admin, trials_per_participant=2, conditions=adaptive)
    _, html = start(client, study["slug"], "teacher")
    action = TRIAL_FORM.search(html)
    assert action
    sent = client.post(action.group(1), data={"message": "кошка на снегу"}, follow_redirects=False)
    assert sent.status_code == 303
    assert refusals(client) == []


def test_a_message_is_encoded_once_for_its_token_and_its_meaning_check(
    client: TestClient, admin: dict[str, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    encoder = client.app.state.resources.embedder().encoder  # type: ignore[attr-defined]
    encoded: list[str] = []
    real = encoder.encode

    def counting(texts: list[str], *args: object, **kwargs: object) -> object:
        encoded.extend(texts)
        return real(texts, *args, **kwargs)

    monkeypatch.setattr(encoder, "encode", counting)  # the real encode, counted
    study = create_game(client, admin, trials_per_participant=2)
    _, html = start(client, study["slug"], "once")
    action = TRIAL_FORM.search(html)
    assert action
    unread = "kot na sniegu lezy tutaj"
    assert client.post(action.group(1), data={"message": unread}).status_code == 422
    sent = client.post(action.group(1), data={"message": unread}, follow_redirects=False)
    assert sent.status_code == 303
    assert encoded.count(unread) == 1  # asked, then played: one encode for both
    (refusal,) = refusals(client)
    assert refusal.data is not None
    monkeypatch.undo()
    (direct,) = client.app.state.resources.embedder().readability([unread])  # type: ignore[attr-defined]
    assert refusal.data["similarity"] == direct.similarity
    assert refusal.data["known_words"] == direct.known_words
