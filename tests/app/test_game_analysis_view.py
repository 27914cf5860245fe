"""A game study's analysis on the admin page and the JSON API: a study with two conditions
is played through the real pages (real Sentence-BERT), and the page shows the accuracy
table, the tests, the learning fits and one learning curve per role; the API returns what
`protocomm analyze --json` prints for the study's rounds.csv; the curve is legible."""

from __future__ import annotations

import json
import re
import xml.etree.ElementTree as ET
from html import unescape
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from game_fixtures import (  # noqa: F401 - game_client (client) and game_models are fixtures
    LISTENS_AND_SPEAKS,
    game_client,
    game_models,
)
from study_helpers import ADMIN_TOKEN, CHOICE
from test_game_study import (
    create_game,
    describe,
    export,
    next_round,
    send,
    start,
    trial_of,
)

from agents import cli
from app.services import plot

ROUNDS = 4
sqlite_only = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
SVG_NS = "{http://www.w3.org/2000/svg}"


def play(client: TestClient, slug: str, worker: str, rounds: int = ROUNDS) -> None:  # noqa: F811
    """A participant who describes the marked picture and, as listener, picks the first."""
    _, html = start(client, slug, worker)
    for _ in range(rounds):
        trial = trial_of(client, html)
        if trial.role == "speaker":
            form = {"message": describe(trial)}
        else:
            form = {"choice": CHOICE.findall(html)[0]}
        html = next_round(client, send(client, html, **form))


def two_condition_game(client: TestClient, admin: dict[str, str]) -> dict:  # noqa: F811
    conditions = [
        {"name": "direct", "team": LISTENS_AND_SPEAKS},
        {"name": "again", "team": LISTENS_AND_SPEAKS},
    ]
    return create_game(
        client,
        admin,
        roles="alternate",
        block_rounds=2,
        trials_per_participant=ROUNDS,
        conditions=conditions,
    )


def analysis_url(study: dict) -> str:
    return f"/api/v1/studies/{study['id']}/analysis"


def text_of(html: str) -> str:
    return " ".join(unescape(re.sub(r"<[^>]+>", " ", html)).split())


@sqlite_only
def test_the_admin_page_and_the_api_analyze_a_played_game(
    client: TestClient,  # noqa: F811 - the imported fixture, by name
    admin: dict[str, str],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    study = two_condition_game(client, admin)
    for worker in ("p1", "p2", "p3", "p4"):  # two per condition, each role first once
        play(client, study["slug"], worker)
    play(client, study["slug"], "leaves-early", rounds=1)
    rows = export(client, admin, study, "rounds")
    assert len(rows) == 4 * ROUNDS

    # The API's analysis is the command's on the exported rounds.csv, exactly.
    answer = client.get(analysis_url(study), headers=admin)
    assert answer.status_code == 200, answer.text
    api = answer.json()
    exported = tmp_path / "rounds.csv"
    exported.write_text(
        client.get(f"/api/v1/studies/{study['id']}/export/rounds.csv", headers=admin).text
    )
    # The study's blocks are 2 rounds; the command's default is 5.
    assert cli.main(["analyze", str(exported), "--json", "--block-rounds", "2"]) == 0
    # The API adds the flow's counts from before the export (entered ... completed).
    flow = api.pop("participant_flow")
    assert json.loads(capsys.readouterr().out) == api
    assert flow[-1]["analysed"] == 4 and flow[-1]["entered"] == 5
    assert (api["rounds"], api["workers"], api["block_rounds"]) == (16, 4, 2)
    assert api["chance"] == 0.5 and set(api["tests"]) == {"speaker", "listener"}
    for role in ("speaker", "listener"):
        test = api["tests"][role]["conditions"] or {}
        assert test.get("n") == 8 or api["tests"][role]["note"]
    learning = {(f["condition"], f["role"]) for f in api["learning"]}
    assert learning == {
        (g, r) for g in ("direct", "again") for r in ("both", "speaker", "listener")
    }
    partial = client.get(analysis_url(study), params={"include_partial": "true"}, headers=admin)
    assert partial.json()["rounds"] == 17

    # The page: the accuracy table (counted here from the export), tests, fits and curves.
    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200
    page = client.get(f"/admin/studies/{study['id']}").text
    table = re.search(r'<table class="grid" id="rounds-table">(.*?)</table>', page, re.S)
    assert table, page
    for group in ("direct", "again"):
        for role in ("speaker", "listener"):
            mine = [r for r in rows if (r["group"], r["role"]) == (group, role)]
            right = sum(r["correct"] == "1" for r in mine)
            row = re.search(
                rf'<tr data-condition="{group}" data-role="{role}" data-block="all">(.*?)</tr>',
                table.group(1),
                re.S,
            )
            assert row, table.group(1)
            assert f"{100 * right / len(mine):.1f}% [" in text_of(row.group(1))
            assert f"({len(mine)})" in text_of(row.group(1))
            for block in ("1", "2"):
                assert f'data-role="{role}" data-block="{block}"' in table.group(1)
    assert len(re.findall(r'<tr data-condition="\w+" data-role="\w+"', page)) == 12 + 6
    tests = re.search(r'<ul id="rounds-tests">(.*?)</ul>', page, re.S)
    assert tests and "speaker:" in tests.group(1) and "listener:" in tests.group(1)
    fits = re.search(r'<table class="grid" id="learning-table">(.*?)</table>', page, re.S)
    assert fits and 'data-condition="direct" data-role="both"' in fits.group(1)
    for role in ("speaker", "listener"):
        curve = re.search(rf'<figure class="curve" id="curve-{role}">(<svg.*?</svg>)', page, re.S)
        assert curve, role
        legend = [t.text for t in ET.fromstring(curve.group(1)).iter(f"{SVG_NS}text")]
        assert {"direct", "again", "1-2", "3-4", "rounds", "chance (50%)"} <= set(legend)
    assert "<script" not in page.split('id="analysis"')[1]  # drawn by the server

    # A baseline adds its comparisons; the page's form keeps the choices.
    compared = client.get(f"/admin/studies/{study['id']}", params={"baseline": "direct"}).text
    assert "direct vs again" in text_of(compared) and "<option selected>direct" in compared
    blocks = client.get(f"/admin/studies/{study['id']}", params={"block_rounds": "4"}).text
    assert 'data-block="2"' not in blocks and 'value="4"' in blocks


@sqlite_only
def test_bad_analysis_requests_are_refused_with_a_sentence(
    client: TestClient,  # noqa: F811 - the imported fixture, by name
    admin: dict[str, str],
) -> None:
    study = two_condition_game(client, admin)
    empty = client.get(analysis_url(study), headers=admin)
    assert empty.status_code == 422
    assert "no finished participant's rounds" in empty.json()["detail"]
    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200
    page = client.get(f"/admin/studies/{study['id']}").text
    assert 'id="analysis-waits"' in page and 'id="rounds-table"' not in page
    play(client, study["slug"], "p1")
    for params, said in (
        ({"drop_failed_checks": "true"}, "game studies have no attention checks"),
        ({"block_rounds": "0"}, "block_rounds: input should be greater than or equal to 1"),
        ({"exclude": "nope"}, "--exclude names unknown group(s) ['nope']"),
        ({"baseline": "again"}, "the baseline group 'again' has no rounds"),
    ):
        response = client.get(analysis_url(study), params=params, headers=admin)
        assert response.status_code == 422 and said in response.json()["detail"], params
    shown = client.get(f"/admin/studies/{study['id']}", params={"baseline": "again"}).text
    error = re.search(r'<p class="error" id="analysis-error">(.*?)</p>', shown, re.S)
    assert error and "has no rounds" in unescape(error.group(1))


# --- the learning curve --------------------------------------------------------------------


def test_the_learning_curve_is_legible_and_faithful() -> None:
    blocks = ["1-5", "6-10", "11-15", "16-20"]
    names = [f"condition number {i} with a long name" for i in range(5)]
    series = {
        name: {b: (0.2 + 0.15 * b + 0.02 * i, 0.1 + 0.1 * b, 0.5 + 0.1 * b, 40) for b in range(4)}
        for i, name in enumerate(names)
    }
    del series[names[1]][1]  # a block without rounds breaks the line: 1 | 3, 4
    svg = plot.learning_curve(blocks, series, 0.5, "Participant speaks, agent listens")
    root = ET.fromstring(svg)
    width = float(root.get("viewBox", "").split()[2])
    runs = [len(e.get("points", "").split()) for e in root.iter(f"{SVG_NS}polyline")]
    assert sorted(runs) == [2, 4, 4, 4, 4]  # a lone point has no line
    points = [e for e in root.iter(f"{SVG_NS}path") if e.get("class") == "point"]
    assert len(points) == 4 * len(names) - 1
    tips = [e.findtext(f"{SVG_NS}title") for e in points]
    assert f"{names[0]}, rounds 6-10: 35.0% [0.200, 0.600], 40 rounds" in tips
    # Intervals are drawn from low to high on the accuracy axis (0% at y 234, 100% at 34).
    intervals = [e.get("d", "") for e in root.iter(f"{SVG_NS}path") if e.get("class") == "interval"]
    first = re.match(r"M[\d.]+ ([\d.]+)V([\d.]+)", intervals[0])
    assert first and (float(first.group(1)), float(first.group(2))) == (214.0, 134.0)
    # Legend entries and texts stay apart and inside the drawing; chance sits in the margin.
    texts = [e for e in root.iter(f"{SVG_NS}text") if e.get("class") == "legend"]
    boxes = [plot.line_box(float(t.get("x", 0)), float(t.get("y", 0)), t.text or "") for t in texts]
    assert [t.text for t in texts] == names and all(b[2] <= width for b in boxes)
    for i, a in enumerate(boxes):
        for b in boxes[i + 1 :]:
            assert a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1], (a, b)
    chance = next(e for e in root.iter(f"{SVG_NS}text") if e.get("class") == "chance-label")
    assert chance.text == "chance (50%)" and float(chance.get("x", 0)) > max(
        float(p.get("d", "M0").split()[0][1:]) for p in points
    )
    assert "Participant speaks, agent listens" in (root.get("aria-label") or "")
