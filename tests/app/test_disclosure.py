"""The closed door between open studies and the public agent API
(app.services.agent_api.disclosure): a client that is not an experimenter (no key, or a
browser key) is told nothing an open study hides from its participants; experimenters (the
admin token, a server key) everything."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from service_fixtures import make_settings
from study_helpers import create_study, enter

from agents import data
from app.main import create_app
from app.models import Trial
from app.services.agent_api import disclosure
from app.services.agent_api.disclosure import OpenStudies
from app.services.assets import pools

LAB = "https://lab.example.org"


@pytest.fixture
def lab_client(
    installed: tuple[Path, Path], database_url: str, embedder: object, teams: dict[str, str]
) -> Iterator[TestClient]:
    """The service with the API open (the default) and pages of LAB allowed to call it."""
    app = create_app(make_settings(installed, database_url, cors_origins=[LAB]))
    app.state.resources._embedder = embedder
    with TestClient(app) as client:
        yield client
    app.state.engine.dispose()


def public_ids(client: TestClient, cls: str, **headers: str) -> list[str]:
    listing = client.get("/api/v1/images", params={"class": cls, "limit": 1000}, headers=headers)
    assert listing.status_code == 200, listing.text
    return [image["id"] for image in listing.json()["images"]]


def keys(client: TestClient, admin: dict[str, str]) -> dict[str, dict[str, str]]:
    """Headers of each kind of caller: none, a browser key from its page, a server key, admin."""
    browser = client.post(
        "/api/v1/api-keys", json={"label": "jsPsych", "origins": [LAB]}, headers=admin
    ).json()["key"]
    server = client.post("/api/v1/api-keys", json={"label": "script"}, headers=admin).json()["key"]
    return {
        "no key": {},
        "browser key": {"Authorization": f"Bearer {browser}", "Origin": LAB},
        "server key": {"Authorization": f"Bearer {server}"},
        "admin": admin,
    }


def test_an_open_token_study_withholds_its_team_and_the_baselines_tokens(
    lab_client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    client, team = lab_client, teams["human"]
    callers = keys(client, admin)
    cat, truck = public_ids(client, "cat")[:2], public_ids(client, "truck")[:1]
    map_body = {"team": team, "image_ids": [cat[0], truck[0]], "target": 0}
    before = client.post("/api/v1/speaker/map", json=map_body)
    assert before.status_code == 200, before.text
    study = create_study(
        client,
        admin,
        conditions=[{"name": "team", "team": team}, {"name": "BERT", "baseline": True}],
    )
    for who, headers in callers.items():
        listed = {t["id"] for t in client.get("/api/v1/teams", headers=headers).json()}
        drawn = client.post("/api/v1/speaker/map", json=map_body, headers=headers)
        baseline = client.post(
            "/api/v1/speaker/map", json={**map_body, "team": "baseline"}, headers=headers
        )
        embedded = client.post("/api/v1/embed", json={"texts": ["cat"]}, headers=headers)
        heard = client.post(
            "/api/v1/listener/predict",
            json={"caption": "a cat", "image_ids": [cat[0], truck[0]], "team": teams["zero-shot"]},
            headers=headers,
        )
        assert heard.status_code == 200, (who, heard.text)
        if who in ("server key", "admin"):
            assert team in listed, who
            assert drawn.status_code == baseline.status_code == embedded.status_code == 200, who
            assert heard.json()["token"] is not None, who
        else:
            assert team not in listed and teams["zero-shot"] in listed, who
            assert drawn.status_code == 404, (who, drawn.text)
            assert "experimenter's key" in drawn.json()["detail"]
            assert baseline.status_code == embedded.status_code == 403, (who, embedded.text)
            assert heard.json()["token"] is None, who  # the pick, without the language token
    client.post(f"/api/v1/studies/{study['id']}/status", json={"status": "closed"}, headers=admin)
    assert client.post("/api/v1/speaker/map", json=map_body).status_code == 200
    assert client.post("/api/v1/embed", json={"texts": ["cat"]}).status_code == 200


def test_a_paused_study_still_withholds_and_a_caption_study_withholds_nothing(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    team = teams["human"]
    study = create_study(client, admin, conditions=[{"name": "team", "team": team}])
    client.post(f"/api/v1/studies/{study['id']}/status", json={"status": "paused"}, headers=admin)
    assert team not in {t["id"] for t in client.get("/api/v1/teams").json()}
    client.post(f"/api/v1/studies/{study['id']}/status", json={"status": "closed"}, headers=admin)
    create_study(client, admin, kind="caption", conditions=[])
    assert team in {t["id"] for t in client.get("/api/v1/teams").json()}
    assert client.post("/api/v1/embed", json={"texts": ["cat"]}).status_code == 200


def test_the_default_listener_is_one_the_client_may_use(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    pair = [public_ids(client, "cat")[0], public_ids(client, "truck")[0]]
    ask = {"caption": "a cat", "image_ids": pair}
    default = client.post("/api/v1/listener/predict", json=ask).json()["team"]
    create_study(
        client,
        admin,
        kind="game",
        roles="speaker",
        trials_per_participant=2,
        conditions=[{"name": "agent", "team": default}],
    )
    # The fixture's only Sentence-BERT reader is now in a study: none is left to the public.
    other = client.post("/api/v1/listener/predict", json=ask)
    assert other.status_code == 503 and "that this client may use" in other.json()["detail"]
    assert (
        client.post("/api/v1/listener/predict", json=ask, headers=admin).json()["team"] == default
    )
    chosen = client.post("/api/v1/listener/choose", json={**ask, "team": default})
    assert chosen.status_code == 404, chosen.text


def test_study_pictures_are_never_public(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    res = client.app.state.resources  # type: ignore[attr-defined]
    labels = res.split("test").labels
    public = pools.public_mask(labels)
    for cls in range(len(data.CLASSES)):  # half of each class, rounded up, in split order
        mine = public[labels == cls]
        assert mine.sum() == (len(mine) + 1) // 2 and mine[: mine.sum()].all()
    listed = public_ids(client, "cat")
    everything = public_ids(client, "cat", **admin)
    assert set(listed) < set(everything) and all(res.is_public(i) for i in listed)
    kept = sorted(set(everything) - set(listed))[0]
    assert client.get(f"/images/{kept}.png").status_code == 404
    assert client.get(f"/images/{kept}.png", headers=admin).status_code == 200
    assert client.get(f"/images/{listed[0]}.png").status_code == 200
    truck = public_ids(client, "truck")[0]
    refused = client.post(
        "/api/v1/listener/choose", json={"caption": "a cat", "image_ids": [kept, truck]}
    )
    assert refused.status_code == 404 and "public" in refused.json()["detail"]
    # Every picture a participant is shown comes from the study pool.
    study = create_study(client, admin, trials_per_participant=4)
    page = enter(client, study["slug"], participant="P1")
    client.post(f"{page}/consent", data={"agree": "yes"})
    client.post(f"{page}/start")
    from sqlalchemy import select
    from sqlalchemy.orm import Session

    with Session(client.app.state.engine) as session:  # type: ignore[attr-defined]
        shown = [i for ids in session.scalars(select(Trial.image_ids)) for i in ids]
    assert shown and not any(res.is_public(i) for i in shown)


def test_another_worker_withholds_a_new_study_within_its_memory(
    installed: tuple[Path, Path], database_url: str, embedder: object, teams: dict[str, str]
) -> None:
    """Two workers on one database: the one that created the study withholds its team at
    once, the other once its memory (``remember_s``) runs out."""
    apps = [create_app(make_settings(installed, database_url)) for _ in range(2)]
    now = [0.0]
    other = OpenStudies(apps[1].state.sessions, remember_s=2.0, clock=lambda: now[0])
    apps[1].state.open_studies = other
    with TestClient(apps[0]) as first, TestClient(apps[1]) as second:
        team = teams["human"]
        assert team in {t["id"] for t in second.get("/api/v1/teams").json()}
        create_study(first, {"Authorization": "Bearer test-admin-token-0123456789"})
        assert team in {t["id"] for t in first.get("/api/v1/teams").json()}  # the baseline
        create_study(
            first,
            {"Authorization": "Bearer test-admin-token-0123456789"},
            conditions=[{"name": "team", "team": team}],
        )
        assert team not in {t["id"] for t in first.get("/api/v1/teams").json()}
        assert team in {t["id"] for t in second.get("/api/v1/teams").json()}  # remembered
        now[0] += 2.5
        assert team not in {t["id"] for t in second.get("/api/v1/teams").json()}
    for app in apps:
        app.state.engine.dispose()


def test_what_open_studies_use_is_read_from_the_database(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    sessions = client.app.state.sessions  # type: ignore[attr-defined]
    with sessions() as session:
        assert disclosure.in_use(session) == disclosure.InUse()
    create_study(client, admin, conditions=[{"name": "t", "team": teams["human"]}])
    with sessions() as session:
        assert disclosure.in_use(session) == disclosure.InUse(frozenset({teams["human"]}))
    create_study(client, admin)  # the baseline
    with sessions() as session:
        assert disclosure.in_use(session).baseline
