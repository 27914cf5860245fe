"""`protocomm power`, the API's /power and the study page's power, from a study's pilot."""

from __future__ import annotations

import html
import json
import re

import pytest
from fastapi.testclient import TestClient
from study_helpers import ADMIN_TOKEN, create_study, use_database

from app import cli
from app.config import Settings

TWO_GROUPS = [{"name": "A", "baseline": True}, {"name": "B", "baseline": True}]


def two_group_study(client: TestClient, admin: dict[str, str], trials: int) -> dict:
    """A token study of two baseline groups, A and B, of ``trials`` trials each."""
    return create_study(client, admin, trials_per_participant=trials, conditions=TWO_GROUPS)


def test_power_from_a_pilot(
    client: TestClient,
    admin: dict[str, str],
    settings: Settings,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    study = two_group_study(client, admin, trials=6)
    use_database(monkeypatch, settings)
    slug = study["slug"]
    assert cli.main(["power", slug]) == 2
    assert "power needs a pilot of 2 or more participants in each of A and B" in (
        capsys.readouterr().err
    )
    assert cli.main(["pilot", slug, "--participants", "8", "--seed", "1"]) == 0
    capsys.readouterr()
    args = ["power", slug, "--effect", "0.10", "--reps", "200", "--json"]
    assert cli.main(args) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["source"] == "pilot runs" and result["pilot_people"] == [4, 4]
    assert result["groups"] == ["A", "B"] and result["trials_per_person"] == 6
    low, high = result["accuracy"]
    assert high - low == pytest.approx(0.10) and not result["observed_effect"]
    assert result["current"] is None  # no real participant yet
    for rec in result["recommendations"]:
        n_low, n_high = rec["n_range"]
        assert n_low <= rec["n_per_group"] <= n_high
        at = rec["at_n"]
        assert at["ci95"][0] <= at["power"] <= at["ci95"][1] and at["power"] >= rec["target"]
    api = client.get(
        f"/api/v1/studies/{study['id']}/power",
        params={"effect": 0.10, "reps": 200},
        headers=admin,
    )
    assert api.status_code == 200 and api.json() == result
    # The report in words, and the page.
    assert cli.main(args[:-1]) == 0
    report = capsys.readouterr().out
    assert "80% power:" in report and "90% power:" in report
    client.post("/admin/login", data={"token": ADMIN_TOKEN})
    page = client.get(f"/admin/studies/{study['id']}").text
    assert 'id="power"' in page and "simulated from the pilot runs (4 and 4 people)" in page
    # The sample size a study needs takes seconds of simulation: the page offers it.
    assert 'data-target="0.8"' not in page
    asked = re.search(r'<li id="power-recommend"><a href="([^"]+)"', page)
    assert asked, page[page.find('id="power"') :][:2000]
    recommended = client.get(html.unescape(asked.group(1))).text
    assert 'data-target="0.8"' in recommended and 'data-target="0.9"' in recommended
    assert 'id="power-recommend"' not in recommended


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--effect", "0.9"], "leaves 0..1"),
        (["--other", "C"], "'C' is not a group of this study; its groups: A, B"),
        (["--reps", "5"], "reps (simulated studies per N) must be 10 to 100000"),
        (["--role", "speaker"], "role applies to game studies only"),
    ],
)
def test_bad_power_input_is_one_sentence(
    client: TestClient,
    admin: dict[str, str],
    settings: Settings,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    flags: list[str],
    message: str,
) -> None:
    study = two_group_study(client, admin, trials=3)
    use_database(monkeypatch, settings)
    assert cli.main(["pilot", study["slug"], "--participants", "4"]) == 0
    capsys.readouterr()
    assert cli.main(["power", study["slug"], *flags]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_a_study_of_one_group_has_no_power_to_compute(
    client: TestClient,
    admin: dict[str, str],
    settings: Settings,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    study = create_study(client, admin)
    use_database(monkeypatch, settings)
    assert cli.main(["power", study["slug"]]) == 2
    assert "power compares two groups" in capsys.readouterr().err
    response = client.get(f"/api/v1/studies/{study['id']}/power", headers=admin)
    assert response.status_code == 422 and "power compares two groups" in response.text
