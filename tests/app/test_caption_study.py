"""Caption collection end to end: three validated labels per image, exported safely."""

from __future__ import annotations

import csv
import io
import re

from fastapi.testclient import TestClient
from study_helpers import answer_caption_trial, consent_and_start, create_study, enter


def caption_study(client: TestClient, admin: dict[str, str], **spec: object) -> dict:
    body: dict[str, object] = {
        "name": "Captions",
        "kind": "caption",
        "trials_per_participant": 3,
        "classes": ["cat", "ship", "frog"],
        "conditions": [],
    }
    body.update(spec)
    return create_study(client, admin, **body)


def test_caption_run_and_export(client: TestClient, admin: dict[str, str]) -> None:
    study = caption_study(client, admin, attention_checks=1)
    page = enter(client, study["slug"], workerId="CAPW", assignmentId="A", hitId="H")
    consent_and_start(client, page)
    first = client.get(page).text
    assert "Picture 1 of 4" in first
    for i in range(4):
        answer_caption_trial(client, page, [f"  furry  {i} ", "small", "=HYPERLINK(1)"])
    assert "CODE-1234" in client.get(page).text
    export = client.get(f"/api/v1/studies/{study['id']}/export/captions.csv", headers=admin)
    assert export.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(export.text)))
    assert len(rows) == 4
    scored = [r for r in rows if r["attention_check"] == "0"]
    assert {r["class"] for r in scored} == {"cat", "ship", "frog"}  # balanced across classes
    assert scored[0]["label_1"].startswith("furry ")  # trimmed, inner spaces collapsed
    assert all(r["label_3"] == "'=HYPERLINK(1)" for r in rows)  # no formula injection
    check = next(r for r in rows if r["attention_check"] == "1")
    assert check["passed_check"] == "1" and check["label_1"] == check["check_word"]
    for column in (
        "study_id",
        "worker_id",
        "image_id",
        "class",
        "label_1",
        "label_2",
        "label_3",
        "submitted_at",
    ):
        assert column in rows[0]
    assert rows[0]["worker_id"] == "CAPW"


def test_labels_are_validated(client: TestClient, admin: dict[str, str]) -> None:
    study = caption_study(client, admin)
    page = enter(client, study["slug"], participant="v")
    consent_and_start(client, page)
    html = client.get(page).text
    action = re.search(r'action="(/p/[^"]+/trial/[^"]+)"', html).group(1)
    empty = client.post(action, data={"label_1": "dog", "label_2": "   ", "label_3": "x"})
    assert empty.status_code == 422 and "label 2 is empty" in empty.text
    assert 'value="dog"' in empty.text  # the typed values are kept
    long = client.post(action, data={"label_1": "a" * 61, "label_2": "b", "label_3": "c"})
    assert long.status_code == 422 and "longer than 60" in long.text
    assert "Picture 1 of 3" in client.get(page).text  # nothing was recorded


def test_caption_pages_show_no_dataset_ids(client: TestClient, admin: dict[str, str]) -> None:
    study = caption_study(client, admin)
    page = enter(client, study["slug"], participant="ids")
    consent_and_start(client, page)
    html = client.get(page).text
    assert not re.search(r"(test|train)-\d{5}", html)
    image = re.search(r'src="(/p/[^"]+\.png)"', html).group(1)
    response = client.get(image)
    assert response.headers["content-type"] == "image/png"
    assert response.content[:8] == b"\x89PNG\r\n\x1a\n"
