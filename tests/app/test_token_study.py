"""A token-interpretation study end to end through HTTP, on SQLite and PostgreSQL."""

from __future__ import annotations

import csv
import io
import json
import re

from fastapi.testclient import TestClient
from study_helpers import ADMIN_TOKEN, answer_token_trial, consent_and_start, create_study, enter

from agents import data


def test_participant_run_records_every_trial_with_provenance(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_study(client, admin, attention_checks=1)
    page = enter(client, study["slug"], workerId="W1", assignmentId="A1", hitId="H1")
    assert "Consent" in client.get(page).text
    consent_and_start(client, page)
    for _ in range(5):
        answer_token_trial(client, page)
    done = client.get(page).text
    assert "CODE-1234" in done
    export = client.get(f"/api/v1/studies/{study['id']}/export/responses.csv", headers=admin)
    rows = list(csv.DictReader(io.StringIO(export.text)))
    assert len(rows) == 5
    assert sum(r["attention_check"] == "1" for r in rows) == 1
    for row in rows:
        assert row["worker_id"] == "W1" and row["group"] == "BERT"
        assert row["chosen_image"] in (row["target_image"], row["distractor_image"])
        assert row["correct"] == str(int(row["chosen_image"] == row["target_image"]))
        assert int(row["duration_ms"]) >= 0 and row["pca_version"]
        assert len(json.loads(row["token"])) == 2


def test_pages_do_not_leak_answers(client: TestClient, admin: dict[str, str]) -> None:
    study = create_study(client, admin, trials_per_participant=6)
    page = enter(client, study["slug"], participant="leaky")
    consent_and_start(client, page)
    export_rows = []
    for _ in range(6):
        html = answer_token_trial(client, page)
        export = client.get(
            f"/api/v1/studies/{study['id']}/export/responses.csv",
            params={"include_partial": "true"},  # the run is not finished yet
            headers=admin,
        )
        row = list(csv.DictReader(io.StringIO(export.text)))[-1]
        export_rows.append(row)
        hidden = {row["target_class"], row["distractor_class"]}
        for cls in hidden:
            assert not re.search(rf"\b{cls}\b", html, re.IGNORECASE), cls
        assert not re.search(r"(test|train)-\d{5}", html)
        for word in ("correct", "target", "distractor", "answer"):
            assert word not in html.lower()
    # The right image is not always in the same position.
    orders = {json.loads(r["image_order"]).index(r["target_image"]) for r in export_rows}
    assert orders == {0, 1}


def test_reload_resumes_and_resubmission_does_not_double_count(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_study(client, admin)
    page = enter(client, study["slug"], PROLIFIC_PID="P1", STUDY_ID="S", SESSION_ID="X")
    consent_and_start(client, page)
    first = client.get(page).text
    assert first == client.get(page).text  # a reload shows the same trial
    action = re.search(r'action="(/p/[^"]+/trial/[^"]+)"', first).group(1)
    key = re.search(r'name="choice" value="([^"]+)"', first).group(1)
    client.post(action, data={"choice": key})
    client.post(action, data={"choice": key})  # double click / resubmission
    again = enter(client, study["slug"], PROLIFIC_PID="P1", STUDY_ID="S", SESSION_ID="X")
    assert again == page
    assert "Question 2 of 4" in client.get(again).text
    export = client.get(
        f"/api/v1/studies/{study['id']}/export/responses.csv",
        params={"include_partial": "true"},
        headers=admin,
    )
    assert len(list(csv.DictReader(io.StringIO(export.text)))) == 1


def test_mturk_preview_records_nothing(client: TestClient, admin: dict[str, str]) -> None:
    study = create_study(client, admin)
    response = client.get(
        f"/s/{study['slug']}", params={"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE", "hitId": "H"}
    )
    assert response.status_code == 200 and "Preview" in response.text
    image = re.search(r'src="(/s/[^"]+\.png)"', response.text).group(1)
    assert client.get(image).headers["content-type"] == "image/png"
    counts = client.get(f"/api/v1/studies/{study['id']}/counts", headers=admin).json()
    assert counts["participants"] == 0


def test_groups_fill_the_emptiest_counting_completed(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_study(
        client,
        admin,
        trials_per_participant=1,
        conditions=[{"name": "A", "baseline": True}, {"name": "B", "baseline": True}],
    )
    for worker in ("w1", "w2", "w3", "w4"):
        page = enter(client, study["slug"], participant=worker)
        consent_and_start(client, page)
        answer_token_trial(client, page)
    counts = client.get(f"/api/v1/studies/{study['id']}/counts", headers=admin).json()
    assert {g: c["completed"] for g, c in counts["groups"].items()} == {"A": 2, "B": 2}


def test_paused_and_closed_studies(client: TestClient, admin: dict[str, str]) -> None:
    study = create_study(client, admin)
    page = enter(client, study["slug"], participant="early")
    status = f"/api/v1/studies/{study['id']}/status"
    assert client.post(status, json={"status": "paused"}, headers=admin).status_code == 200
    assert client.get(f"/s/{study['slug']}", params={"participant": "late"}).status_code == 409
    assert client.get(page).status_code == 200  # a started participant may finish
    client.post(status, json={"status": "closed"}, headers=admin)
    response = client.get(f"/s/{study['slug']}", params={"participant": "early"})
    assert response.status_code == 409 and "closed" in response.text


def test_hashed_worker_ids(installed, database_url, embedder) -> None:  # type: ignore[no-untyped-def]
    from service_fixtures import make_settings

    from app.main import create_app

    app = create_app(make_settings(installed, database_url, hash_worker_ids=True))
    app.state.resources._embedder = embedder
    admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    with TestClient(app) as client:
        study = create_study(client, admin, trials_per_participant=1)
        page = enter(client, study["slug"], workerId="RAWWORKER", assignmentId="RAWASSIGN")
        consent_and_start(client, page)
        answer_token_trial(client, page)
        export = client.get(f"/api/v1/studies/{study['id']}/export/responses.csv", headers=admin)
    app.state.engine.dispose()
    assert "RAWWORKER" not in export.text
    row = next(csv.DictReader(io.StringIO(export.text)))
    assert len(row["worker_id"]) == 32


def test_baseline_tokens_are_the_label_tokens_first_two_dims(
    client: TestClient, admin: dict[str, str], embedder
) -> None:  # type: ignore[no-untyped-def]
    from agents import language

    study = create_study(client, admin, trials_per_participant=1)
    page = enter(client, study["slug"], participant="x")
    consent_and_start(client, page)
    answer_token_trial(client, page)
    export = client.get(f"/api/v1/studies/{study['id']}/export/responses.csv", headers=admin)
    row = next(csv.DictReader(io.StringIO(export.text)))
    tokens = language.label_tokens(embedder)[:, :2]
    labeled = json.loads(row["labelled_tokens"])
    assert len(labeled) == 8
    for cls, point in labeled.items():
        assert abs(point[0] - tokens[data.CLASSES.index(cls)][0]) < 1e-5
    target = tokens[data.CLASSES.index(row["target_class"])]
    assert abs(json.loads(row["token"])[1] - target[1]) < 1e-5


def test_showing_a_trial_writes_nothing_and_times_run_from_the_previous_answer(
    client: TestClient, admin: dict[str, str]
) -> None:
    from sqlalchemy import event, select
    from sqlalchemy.orm import Session

    from app.models import Participant

    engine = client.app.state.engine  # type: ignore[attr-defined]
    study = create_study(client, admin, trials_per_participant=3)
    page = enter(client, study["slug"], participant="timed")
    consent_and_start(client, page)
    writes: list[str] = []

    def count(_conn: object, _cursor: object, statement: str, *_args: object) -> None:
        if not statement.lstrip().upper().startswith("SELECT"):
            writes.append(statement)

    event.listen(engine, "before_cursor_execute", count)
    try:
        for _ in range(3):
            before = len(writes)
            client.get(page)
            assert writes[before:] == []  # a page view writes nothing (its reads may commit)
            answer_token_trial(client, page)
    finally:
        event.remove(engine, "before_cursor_execute", count)
    with Session(engine) as session:
        token = page.rsplit("/", 1)[1]
        participant = session.scalars(select(Participant).where(Participant.token == token)).one()
        trials = sorted(participant.trials, key=lambda t: t.index)
        assert all(t.shown_at is not None and t.submitted_at is not None for t in trials)
        for earlier, later in zip(trials, trials[1:], strict=False):
            assert later.shown_at == earlier.submitted_at


def test_the_token_preview_shows_pictures_of_kinds_its_map_does_not_name(
    client: TestClient, admin: dict[str, str]
) -> None:
    """As the instructions say of the trials: the pictures are of kinds not named on the map."""
    from app.models import Study
    from app.services import design
    from app.services.assets import images

    study = create_study(client, admin)
    response = client.get(
        f"/s/{study['slug']}", params={"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE", "hitId": "H"}
    )
    keys = re.findall(r'src="/s/[^"]+/preview/([^"/]+)\.png"', response.text)
    assert len(keys) == 2
    app = client.app
    res, key = app.state.resources, app.state.secrets.signing_key  # type: ignore[attr-defined]
    with app.state.sessions() as session:  # type: ignore[attr-defined]
        labeled, _ = design.preview_map(session.get(Study, study["id"]))
    pool = images.preview_pool(res, "test")
    shown = {res.image_class(i) for i in pool if images.preview_key(key, study["slug"], i) in keys}
    assert len(shown) == 2 and not shown & set(labeled)
