"""Teams in the service: token trials from a team, the listener API, images, closing the loop."""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from study_helpers import (
    ADMIN_TOKEN,
    answer_caption_trial,
    answer_token_trial,
    consent_and_start,
    create_study,
    enter,
    use_database,
)

from agents import data, evaluation
from app import cli
from app.config import Settings


def export_rows(client: TestClient, admin: dict[str, str], study: dict, **params: str) -> list:
    url = f"/api/v1/studies/{study['id']}/export/responses.csv"
    return list(csv.DictReader(io.StringIO(client.get(url, params=params, headers=admin).text)))


def run_one(client: TestClient, study: dict, worker: str, trials: int) -> None:
    page = enter(client, study["slug"], participant=worker)
    consent_and_start(client, page)
    for _ in range(trials):
        answer_token_trial(client, page)


def test_team_condition_shows_its_class_tokens(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    team = client.get("/api/v1/teams").json()
    human = next(t for t in team if t["id"] == teams["human"])
    study = create_study(
        client,
        admin,
        trials_per_participant=3,
        conditions=[{"name": "Proto-1", "team": human["id"]}],
    )
    assert study["conditions"][0]["team_sha256"] == human["sha256"]
    run_one(client, study, "w", 3)
    from agents import team as team_module

    tokens = team_module.load_team(human["id"], client.app.state.settings.models_dir).class_tokens
    for row in export_rows(client, admin, study):
        assert row["team_id"] == human["id"] and row["team_sha256"] == human["sha256"]
        assert row["pca_version"] == "f" * 64  # the image features' PCA
        shown = json.loads(row["labelled_tokens"])
        assert len(shown) == 8 and row["target_class"] not in shown
        assert np.allclose(json.loads(row["token"]), tokens[row["target_class"]][:2], atol=1e-5)


def test_team_without_class_tokens_speaks_about_the_target(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    study = create_study(
        client,
        admin,
        trials_per_participant=2,
        conditions=[{"name": "S", "team": teams["human-spoken"]}],
    )
    run_one(client, study, "w", 2)
    res = client.app.state.resources
    team = res.team(teams["human-spoken"])
    for row in export_rows(client, admin, study):
        spoken = team.speak(res.image_features([row["target_image"]]))[0]
        assert np.allclose(json.loads(row["token"]), spoken[:2], atol=1e-5)
        assert len(json.loads(row["labelled_tokens"])) == 8


def test_three_d_teams_cannot_be_plotted(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    body = {
        "name": "x",
        "kind": "token",
        "completion_code": "C",
        "conditions": [{"name": "Z", "team": teams["zero-shot"]}],
    }
    response = client.post("/api/v1/studies", json=body, headers=admin)
    assert response.status_code == 422 and "2-D" in response.json()["detail"]


def test_teams_api_lists_holdouts(client: TestClient, teams: dict[str, str]) -> None:
    listed = {t["id"]: t for t in client.get("/api/v1/teams").json()}
    assert listed[teams["zero-shot"]]["holdout"] == ["cat", "truck"]
    assert listed[teams["zero-shot"]]["comm_dim"] == 3
    assert listed[teams["human"]]["holdout"] is None


def test_listener_predict(client: TestClient, teams: dict[str, str], embedder) -> None:  # type: ignore[no-untyped-def]
    cats = client.get("/api/v1/images", params={"class": "cat", "limit": 2}).json()["images"]
    trucks = client.get("/api/v1/images", params={"class": "truck", "limit": 2}).json()["images"]
    assert len(cats) == 2 and cats[0]["class"] == "cat"
    pair = [cats[0]["id"], trucks[0]["id"]]
    body = {"caption": "a fluffy kitten", "image_ids": pair, "team": teams["zero-shot"]}
    out = client.post("/api/v1/listener/predict", json=body).json()
    assert out["choice"] in pair
    assert abs(sum(out["probabilities"]) - 1) < 1e-5 and len(out["probabilities"]) == 2
    assert np.allclose(out["token"], embedder.embed(["a fluffy kitten"])[0], atol=1e-4)
    # The same team answers the same way without being named (it is the only bert team).
    default = client.post("/api/v1/listener/predict", json={**body, "team": None}).json()
    assert default["team"] == teams["zero-shot"] and default["choice"] == out["choice"]
    batch = client.post(
        "/api/v1/listener/predict/batch",
        json={"items": [body, {**body, "caption": "a big truck", "image_ids": pair[::-1]}]},
    ).json()["results"]
    assert len(batch) == 2 and batch[0]["probabilities"] == out["probabilities"]
    embedded = client.post("/api/v1/embed", json={"texts": ["a fluffy kitten"]}).json()
    assert np.allclose(embedded["tokens"][0], out["token"], atol=1e-5)


def test_a_hand_team_reads_its_label_words_and_refuses_other_captions(
    client: TestClient, teams: dict[str, str]
) -> None:
    body = {"caption": "cat", "image_ids": ["test-00000", "test-00010"], "team": teams["hand"]}
    answer = client.post("/api/v1/listener/predict", json=body)
    assert answer.status_code == 200 and answer.json()["team"] == teams["hand"], answer.text
    kitten = {**body, "caption": "a fluffy kitten"}
    for path, payload in [
        ("/api/v1/listener/predict", kitten),
        ("/api/v1/listener/predict/batch", {"items": [body, kitten]}),
    ]:
        refused = client.post(path, json=payload)
        assert refused.status_code == 422, refused.text
        assert "knows only" in refused.json()["detail"]


def test_listener_errors_are_4xx(client: TestClient, teams: dict[str, str]) -> None:
    pair = ["test-00000", "test-00010"]
    cases = [
        ({"caption": "", "image_ids": pair}, 422, "empty"),
        ({"caption": "x" * 501, "image_ids": pair}, 422, "longer than"),
        ({"caption": "a cat", "image_ids": ["test-00000", "bogus"]}, 422, "look like"),
        ({"caption": "a cat", "image_ids": ["test-00000", "test-99999"]}, 404, "has 80 images"),
        ({"caption": "a cat", "image_ids": ["test-00000", "test-00000"]}, 422, "two different"),
        ({"caption": "a cat", "image_ids": ["test-00000"]}, 422, "image_ids"),
        ({"caption": "a cat", "image_ids": pair, "team": "teams/nope"}, 404, "unknown team"),
        ({"caption": "a cat", "image_ids": pair, "team": teams["human"]}, 422, "no language"),
    ]
    for body, status, message in cases:
        response = client.post("/api/v1/listener/predict", json=body)
        assert response.status_code == status, (body, response.text)
        assert message in response.json()["detail"], (message, response.json())
    many = {"items": [{"caption": "a cat", "image_ids": pair}] * 257}
    assert client.post("/api/v1/listener/predict/batch", json=many).status_code == 422
    assert client.get("/api/v1/images", params={"class": "unicorn"}).status_code == 404
    assert client.post("/api/v1/embed", json={"texts": ["  "]}).status_code == 422


def test_images_are_png_by_stable_id(client: TestClient) -> None:
    listed = client.get("/api/v1/images", params={"class": "ship", "limit": 3}).json()["images"]
    assert [i["id"] for i in listed] == [f"test-{8 * 8 + i:05d}" for i in range(3)]
    response = client.get(listed[0]["url"])
    assert response.headers["content-type"] == "image/png"
    from PIL import Image

    image = np.asarray(Image.open(io.BytesIO(response.content)))
    assert image.shape == (32, 32, 3) and int(image[20, 20, 0]) == 20 * data.CLASSES.index("ship")


def test_pilot_with_a_listener_team(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    from app.services.pilot import run_pilot

    study = create_study(
        client, admin, trials_per_participant=4, conditions=[{"name": "P", "team": teams["human"]}]
    )
    app = client.app
    with app.state.sessions() as session:
        from app.services.pilot import find_study

        report = run_pilot(
            session, find_study(session, study["slug"]), app.state.resources, 3, teams["human"]
        )
    assert report.participants == 3 and report.groups["P"]["scored"] == 12
    assert len(export_rows(client, admin, study, include_pilot="true")) == 12


def test_caption_study_evaluates_a_listener_team(
    client: TestClient,
    admin: dict[str, str],
    teams: dict[str, str],
    settings: Settings,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    study = create_study(client, admin, kind="caption", trials_per_participant=10, conditions=[])
    captioners = {"captioner": ["thing", "pixel", "photo"], "other": ["object", "picture", "image"]}
    for worker, words in captioners.items():
        page = enter(client, study["slug"], participant=worker)
        consent_and_start(client, page)
        for _ in range(10):  # one picture of each class
            answer_caption_trial(client, page, words)
    url = f"/api/v1/studies/{study['id']}/evaluate"
    body = {"team": teams["zero-shot"], "trials": 50}
    evaluated = client.post(url, json=body, headers=admin).json()
    scores = evaluated["scores"]
    assert 0 <= scores["caption_in"] <= 1 and 0 <= scores["caption_out"] <= 1
    # Caption Out vs In by the clustered test, each captioner a cluster, on the same trials
    # as the scores.
    compared = evaluated["caption_in_vs_out"]
    assert compared["groups"] == ["caption_in", "caption_out"]
    assert (compared["n"], compared["clusters"]) == (100, 2)
    res = client.app.state.resources  # type: ignore[attr-defined]
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        from app.services import loop
        from app.services.pilot import find_study

        captions = loop.caption_texts(session, find_study(session, study["slug"]))
    features, labels = res.image_features_table("test")
    played = evaluation.play_conditions(
        res.team(teams["zero-shot"]), features, labels, captions, res.embedder().embed, 50
    )
    for split in ("in", "out"):
        assert evaluation.accuracy(played[f"caption_{split}"]) == scores[f"caption_{split}"]
    texts = client.get(
        f"/api/v1/studies/{study['id']}/export/caption-texts.csv", headers=admin
    ).text.splitlines()
    assert texts[0] == "class,text" and len(texts) == 1 + 10 * 6
    assert {line.split(",")[0] for line in texts[1:]} == set(data.CLASSES)
    wrong = client.post(url, json={**body, "team": teams["human"]}, headers=admin)
    assert wrong.status_code == 422 and "Sentence-BERT" in wrong.json()["detail"]
    # The same from the command line.
    use_database(monkeypatch, settings)
    args = ["evaluate-captions", str(study["id"]), "--team", teams["zero-shot"], "--trials", "50"]
    assert cli.main(args) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["caption_in"] == scores["caption_in"]
    assert printed["caption_in_vs_out"] == compared


def test_caption_evaluation_needs_captions(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    study = create_study(client, admin, kind="caption", trials_per_participant=1, conditions=[])
    url = f"/api/v1/studies/{study['id']}/evaluate"
    empty = client.post(url, json={"team": teams["zero-shot"], "trials": 50}, headers=admin)
    assert empty.status_code == 422 and "no captions" in empty.json()["detail"]
    page = enter(client, study["slug"], participant="one")
    consent_and_start(client, page)
    answer_caption_trial(client, page, ["thing", "pixel", "photo"])
    few = client.post(url, json={"team": teams["zero-shot"], "trials": 50}, headers=admin)
    assert few.status_code == 422
    assert "(the captions used: 3 label(s) of the classes " in few.json()["detail"]
    assert (
        "(pilot runs left out, workers who failed an attention check left out))"
        in (few.json()["detail"])
    )
    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200
    form = {"team": teams["zero-shot"], "include_pilot": "true"}
    shown = client.post(f"/admin/studies/{study['id']}/evaluate", data=form).text
    assert 'id="eval-error"' in shown and "3 label(s) of the classes" in shown
    assert "(pilot runs included," in shown and 'id="eval-include-pilot" checked' in shown
