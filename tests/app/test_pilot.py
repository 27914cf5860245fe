"""`protocomm pilot`: simulated participants through a study, kept out of real exports."""

from __future__ import annotations

import csv
import io
import json
import re
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from live_server import free_port
from sqlalchemy import func, select
from study_helpers import ADMIN_TOKEN, create_study, use_database

from app import cli
from app.config import Settings
from app.models import Participant
from app.services.studies import new_slug


def test_pilot_runs_participants_end_to_end(
    client: TestClient,
    admin: dict[str, str],
    settings: Settings,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    study = create_study(
        client,
        admin,
        trials_per_participant=3,
        attention_checks=1,
        conditions=[{"name": "A", "baseline": True}, {"name": "B", "baseline": True}],
    )
    use_database(monkeypatch, settings)
    assert cli.main(["pilot", study["slug"], "--participants", "4", "--seed", "3"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["participants"] == 4 and report["trials"] == 16
    assert {g: v["participants"] for g, v in report["groups"].items()} == {"A": 2, "B": 2}
    url = f"/api/v1/studies/{study['id']}/export/responses.csv"
    assert len(list(csv.DictReader(io.StringIO(client.get(url, headers=admin).text)))) == 0
    piloted = client.get(url, params={"include_pilot": "true"}, headers=admin).text
    rows = list(csv.DictReader(io.StringIO(piloted)))
    assert len(rows) == 16 and all(r["pilot"] == "1" for r in rows)
    assert (
        client.get(f"/api/v1/studies/{study['id']}/counts", headers=admin).json()["participants"]
        == 0
    )


def test_pilot_unknown_study_is_one_sentence(
    settings: Settings, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    use_database(monkeypatch, settings)
    assert cli.main(["pilot", "no-such-study"]) == 2
    assert "no study 'no-such-study'" in capsys.readouterr().err


def test_pilot_on_a_database_nobody_serves_is_one_sentence(
    installed: tuple[Path, Path],
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setenv(
        "PROTOCOMM_DATABASE_URL", f"postgresql+psycopg://postgres@127.0.0.1:{free_port()}/x"
    )
    monkeypatch.setenv("PROTOCOMM_DATA_DIR", str(installed[0]))
    monkeypatch.setenv("PROTOCOMM_MODELS_DIR", str(installed[1]))
    assert cli.main(["pilot", "some-study"]) == 2
    err = capsys.readouterr().err
    assert "cannot be reached: connection refused" in err and "Traceback" not in err


def test_study_slugs_never_start_with_a_dash() -> None:
    # One in 64 did, and `protocomm pilot -Xy...` then read the slug as an unknown option.
    slugs = {new_slug() for _ in range(2000)}
    assert len(slugs) == 2000
    assert not any(slug.startswith("-") for slug in slugs)
    assert all(len(slug) == 12 and re.fullmatch(r"[A-Za-z0-9_-]+", slug) for slug in slugs)


def test_a_pilot_that_fails_leaves_no_participant_behind(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    from dataclasses import replace

    study = create_study(client, admin, conditions=[{"name": "T", "team": teams["human"]}])
    res = client.app.state.resources  # type: ignore[attr-defined]
    team = res.teams[teams["human"]]
    res.teams[team.id] = replace(team, sha256="0" * 64)  # retrained after the study was made
    try:
        client.post("/admin/login", data={"token": ADMIN_TOKEN})
        failed = client.post(f"/admin/studies/{study['id']}/pilot", data={"participants": "3"})
        assert failed.status_code == 503 and "changed since the study was created" in failed.text
    finally:
        res.teams[team.id] = team
    counts = client.get(
        f"/api/v1/studies/{study['id']}/counts", params={"include_pilot": True}, headers=admin
    ).json()
    assert counts["participants"] == 0
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        assert session.scalar(select(func.count()).select_from(Participant)) == 0
