"""Pilots of game studies: simulated people play through the same service calls as real
ones, speaking with captions from a ``class,text`` file and listening with a team's
listener or at random, flagged as pilots and left out of exports unless asked."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from game_fixtures import (  # noqa: F401 - game_client (client) and game_models are fixtures
    LISTENS_AND_SPEAKS,
    SPEAKS_2D,
    game_client,
    game_models,
)
from sqlalchemy import select
from study_helpers import ADMIN_TOKEN
from test_game_study import create_game

from agents import data
from agents.evaluation import load_captions
from app import cli
from app.models import GameEvent, Participant, Round
from app.services.errors import Invalid
from app.services.game import play
from app.services.pilot import DEFAULT_CAPTIONS, find_study, run_pilot

CAPTIONS = Path(__file__).resolve().parents[1] / "data" / "captions.csv"
sqlite_only = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)


def rounds_csv(client: TestClient, admin: dict[str, str], study: dict, **params: str) -> list:
    url = f"/api/v1/studies/{study['id']}/export/rounds.csv"
    response = client.get(url, params=params, headers=admin)
    assert response.status_code == 200, response.text
    return list(csv.DictReader(io.StringIO(response.text)))


def written_by(path: Path) -> dict[str, list[str]]:
    return {data.CLASSES[c]: texts for c, texts in load_captions(path).items()}


def test_protocomm_pilot_plays_both_roles(
    client: TestClient,
    admin: dict[str, str],
    installed: tuple[Path, Path],
    game_models: Path,  # noqa: F811
    database_url: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    study = create_game(client, admin, roles="alternate", block_rounds=2, candidates=3)
    monkeypatch.setenv("PROTOCOMM_DATABASE_URL", database_url)
    monkeypatch.setenv("PROTOCOMM_DATA_DIR", str(installed[0]))
    monkeypatch.setenv("PROTOCOMM_MODELS_DIR", str(game_models))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    argv = ["pilot", study["slug"], "--participants", "4", "--seed", "2"]
    extra = ["--team", LISTENS_AND_SPEAKS, "--captions", str(CAPTIONS)]
    assert cli.main([*argv, *extra]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["participants"] == 4 and report["trials"] == 16
    assert rounds_csv(client, admin, study) == []  # pilots stay out of exports
    played = rounds_csv(client, admin, study, include_pilot="true")
    assert len(played) == 16 and all(r["pilot"] == "1" for r in played)
    assert {r["role"] for r in played} == {"speaker", "listener"}
    captions = written_by(CAPTIONS)
    res = client.app.state.resources  # type: ignore[attr-defined]
    team = res.teams[LISTENS_AND_SPEAKS]
    for r in played:
        if r["role"] == "speaker":  # a caption of the target's class, heard by the agent
            assert r["message"] in captions[r["target_class"]] and r["probabilities"]
        else:  # the pilot team's listener picked what the agent's token means to it
            shown = json.loads(r["candidates"])
            heard = np.asarray(json.loads(r["agent_token"]))
            picks = play.pairwise_choice(team, heard, res.image_features(shown))
            assert r["choice"] == shown[int(np.argmax(picks))] and r["message"] == ""
    counts = client.get(f"/api/v1/studies/{study['id']}/counts", headers=admin).json()
    assert counts["participants"] == 0  # nor are they counted


@sqlite_only
def test_pilots_that_cannot_play_are_refused_with_a_sentence(
    client: TestClient,
    admin: dict[str, str],
    tmp_path: Path,
    installed: tuple[Path, Path],
    game_models: Path,  # noqa: F811
    database_url: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    speaking = create_game(client, admin)
    both = create_game(client, admin, roles="alternate")
    few = tmp_path / "few.csv"
    few.write_text("class,text\ncat,a cat\n")
    app = client.app
    res = app.state.resources  # type: ignore[attr-defined]
    with app.state.sessions() as session:  # type: ignore[attr-defined]
        for slug, kwargs, said in (
            (speaking["slug"], {"team_id": LISTENS_AND_SPEAKS}, "nothing to answer"),
            (
                both["slug"],
                {"team_id": SPEAKS_2D},
                "reads 2-D tokens, but the agent of group 'direct'",
            ),
            (both["slug"], {"captions": tmp_path / "none.csv"}, "does not exist"),
            (both["slug"], {"captions": few}, "no caption of airplane, automobile"),
        ):
            with pytest.raises(Invalid, match=said):
                run_pilot(session, find_study(session, slug), res, 1, **kwargs)  # type: ignore[arg-type]
    assert rounds_csv(client, admin, both, include_pilot="true", include_partial="true") == []
    monkeypatch.setenv("PROTOCOMM_DATABASE_URL", database_url)
    monkeypatch.setenv("PROTOCOMM_DATA_DIR", str(installed[0]))
    monkeypatch.setenv("PROTOCOMM_MODELS_DIR", str(game_models))
    assert cli.main(["pilot", both["slug"], "--captions", str(few)]) == 2
    err = capsys.readouterr().err
    assert "no caption of airplane" in err and "Traceback" not in err


@sqlite_only
def test_the_admin_page_pilots_a_game_study(client: TestClient, admin: dict[str, str]) -> None:
    study = create_game(client, admin, roles="alternate", block_rounds=2)
    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200
    page = client.get(f"/admin/studies/{study['id']}").text
    assert 'id="pilot-form"' in page and f'<option value="{LISTENS_AND_SPEAKS}">' in page
    assert f'<option value="{SPEAKS_2D}">' not in page  # it would be refused: 2-D tokens
    response = client.post(
        f"/admin/studies/{study['id']}/pilot",
        data={"participants": "3", "seed": "0", "team": ""},
        follow_redirects=False,
    )
    assert response.status_code == 303, response.text
    counted = client.get(response.headers["location"]).text
    assert "3 simulated participant(s) ran" in counted
    played = rounds_csv(client, admin, study, include_pilot="true")
    assert len(played) == 12
    default = written_by(DEFAULT_CAPTIONS)  # the page's pilots speak with the default file
    for r in played:
        if r["role"] == "speaker":
            assert r["message"] in default[r["target_class"]]
        else:  # a random guesser: some pick, always one of the pictures
            assert r["choice"] in json.loads(r["candidates"])


PEOPLE = {"name": "people", "partner": "human", "fallback": LISTENS_AND_SPEAKS}


def test_pilot_pairs_bots_through_the_lobby_and_they_play_each_other(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_game(
        client,
        admin,
        roles="alternate",
        block_rounds=2,
        trials_per_participant=4,
        conditions=[PEOPLE, {"name": "agent", "team": LISTENS_AND_SPEAKS}],
        max_wait_s=60,
        wait_policy="release",
        waiting_pay=0.25,
    )
    app = client.app
    res = app.state.resources  # type: ignore[attr-defined]
    with app.state.sessions() as session:  # type: ignore[attr-defined]
        report = run_pilot(
            session, find_study(session, study["slug"]), res, 5, LISTENS_AND_SPEAKS, 3, CAPTIONS
        ).to_json()
    # 5 arrivals, balanced: 3 wait for a person (one pair, one odd one out), 2 play the agent
    assert report["outcomes"] == {"agent": 2, "paired": 2, "released": 1}
    assert report["partner_sources"]["human"]["rounds"] == 8  # 4 rounds, a row per person
    assert report["partner_sources"]["agent"]["rounds"] == 8
    captions = written_by(CAPTIONS)
    with app.state.sessions() as session:  # type: ignore[attr-defined]
        people = list(session.scalars(select(Round).where(Round.partner_source == "human")))
        assert len(people) == 8 and len({r.pair_id for r in people}) == 1
        for r in people:
            assert r.message in captions[r.target_class]  # the speaker bot's caption
            assert r.speaker_id != r.listener_id
        released = session.scalars(
            select(Participant).where(Participant.outcome == "released")
        ).one()
        assert released.state == "done" and released.wait_s is not None
        assert released.wait_s >= 60  # it waited out max_wait_s (on the pilot's clock)


def test_pilot_bots_that_leave_get_the_dropout_policy(
    client: TestClient,
    admin: dict[str, str],
    installed: tuple[Path, Path],
    game_models: Path,  # noqa: F811
    database_url: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    study = create_game(
        client,
        admin,
        roles="alternate",
        block_rounds=2,
        trials_per_participant=4,
        conditions=[PEOPLE],
        wait_policy="fallback",
        dropout_policy="takeover",
        grace_s=10,
    )
    monkeypatch.setenv("PROTOCOMM_DATABASE_URL", database_url)
    monkeypatch.setenv("PROTOCOMM_DATA_DIR", str(installed[0]))
    monkeypatch.setenv("PROTOCOMM_MODELS_DIR", str(game_models))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    argv = ["pilot", study["slug"], "--participants", "5", "--leave-rate", "1", "--seed", "1"]
    assert cli.main([*argv, "--captions", str(CAPTIONS)]) == 0
    report = json.loads(capsys.readouterr().out)
    # two pairs, each with a bot that leaves (the other plays the takeover team), one
    # odd one out who waited out max_wait_s and plays the fallback team
    assert report["outcomes"] == {"left": 2, "takeover": 2, "fallback": 1}
    sources = report["partner_sources"]
    assert sources["fallback"]["rounds"] == 4
    assert sources["takeover"]["rounds"] >= 2  # the rest of each game, after the leave
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        kinds = [e.kind for e in session.scalars(select(GameEvent))]
        assert kinds.count("away") == kinds.count("gone") == kinds.count("takeover") == 2
        for p in session.scalars(select(Participant)):
            assert p.state == "done" and p.completed_at is not None  # everyone has a code
    assert cli.main([*argv, "--leave-rate", "2"]) == 2
    assert "between 0 and 1" in capsys.readouterr().err
