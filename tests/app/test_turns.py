"""The agents' turns for outside pages: a listener choosing among k pictures, a speaker's
token on a map (``/api/v1/listener/choose``, ``/api/v1/speaker/map``)."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.services import plot

CAT, DOG, TRUCK, SHIP = "test-00024", "test-00040", "test-00072", "test-00064"
"""One picture each of cat, dog, truck and ship (8 test pictures per class, class-major)."""


def test_a_listener_chooses_among_k_pictures(client: TestClient, teams: dict[str, str]) -> None:
    ids = [CAT, DOG, TRUCK, SHIP]
    got = client.post("/api/v1/listener/choose", json={"caption": "a truck", "image_ids": ids})
    assert got.status_code == 200, got.text
    body = got.json()
    assert body["choice"] in ids
    assert len(body["probabilities"]) == 4
    assert sum(body["probabilities"]) == pytest.approx(1, abs=1e-5)
    assert body["choice"] == ids[int(np.argmax(body["probabilities"]))]
    assert len(body["token"]) == 3
    # The same caption embeds to the same token as /api/v1/embed gives.
    embedded = client.post("/api/v1/embed", json={"texts": ["a truck"]}).json()["tokens"][0]
    assert body["token"] == pytest.approx(embedded, abs=1e-5)


def test_the_order_of_the_pictures_does_not_change_the_listeners_odds(
    client: TestClient, teams: dict[str, str]
) -> None:
    ids = [CAT, DOG, TRUCK]
    team = teams["zero-shot"]
    one = client.post(
        "/api/v1/listener/choose", json={"caption": "a dog", "image_ids": ids, "team": team}
    ).json()
    other = client.post(
        "/api/v1/listener/choose", json={"caption": "a dog", "image_ids": ids[::-1], "team": team}
    ).json()
    assert one["team"] == team
    assert one["probabilities"] == pytest.approx(other["probabilities"][::-1], abs=1e-5)


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ({"caption": "a cat", "image_ids": [CAT, CAT]}, "image_ids must name 2 to 10 different"),
        ({"caption": "   ", "image_ids": [CAT, DOG]}, "caption is empty"),
        ({"caption": "a cat", "image_ids": [CAT, "test-99999"]}, "no image 'test-99999'"),
        ({"caption": "a cat", "image_ids": [CAT, DOG], "team": "teams/none"}, "unknown team"),
    ],
)
def test_choose_refuses_bad_requests_with_a_sentence(
    client: TestClient, teams: dict[str, str], body: dict, message: str
) -> None:
    got = client.post("/api/v1/listener/choose", json=body)
    assert 400 <= got.status_code < 500
    assert message in got.json()["detail"]


def test_a_hand_team_reads_only_its_words(client: TestClient, teams: dict[str, str]) -> None:
    team = teams["hand"]
    ok = client.post(
        "/api/v1/listener/choose", json={"caption": "cat", "image_ids": [CAT, DOG], "team": team}
    )
    assert ok.status_code == 200, ok.text
    refused = client.post(
        "/api/v1/listener/choose",
        json={"caption": "fluffy thing", "image_ids": [CAT, DOG], "team": team},
    )
    assert refused.status_code == 422


@pytest.mark.parametrize("role", ["human", "human-spoken"])
def test_a_speakers_map_leaves_the_candidates_classes_unlabeled(
    client: TestClient, teams: dict[str, str], role: str
) -> None:
    team = teams[role]
    got = client.post(
        "/api/v1/speaker/map", json={"team": team, "image_ids": [TRUCK, CAT], "target": 1}
    )
    assert got.status_code == 200, got.text
    body = got.json()
    assert body["team"] == team
    assert len(body["token"]) == 2
    assert "cat" not in body["labeled"] and "truck" not in body["labeled"]
    assert len(body["labeled"]) == 8
    drawn = plot.read_map(body["svg"])
    words = {w for _, text, _ in drawn.lines for w in text.replace("/", " ").split()}
    assert "cat" not in words and "truck" not in words
    assert words <= set(body["labeled"]), words
    assert 1 <= len(drawn.points) <= 8
    # The token is the team's speaker talking about the target picture.
    again = client.post(
        "/api/v1/speaker/map", json={"team": team, "image_ids": [CAT, TRUCK], "target": 0}
    ).json()
    assert again["token"] == body["token"]


def test_the_baselines_map_shows_the_target_classs_label_token(client: TestClient) -> None:
    body = client.post(
        "/api/v1/speaker/map", json={"team": "baseline", "image_ids": [DOG, SHIP], "target": 0}
    ).json()
    assert set(body["labeled"]) == {
        "airplane", "automobile", "bird", "cat", "deer", "frog", "horse", "truck"
    }  # fmt: skip
    assert body["team"] == "baseline"


@pytest.mark.parametrize(
    ("role", "target", "message"),
    [
        ("human", 2, "target is the index of the target in image_ids: 0 to 1"),
        ("zero-shot", 0, "speaks 3-D tokens; a map shows 2-D tokens"),
    ],
)
def test_a_map_request_that_cannot_be_drawn_is_refused(
    client: TestClient, teams: dict[str, str], role: str, target: int, message: str
) -> None:
    body = {"team": teams[role], "image_ids": [CAT, DOG], "target": target}
    got = client.post("/api/v1/speaker/map", json=body)
    assert got.status_code == 422, got.text
    assert message in got.json()["detail"]


def test_a_map_with_too_few_labels_left_is_refused(client: TestClient) -> None:
    ids = [f"test-{8 * c:05d}" for c in range(9)]  # nine classes: one label would remain
    got = client.post(
        "/api/v1/speaker/map", json={"team": "baseline", "image_ids": ids, "target": 0}
    )
    assert got.status_code == 422
    assert "the map would label only 1 of the classes" in got.json()["detail"]
