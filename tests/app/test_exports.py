"""Exports: a name the study does not have is refused with the ones it has; the Excel
download is the same UTF-8 file behind a byte-order mark, non-Latin captions intact."""

from __future__ import annotations

import csv
import io

import pytest
from fastapi.testclient import TestClient
from study_helpers import (
    ADMIN_TOKEN,
    answer_caption_trial,
    consent_and_start,
    create_study,
    enter,
)

from app.models import Condition, Study
from app.services import export
from app.services.errors import NotFound


def test_an_export_of_another_kind_is_refused(client: TestClient, admin: dict[str, str]) -> None:
    token = create_study(client, admin)
    caption = create_study(client, admin, kind="caption", classes=["cat", "frog"], conditions=[])
    url = "/api/v1/studies/{}/export/{}.csv"
    for study, what in ((token, "rounds"), (token, "captions"), (caption, "responses")):
        answer = client.get(url.format(study["id"], what), headers=admin)
        assert answer.status_code == 404, (study["kind"], what)
    answer = client.get(url.format(caption["id"], "rounds"), headers=admin)
    assert answer.json()["detail"] == (
        "rounds.csv is not an export of this caption study; it has captions.csv, caption-texts.csv"
    )
    answer = client.get(url.format(token["id"], "caption-texts"), headers=admin)
    assert answer.status_code == 404 and "it has responses.csv" in answer.json()["detail"]
    assert client.get(url.format(token["id"], "responses"), headers=admin).status_code == 200


def test_a_game_without_people_has_no_events() -> None:
    agents = Study(kind="game", conditions=[Condition(name="a", source="team")])
    people = Study(kind="game", conditions=[Condition(name="p", source="human")])
    assert export.exports_of(agents) == ("rounds", "bonuses", "refusals", "flow")
    assert export.exports_of(people) == ("rounds", "bonuses", "refusals", "events", "flow")
    with pytest.raises(NotFound, match="it has rounds.csv, bonuses.csv, refusals.csv, flow.csv$"):
        export.export_csv(None, agents, "events")  # type: ignore[arg-type]
    with pytest.raises(NotFound, match="not an export of this game study"):
        export.export_csv(None, people, "responses")  # type: ignore[arg-type]


def test_the_excel_download_keeps_non_latin_captions(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_study(
        client, admin, kind="caption", trials_per_participant=1, classes=["bird"], conditions=[]
    )
    page = enter(client, study["slug"], participant="w")
    consent_and_start(client, page)
    answer_caption_trial(client, page, ["鳥", "Лошадь", "🐸"])
    url = f"/api/v1/studies/{study['id']}/export/captions.csv"
    plain = client.get(url, headers=admin)
    excel = client.get(url, params={"excel": "true"}, headers=admin)
    assert excel.status_code == 200 and excel.headers["content-type"].startswith("text/csv")
    assert excel.content == b"\xef\xbb\xbf" + plain.content and not plain.content.startswith(
        b"\xef\xbb\xbf"
    )
    assert 'filename="study-' in excel.headers["content-disposition"]
    (row,) = csv.DictReader(io.StringIO(excel.content.decode("utf-8-sig")))
    assert (row["label_1"], row["label_2"], row["label_3"]) == ("鳥", "Лошадь", "🐸")
    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200
    page_html = client.get(f"/admin/studies/{study['id']}").text
    assert f'href="{url}?excel=true"' in page_html
