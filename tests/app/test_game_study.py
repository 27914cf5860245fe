"""Game studies end to end through HTTP: a person and a committed team play the reference
game in both roles, with the real Sentence-BERT, feedback, rewards, the rounds log and its
export; bad messages and repeated submits change nothing; listener pages leak no target."""

from __future__ import annotations

import csv
import io
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from game_fixtures import (  # noqa: F401 - game_client (client) and game_models are fixtures
    LISTENS_AND_SPEAKS,
    ONE_HOT,
    SPEAKS_2D,
    game_client,
    game_models,
)
from sqlalchemy import func, select
from study_helpers import ADMIN_TOKEN, CHOICE, TRIAL_FORM, enter

from agents import data, language
from app.models import Round, Study, Trial
from app.services import design
from app.services.game import play

FEEDBACK = re.compile(r'href="(/p/[^"]+)" autofocus>(Next round|Finish)<')
SVG = re.compile(r"<svg\b.*?</svg>", re.DOTALL)
IMAGE_URL = re.compile(r'src="(/p/[^"]+\.png)"')
sqlite_only = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)


def create_game(client: TestClient, admin: dict[str, str], **spec: object) -> dict:
    body: dict[str, object] = {
        "name": "Game",
        "kind": "game",
        "roles": "speaker",
        "trials_per_participant": 4,
        "conditions": [{"name": "direct", "team": LISTENS_AND_SPEAKS}],
    }
    body.update(spec)
    response = client.post("/api/v1/studies", json=body, headers=admin)
    assert response.status_code == 201, response.text
    return response.json()


def refusal(client: TestClient, admin: dict[str, str], **spec: object) -> str:
    body: dict[str, object] = {"name": "G", "kind": "game", "roles": "speaker"}
    body.update(spec)
    response = client.post("/api/v1/studies", json=body, headers=admin)
    assert response.status_code == 422, response.text
    return str(response.json()["detail"])


def start(client: TestClient, slug: str, worker: str) -> tuple[str, str]:
    """Enter, consent and start; returns (participant page, the first round's HTML)."""
    page = enter(client, slug, participant=worker)
    client.post(f"{page}/consent", data={"agree": "yes"})
    html = client.post(f"{page}/start").text
    return page, html


def trial_of(client: TestClient, html: str) -> Trial:
    """The round a page shows, from the database (the tests' view of what a person sees)."""
    action = TRIAL_FORM.search(html)
    assert action, html
    public_id = action.group(1).rsplit("/", 1)[1]
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        trial = session.scalars(select(Trial).where(Trial.public_id == public_id)).one()
        session.expunge(trial)
        return trial


def rounds_of(client: TestClient) -> list[Round]:
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        played = list(session.scalars(select(Round).order_by(Round.participant_id, Round.index)))
        session.expunge_all()
        return played


def label_of(trial: Trial) -> str:
    return language.LABELS[data.CLASSES.index(str(trial.target_class))]


def describe(trial: Trial) -> str:
    """What a person who sees the marked picture might write."""
    return f"a photo of a {label_of(trial)}"


def send(client: TestClient, html: str, **form: str) -> str:
    """Post a round's form as a browser without JavaScript does; returns the feedback page."""
    action = TRIAL_FORM.search(html)
    assert action, html
    response = client.post(action.group(1), data=form, follow_redirects=False)
    assert response.status_code == 303, response.text
    assert "/feedback/" in response.headers["location"]
    return client.get(response.headers["location"]).text


def next_round(client: TestClient, feedback: str) -> str:
    link = FEEDBACK.search(feedback)
    assert link, feedback
    return client.get(link.group(1)).text


def export(client: TestClient, admin: dict[str, str], study: dict, what: str) -> list[dict]:
    url = f"/api/v1/studies/{study['id']}/export/{what}.csv"
    response = client.get(url, headers=admin)
    assert response.status_code == 200, response.text
    return list(csv.DictReader(io.StringIO(response.text)))


# --- creating game studies ------------------------------------------------------------------


@sqlite_only
def test_game_studies_are_created_or_refused_with_a_sentence(
    client: TestClient, admin: dict[str, str]
) -> None:
    made = create_game(
        client,
        admin,
        roles="alternate",
        candidates=3,
        sigma=0.1,
        bonus_per_point=0.05,
        conditions=[{"name": "direct", "team": LISTENS_AND_SPEAKS}],
    )
    assert made["kind"] == "game" and made["conditions"][0]["team_sha256"]
    config = made["config"]
    assert (config["roles"], config["candidates"], config["sigma"]) == ("alternate", 3, 0.1)
    assert (config["bonus_per_point"], config["block_rounds"], config["split"]) == (
        0.05,
        5,
        "test",
    )
    both = [{"name": "two-d", "team": SPEAKS_2D}, {"name": "three-d", "team": LISTENS_AND_SPEAKS}]
    assert create_game(client, admin, roles="listener", conditions=both)["conditions"]
    assert create_game(client, admin, conditions=[{"name": "b", "baseline": True}])

    speaker_2d = refusal(client, admin, conditions=[{"name": "x", "team": SPEAKS_2D}])
    assert "reads no language" in speaker_2d and "speaker role" in speaker_2d
    one_hot = refusal(client, admin, roles="listener", conditions=[{"name": "x", "team": ONE_HOT}])
    assert "speaks 10-D tokens" in one_hot and "listener role" in one_hot
    baseline = refusal(
        client, admin, roles="alternate", conditions=[{"name": "b", "baseline": True}]
    )
    assert "baseline only listens" in baseline
    alternate_2d = refusal(
        client, admin, roles="alternate", conditions=[{"name": "x", "team": SPEAKS_2D}]
    )
    assert "reads no language" in alternate_2d
    team = [{"name": "x", "team": LISTENS_AND_SPEAKS}]
    assert "needs roles" in refusal(client, admin, roles=None, conditions=team)
    assert "at least one condition" in refusal(client, admin)
    assert "candidates" in refusal(client, admin, candidates=6, conditions=team)
    assert "attention checks" in refusal(client, admin, attention_checks=1, conditions=team)
    assert "sigma" in refusal(client, admin, sigma=-0.1, conditions=team)
    assert "unknown team" in refusal(client, admin, conditions=[{"name": "x", "team": "teams/no"}])


@sqlite_only
def test_the_admin_form_creates_a_game_study_with_two_groups(client: TestClient) -> None:
    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200
    form = client.get("/admin").text
    for name in ("roles", "candidates", "sigma", "bonus_per_point", "block_rounds"):
        assert f'name="{name}"' in form, name
    picker = re.search(r'id="conditions-game-teams">(.*?)</table>', form, re.S)
    assert picker and LISTENS_AND_SPEAKS in picker.group(1) and ONE_HOT not in picker.group(1)
    response = client.post(
        "/admin/studies",
        data={
            "name": "Two groups",
            "kind": "game",
            "roles": "alternate",
            "trials_per_participant": "4",
            "block_rounds": "2",
            "candidates": "3",
            "sigma": "0.05",
            "bonus_per_point": "",
            "conditions": "direct = teams/proto-bert-direct-cat-truck-s0\r\nagain = "
            "teams/proto-bert-direct-cat-truck-s0",
        },
    )
    assert response.status_code == 200, response.text
    page = response.text
    assert "reference game" in page and "rounds.csv" in page and "bonuses.csv" in page
    design_table = re.search(r'<table class="grid" id="design">(.*?)</table>', page, re.S)
    assert design_table and "cat–truck" in design_table.group(1)
    assert "<td>SSLL</td>" in design_table.group(1) and "<td>LLSS</td>" in design_table.group(1)
    bad = client.post(
        "/admin/studies",
        data={"name": "x", "kind": "game", "roles": "speaker", "sigma": "lots"},
    )
    assert bad.status_code == 422 and "must be a number" in bad.text


@sqlite_only
def test_edits_are_refused_like_new_studies(client: TestClient, admin: dict[str, str]) -> None:
    study = create_game(client, admin, conditions=[{"name": "b", "baseline": True}])
    url = f"/api/v1/studies/{study['id']}"
    refused = client.patch(url, json={"roles": "listener"}, headers=admin)
    assert refused.status_code == 422 and "baseline only listens" in refused.json()["detail"]
    assert client.get(url, headers=admin).json()["config"]["roles"] == "speaker"
    edited = client.patch(url, json={"candidates": 4, "sigma": 0.2}, headers=admin)
    assert edited.status_code == 200 and edited.json()["config"]["candidates"] == 4


@sqlite_only
def test_the_preview_and_instructions_explain_the_game(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_game(client, admin, roles="alternate", candidates=3, bonus_per_point=0.05)
    preview = client.get(
        f"/s/{study['slug']}", params={"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE", "hitId": "H"}
    )
    assert preview.status_code == 200 and "Nothing you do here is recorded" in preview.text
    assert len(re.findall(r'<img class="pixel" src="/s/', preview.text)) == 3
    assert "a bonus of 0.05" in preview.text
    page = enter(client, study["slug"], participant="reader")
    instructions = client.post(f"{page}/consent", data={"agree": "yes"}).text
    for said in ("4 rounds", "When you describe", "When you pick", "5 rounds of one", "0.75"):
        assert said in instructions, said
    own = create_game(client, admin, instructions_text="Play **well**.")
    page = enter(client, own["slug"], participant="reader")
    instructions = client.post(f"{page}/consent", data={"agree": "yes"}).text
    assert "Play <strong>well</strong>." in instructions and "When you describe" not in instructions
    assert "<strong>1 point</strong>" in instructions  # the scoring rule stays


# --- playing --------------------------------------------------------------------------------


def test_the_participant_speaks_and_the_agent_listens(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_game(client, admin, candidates=3, trials_per_participant=4, bonus_per_point=0.1)
    res = client.app.state.resources  # type: ignore[attr-defined]
    team = res.teams[LISTENS_AND_SPEAKS]
    page, html = start(client, study["slug"], "speaker-1")
    points = 0.0
    for number in range(1, 5):
        trial = trial_of(client, html)
        assert trial.role == "speaker" and f"Round {number} of 4" in html
        # The target is marked as the participant's own picture.
        marked = re.search(r'<figure class="candidate target" id="picture-(\d)">', html)
        assert marked and int(marked.group(1)) - 1 == trial.image_ids.index(trial.target_image)
        feedback = send(client, html, message=describe(trial))
        played = rounds_of(client)[-1]
        assert played.message == describe(trial) and played.trial_id == trial.id
        # The agent's pick is its listener's, heard through the team's lexicon (sigma 0).
        token = np.asarray(res.embedder().embed([played.message]))[0]
        assert np.allclose(played.message_token, token, atol=1e-5)
        assert np.allclose(played.heard, team.language_messages(token[None])[0], atol=1e-5)
        expected = play.pairwise_choice(
            team, np.asarray(played.heard), res.image_features(trial.image_ids)
        )
        assert np.allclose(played.probabilities, expected, atol=1e-5)
        assert played.choice == trial.image_ids[int(np.argmax(expected))]
        assert played.held_out == (trial.target_class in ("cat", "truck"))
        assert played.reward == play.reward(played.target_class, played.choice_class)
        points += played.reward
        assert ("Right!" in feedback) == played.correct
        assert f"Your score: <strong>{points:g}</strong>" in feedback
        assert f"a bonus of {round(points * 0.1, 2):.2f}" in feedback
        html = next_round(client, feedback)
    assert "Thank you" in html
    played = rounds_of(client)
    assert [r.index for r in played] == [0, 1, 2, 3]
    assert sum(r.correct for r in played) >= 2  # chance is 1 in 3; the team reads captions
    # The export holds the log exactly; bonuses.csv sums it per worker.
    rows = export(client, admin, study, "rounds")
    assert len(rows) == 4
    for row, r in zip(rows, played, strict=True):
        assert row["worker_id"] == "speaker-1" and row["group"] == "direct"
        assert int(row["round"]) == r.index and row["role"] == "speaker"
        assert json.loads(row["candidates"]) == r.candidates and row["choice"] == r.choice
        assert json.loads(row["probabilities"]) == r.probabilities
        assert json.loads(row["message_token"]) == r.message_token
        assert row["message"] == r.message and float(row["reward"]) == r.reward
        assert row["correct"] == str(int(r.correct)) and row["agent_token"] == ""
        assert row["team_sha256"] == team.sha256 and int(row["duration_ms"]) >= 0
        assert row["completed"] == "1" and row["completion_code"]
    (bonus,) = export(client, admin, study, "bonuses")
    assert bonus["worker_id"] == "speaker-1" and int(bonus["rounds"]) == 4
    assert float(bonus["points"]) == points and float(bonus["bonus"]) == round(points * 0.1, 2)


@sqlite_only
def test_the_agent_speaks_and_the_participant_listens(
    client: TestClient, admin: dict[str, str]
) -> None:
    conditions = [
        {"name": "three-d", "team": LISTENS_AND_SPEAKS},
        {"name": "two-d", "team": SPEAKS_2D},
    ]
    study = create_game(client, admin, roles="listener", conditions=conditions)
    res = client.app.state.resources  # type: ignore[attr-defined]
    for worker in ("listener-1", "listener-2"):  # the emptiest group: one each
        page, html = start(client, study["slug"], worker)
        for _ in range(4):
            trial = trial_of(client, html)
            team = res.teams[str(trial.team_id)]
            assert trial.role == "listener" and len(SVG.findall(html)) == 1
            spoken = team.speak(res.image_features([trial.target_image]))[0]
            assert np.allclose(trial.token, spoken, atol=1e-5)
            if team.comm_dim == 3:  # a projection of the language tokens, with its words
                assert trial.words and set(trial.words) <= set(play.WORDS)
                words = re.search(r'<p id="words">(.*?)</p>', html, re.S)
                assert words and all(w in words.group(1) for w in trial.words)
                assert {"cat", "truck"}.isdisjoint(trial.labelled_tokens or {})
            else:
                assert trial.words is None and 'id="words"' not in html
                assert set(trial.labelled_tokens or {}) == set(data.CLASSES)
            keys = CHOICE.findall(html)
            assert len(keys) == 2 and "Your picture" not in html
            feedback = send(client, html, choice=keys[1])
            played = rounds_of(client)[-1]
            assert played.role == "listener" and played.choice == trial.image_ids[1]
            assert played.agent_token == trial.token and played.probabilities is None
            assert "You picked this picture" in feedback
            assert ("The agent meant this picture" in feedback) == (not played.correct)
            html = next_round(client, feedback)
        assert "Thank you" in html
    assert {r["group"] for r in export(client, admin, study, "rounds")} == {"three-d", "two-d"}


@sqlite_only
def test_alternating_roles_come_in_blocks_that_slots_counterbalance(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_game(client, admin, roles="alternate", block_rounds=2)
    for worker, first in (("alt-1", "speaker"), ("alt-2", "listener")):
        page, html = start(client, study["slug"], worker)
        seen = []
        for _ in range(4):
            trial = trial_of(client, html)
            seen.append(trial.role)
            if len(seen) == 3:
                assert 'id="role-change"' in html
            form = (
                {"message": describe(trial)}
                if trial.role == "speaker"
                else {"choice": CHOICE.findall(html)[0]}
            )
            html = next_round(client, send(client, html, **form))
        other = "listener" if first == "speaker" else "speaker"
        assert seen == [first, first, other, other]


@sqlite_only
def test_bad_messages_and_repeated_submits_store_nothing(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_game(client, admin)
    page, html = start(client, study["slug"], "careless")
    action = TRIAL_FORM.search(html)
    assert action
    limit = client.app.state.settings.max_caption_chars  # type: ignore[attr-defined]
    for message, error in (
        ("", "the message is empty"),
        ("\u200b\u2060 \ufeff", "the message is empty"),
        ("x" * (limit + 1), f"longer than {limit} characters"),
    ):
        response = client.post(action.group(1), data={"message": message})
        assert response.status_code == 422 and error in response.text.lower()
        assert 'id="message-form"' in response.text  # the same round, to try again
    assert client.post(action.group(1), data={"choice": "x"}).status_code == 422
    assert rounds_of(client) == []
    # A double submit (two tabs, a reload of the post) plays the round once.
    said = "=1+1 a dog"
    first = client.post(action.group(1), data={"message": said}, follow_redirects=False)
    again = client.post(action.group(1), data={"message": "a ship"}, follow_redirects=False)
    assert first.headers["location"] == again.headers["location"]
    (played,) = rounds_of(client)
    assert played.message == said
    reloaded = client.get(again.headers["location"]).text
    assert "a dog" in reloaded and "a ship" not in reloaded
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        assert session.scalar(select(func.count()).select_from(Round)) == 1
    # The message reaches the export as typed, but never as a spreadsheet formula.
    url = f"/api/v1/studies/{study['id']}/export/rounds.csv?include_partial=true"
    (row,) = csv.DictReader(io.StringIO(client.get(url, headers=admin).text))
    assert row["message"] == "'" + said


@sqlite_only
def test_the_baseline_listener_picks_the_nearest_label_token(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_game(client, admin, candidates=4, conditions=[{"name": "b", "baseline": True}])
    page, html = start(client, study["slug"], "to-baseline")
    for _ in range(4):
        trial = trial_of(client, html)
        html = next_round(client, send(client, html, message=label_of(trial)))
    played = rounds_of(client)
    # The message is the target's label word, so its token is the label token itself.
    assert all(r.correct and r.probabilities[r.candidates.index(r.choice)] == 1 for r in played)
    assert all(r.team_id is None and not r.held_out for r in played)


# --- nothing leaks ----------------------------------------------------------------------------


def skeleton(html: str, trial: Trial, token: str) -> str:
    """A listener page without the agent's message (its map and words), its own keys and ids
    and its round number: what is left must be the same for every round."""
    html = SVG.sub("", re.sub(r'<p id="words">.*?</p>', "", html, flags=re.S))
    for i, key in enumerate(trial.image_keys):
        html = html.replace(key, f"KEY{i}")
    html = html.replace(trial.public_id, "ROUND").replace(token, "PARTICIPANT")
    return re.sub(r"Round \d+ of|value=\"\d+\"", "", html)


@sqlite_only
def test_listener_pages_tell_nothing_of_the_target_but_the_agents_message(
    client: TestClient, admin: dict[str, str]
) -> None:
    k, rounds, people = 3, 6, 6
    study = create_game(
        client,
        admin,
        roles="listener",
        candidates=k,
        trials_per_participant=rounds,
        conditions=[{"name": "two-d", "team": SPEAKS_2D}],
    )
    skeletons: set[str] = set()
    tricks: dict[str, list[bool]] = {
        "first": [],
        "last": [],
        "smallest key": [],
        "smallest file": [],
    }
    positions: list[list[int]] = []  # per participant (slots 0, 1, ...), per round
    for n in range(people):
        page, html = start(client, study["slug"], f"solver-{n}")
        positions.append([])
        for _ in range(rounds):
            trial = trial_of(client, html)
            keys = CHOICE.findall(html)
            assert keys == trial.image_keys
            pictures = [client.get(url).content for url in IMAGE_URL.findall(html)]
            public = {client.get(f"/images/{i}.png").content for i in trial.image_ids}
            assert len(pictures) == k and not set(pictures) & public
            right = trial.image_ids.index(str(trial.target_image))
            positions[-1].append(right)
            skeletons.add(skeleton(html, trial, page.rsplit("/", 1)[1]))
            tricks["first"].append(right == 0)
            tricks["last"].append(right == k - 1)
            tricks["smallest key"].append(right == keys.index(min(keys)))
            sizes = [len(p) for p in pictures]
            tricks["smallest file"].append(right == sizes.index(min(sizes)))
            html = next_round(client, send(client, html, choice=keys[0]))
    # In every round each block of k participants has the target once in each position.
    for block in range(0, people, k):
        for r in range(rounds):
            assert sorted(p[r] for p in positions[block : block + k]) == list(range(k))
    assert len(skeletons) == 1  # every page is the same but for the agent's message
    for name, hits in tricks.items():
        n = len(hits)
        assert abs(sum(hits) - n / k) <= 3.29 * math.sqrt(n * (1 / k) * (1 - 1 / k)) + 1, name


# --- the design and the listener's k-way choice ---------------------------------------------


def game_study(**config: object) -> Study:
    settings = {"roles": "speaker", "candidates": 2, "block_rounds": 5, "seed": 3, **config}
    return Study(
        kind="game", trials_per_participant=int(settings.pop("rounds", 10)), config=settings
    )


@pytest.mark.parametrize("k", [2, 3])
@pytest.mark.parametrize("rounds", [6, 7])
def test_design_shows_the_held_out_pair_in_half_the_rounds(rounds: int, k: int) -> None:
    """The rounds' make-up; their balance over participants is tests/app/test_design.py's."""
    holdout = ("cat", "truck")
    study = game_study(candidates=k, rounds=rounds)
    for slot in range(8):
        planned = design.game_order(study, 0, slot, holdout)
        assert planned == design.game_order(study, 0, slot, holdout)  # a pure function
        out = [r for r in planned if set(holdout) <= set(r.classes)]
        # Half the rounds (odd slots get an odd one) show the pair; the rest none of it.
        assert len(out) == rounds // 2 + (rounds % 2) * (slot % 2)
        for r in planned:
            assert len(set(r.classes)) == k and r.classes[r.target_position] == r.target
            assert r.held_out == (r.target in holdout)
            if r not in out:
                assert not set(r.classes) & set(holdout)
        if k == 2:  # the paper's Out trials: the pair's classes against each other
            assert all(r.held_out and set(r.classes) == set(holdout) for r in out)


def test_design_alternates_role_blocks_by_slot() -> None:
    study = game_study(roles="alternate", block_rounds=3, rounds=8)
    assert design.game_roles(study, 0) == ["speaker"] * 3 + ["listener"] * 3 + ["speaker"] * 2
    assert design.game_roles(study, 1) == ["listener"] * 3 + ["speaker"] * 3 + ["listener"] * 2
    everyone = design.game_order(study, 0, 0, None)
    assert [r.role for r in everyone] == design.game_roles(study, 0)
    assert all(not r.held_out for r in everyone)


def test_k_way_choice_hears_every_pair_both_ways(game_models: Path) -> None:  # noqa: F811
    from agents import team as team_module

    team = team_module.load_team(LISTENS_AND_SPEAKS, game_models)
    rng = np.random.default_rng(0)
    message = rng.uniform(0, 1, size=3).astype(np.float32)
    pictures = rng.normal(size=(4, 10)).astype(np.float32) * 3
    two = play.pairwise_choice(team, message, pictures[:2])
    heard = np.stack([message, message])
    forward = team.listen(heard[:1], pictures[None, [0, 1]])[0, 0]
    backward = team.listen(heard[:1], pictures[None, [1, 0]])[0, 1]
    assert np.isclose(two[0], (forward + backward) / 2, atol=1e-6)  # k = 2: the paper's
    four = play.pairwise_choice(team, message, pictures)
    assert np.isclose(four.sum(), 1) and (four > 0).all()
    order = [2, 0, 3, 1]
    assert np.allclose(play.pairwise_choice(team, message, pictures[order]), four[order])


def test_the_papers_reward() -> None:
    assert play.reward("cat", "cat") == 1.0
    assert play.reward("cat", "dog") == 0.75 and play.reward("ship", "truck") == 0.75
    assert play.reward("cat", "truck") == 0.0
