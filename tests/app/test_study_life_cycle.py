"""A study's life cycle: duplicate (a new slug, editable settings), archive (off the list,
data kept), delete (only with the study's name), clear pilot runs; exact entry links."""

from __future__ import annotations

from fastapi.testclient import TestClient
from study_helpers import (
    ADMIN_TOKEN,
    answer_token_trial,
    consent_and_start,
    create_study,
    enter,
)


def login(client: TestClient) -> None:
    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200


def test_duplicate_a_study_from_the_page(client: TestClient, admin: dict[str, str]) -> None:
    login(client)
    study = create_study(client, admin, name="Original", trials_per_participant=3)
    page = enter(client, study["slug"], participant="w")
    consent_and_start(client, page)  # the original's settings are fixed now
    copied = client.post(f"/admin/studies/{study['id']}/duplicate")
    assert copied.status_code == 200 and "A copy of" in copied.text
    copy_id = int(str(copied.url).split("?")[0].rsplit("/", 1)[1])
    copy = client.get(f"/api/v1/studies/{copy_id}", headers=admin).json()
    assert copy["name"] == "Original (copy)" and copy["slug"] != study["slug"]
    assert copy["trials_per_participant"] == 3 and copy["conditions"] == study["conditions"]
    assert 'id="edit-form"' in copied.text  # nobody started the copy: its settings are open
    edited = client.post(
        f"/admin/studies/{copy_id}/settings",
        data={"name": "Second run", "trials_per_participant": "5"},
    )
    assert edited.status_code == 200
    assert client.get(f"/api/v1/studies/{copy_id}", headers=admin).json()["name"] == "Second run"
    api = client.post(f"/api/v1/studies/{study['id']}/duplicate", headers=admin)
    assert api.status_code == 201 and api.json()["name"] == "Original (copy)"


def test_archive_keeps_the_data_off_the_list(client: TestClient, admin: dict[str, str]) -> None:
    login(client)
    study = create_study(client, admin, name="Old study", trials_per_participant=1)
    page = enter(client, study["slug"], participant="w")
    consent_and_start(client, page)
    answer_token_trial(client, page)
    assert client.post(f"/admin/studies/{study['id']}/archive").status_code == 200
    assert "Old study" not in client.get("/admin").text
    assert "Old study" in client.get("/admin?archived=true").text
    assert client.get("/api/v1/studies", headers=admin).json() == []
    archived = client.get("/api/v1/studies", params={"archived": "true"}, headers=admin).json()
    assert [s["id"] for s in archived] == [study["id"]] and archived[0]["archived_at"]
    export = client.get(f"/api/v1/studies/{study['id']}/export/responses.csv", headers=admin)
    assert export.text.count("\n") == 2  # the header and the answer: kept
    back = client.post(
        f"/api/v1/studies/{study['id']}/archive", json={"archived": False}, headers=admin
    )
    assert back.json()["archived_at"] is None and "Old study" in client.get("/admin").text


def test_delete_asks_for_the_name(client: TestClient, admin: dict[str, str]) -> None:
    login(client)
    study = create_study(client, admin, name="Doomed", trials_per_participant=1)
    consent_and_start(client, enter(client, study["slug"], participant="w"))
    wrong = client.post(f"/admin/studies/{study['id']}/delete", data={"confirm": "doomed"})
    assert wrong.status_code == 422 and "type the study&#39;s name" in wrong.text
    gone = client.post(f"/admin/studies/{study['id']}/delete", data={"confirm": "Doomed"})
    assert gone.status_code == 200 and "Study “Doomed” and all its data were deleted" in gone.text
    assert client.get(f"/api/v1/studies/{study['id']}", headers=admin).status_code == 404
    other = create_study(client, admin, name="Also doomed")
    url = f"/api/v1/studies/{other['id']}"
    assert client.delete(url, headers=admin).status_code == 422
    assert client.delete(url, params={"confirm": "Also doomed"}, headers=admin).status_code == 204
    assert client.get(url, headers=admin).status_code == 404


def test_clear_pilot_runs_keeps_the_settings(client: TestClient, admin: dict[str, str]) -> None:
    login(client)
    study = create_study(client, admin, trials_per_participant=2)
    ran = client.post(f"/admin/studies/{study['id']}/pilot", data={"participants": "3"})
    assert ran.status_code == 200
    cleared = client.post(f"/admin/studies/{study['id']}/clear-pilots")
    assert cleared.status_code == 200 and "3 pilot run(s) deleted" in cleared.text
    counts = client.get(f"/api/v1/studies/{study['id']}/counts?include_pilot=true", headers=admin)
    assert counts.json()["participants"] == 0
    after = client.get(f"/api/v1/studies/{study['id']}", headers=admin).json()
    assert after["trials_per_participant"] == 2 and after["slug"] == study["slug"]
    api = client.delete(f"/api/v1/studies/{study['id']}/pilots", headers=admin)
    assert api.json() == {"deleted": 0}


def test_entry_links_are_shown_as_pasted(client: TestClient, admin: dict[str, str]) -> None:
    login(client)
    study = create_study(client, admin)
    page = client.get(f"/admin/studies/{study['id']}").text
    assert f'<code id="link-mturk">http://testserver/s/{study["slug"]}</code>' in page
    assert "…" not in page.split('id="link-mturk"')[1].split("</li>")[0]
    assert page.count('data-copy="link-') == 3
