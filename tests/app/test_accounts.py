"""Experimenter accounts (issue 34): users and roles, study owners and members behind one
dependency (a study not yours is a 404), personal API tokens, sessions that end when they
must, and the audit trail; on SQLite and PostgreSQL."""

from __future__ import annotations

import csv
import io
import re

import httpx
import protocomm_client as pc
import pytest
from fastapi.testclient import TestClient
from study_helpers import ADMIN_TOKEN, create_study, use_database

from app import cli
from app.config import Settings
from app.services.auth import COOKIE

PASSWORD = "owl-bench-lantern-7731"
STUDIES = "/api/v1/studies"


def _add_user(client: TestClient, admin: dict[str, str], name: str, role: str) -> int:
    """A user made on the users page (by the admin token); returns their id."""
    page = client.post(
        "/admin/users", data={"name": name, "password": PASSWORD, "role": role}, headers=admin
    )
    assert page.status_code == 200 and f"{name} can log in now" in page.text, page.text
    found = re.search(
        rf'action="/admin/users/(\d+)/role"[^>]*><select name="role" '
        rf'aria-label="role of {name}"',
        page.text,
    )
    assert found, page.text
    return int(found.group(1))


def _log_in(client: TestClient, name: str, password: str = PASSWORD) -> TestClient:
    """A browser of its own, logged in as ``name``."""
    browser = TestClient(client.app)
    answer = browser.post(
        "/admin/login", data={"name": name, "password": password}, follow_redirects=False
    )
    assert answer.status_code == 303, answer.text
    return browser


def _study(browser: TestClient, name: str) -> dict:
    made = browser.post(
        STUDIES,
        json={
            "name": name,
            "kind": "token",
            "trials_per_participant": 4,
            "completion_code": "CODE-1234",
            "conditions": [{"name": "BERT", "baseline": True}],
        },
    )
    assert made.status_code == 201, made.text
    return made.json()


def _pilot(browser: TestClient, study_id: int, n: int = 2) -> None:
    ran = browser.post(
        f"/admin/studies/{study_id}/pilot", data={"participants": str(n)}, follow_redirects=False
    )
    assert ran.status_code == 303, ran.text


def _reads(browser: TestClient, study_id: int) -> list[int]:
    """The status of each way to read a study: API, page, counts, analysis, export."""
    paths = (
        f"{STUDIES}/{study_id}",
        f"/admin/studies/{study_id}",
        f"{STUDIES}/{study_id}/counts",
        f"{STUDIES}/{study_id}/analysis?include_pilot=true",
        f"{STUDIES}/{study_id}/export/responses.csv?include_pilot=true",
    )
    return [browser.get(p, follow_redirects=False).status_code for p in paths]


def _audit(client: TestClient, admin: dict[str, str]) -> list[tuple[str, str]]:
    lines = client.get("/api/v1/audit", headers=admin).json()
    return [(line["actor"], line["action"]) for line in reversed(lines)]


# --- membership: an experimenter sees only their studies -------------------------------------


def test_an_experimenter_sees_only_their_own_studies(
    client: TestClient, admin: dict[str, str]
) -> None:
    before = create_study(client, admin, name="Made before accounts")  # no owner
    _add_user(client, admin, "alice", "experimenter")
    _add_user(client, admin, "bob", "experimenter")
    alice, bob = _log_in(client, "alice"), _log_in(client, "bob")
    mine, theirs = _study(alice, "Alice study"), _study(bob, "Bob study")
    _pilot(alice, mine["id"])
    _pilot(bob, theirs["id"])

    assert [s["name"] for s in alice.get(STUDIES).json()] == ["Alice study"]
    assert [s["name"] for s in bob.get(STUDIES).json()] == ["Bob study"]
    dashboard = alice.get("/admin").text
    assert "Alice study" in dashboard and "Bob study" not in dashboard
    assert "Made before accounts" not in dashboard
    assert _reads(alice, mine["id"]) == [200] * 5
    # Bob study and the ownerless one answer exactly as a study that does not exist.
    missing = alice.get(f"{STUDIES}/99999").json()["detail"].replace("99999", "{id}")
    for other in (theirs["id"], before["id"]):
        assert _reads(alice, other) == [404] * 5
        answer = alice.get(f"{STUDIES}/{other}").json()["detail"]
        assert answer.replace(str(other), "{id}") == missing
        for method, path in (
            ("PATCH", f"{STUDIES}/{other}"),
            ("POST", f"{STUDIES}/{other}/status"),
            ("DELETE", f"{STUDIES}/{other}?confirm=x"),
            ("POST", f"/admin/studies/{other}/status"),
            ("POST", f"/admin/studies/{other}/pilot"),
            ("POST", f"/admin/studies/{other}/members"),
        ):
            assert alice.request(method, path, json={}).status_code == 404, (method, path)
    # Alice's export holds her participants only.
    rows = list(
        csv.DictReader(
            io.StringIO(
                alice.get(f"{STUDIES}/{mine['id']}/export/responses.csv?include_pilot=true").text
            )
        )
    )
    assert rows and {r["study_id"] for r in rows} == {str(mine["id"])}
    # The admin token (break-glass) sees every study, the ownerless one too.
    names = {s["name"] for s in client.get(STUDIES, headers=admin).json()}
    assert names == {"Alice study", "Bob study", "Made before accounts"}


def test_a_member_sees_the_study_and_the_owner_manages_members(
    client: TestClient, admin: dict[str, str]
) -> None:
    _add_user(client, admin, "alice", "experimenter")
    bob_id = _add_user(client, admin, "bob", "experimenter")
    alice, bob = _log_in(client, "alice"), _log_in(client, "bob")
    study = _study(alice, "Shared study")
    _pilot(alice, study["id"])
    assert _reads(bob, study["id"]) == [404] * 5
    added = alice.post(f"/admin/studies/{study['id']}/members", data={"name": "bob"})
    assert added.status_code == 200 and "bob" in added.text
    assert _reads(bob, study["id"]) == [200] * 5
    # A member edits, but only the owner manages members and deletes the study.
    assert bob.patch(f"{STUDIES}/{study['id']}", json={"trials_per_participant": 6}).is_success
    refused = bob.post(f"/admin/studies/{study['id']}/members", data={"name": "alice"})
    assert refused.status_code == 403 and "owner" in refused.text
    assert bob.delete(f"{STUDIES}/{study['id']}?confirm=Shared study").status_code == 403
    again = alice.post(f"/admin/studies/{study['id']}/members", data={"name": "bob"})
    assert again.status_code == 409 and "already" in again.text
    unknown = alice.post(f"/admin/studies/{study['id']}/members", data={"name": "nobody"})
    assert unknown.status_code == 404 and "no user named" in unknown.text
    removed = alice.post(f"/admin/studies/{study['id']}/members/{bob_id}/remove")
    assert removed.status_code == 200
    assert _reads(bob, study["id"]) == [404] * 5
    # The same through the API, for scripts.
    members = f"{STUDIES}/{study['id']}/members"
    assert alice.post(members, json={"name": "bob"}).json()["name"] == "bob"
    assert [m["name"] for m in bob.get(members).json()] == ["bob"]
    assert bob.get(f"{STUDIES}/{study['id']}").json()["owner"] == "alice"
    assert bob.delete(f"{members}/{bob_id}").status_code == 403
    assert alice.delete(f"{members}/{bob_id}").status_code == 204
    assert bob.get(members).status_code == 404


# --- roles: a viewer reads, never exports worker ids nor edits -------------------------------


def test_a_viewer_reads_the_analysis_but_cannot_export_worker_ids_or_edit(
    client: TestClient, admin: dict[str, str]
) -> None:
    _add_user(client, admin, "alice", "experimenter")
    _add_user(client, admin, "vic", "viewer")
    alice, vic = _log_in(client, "alice"), _log_in(client, "vic")
    study = _study(alice, "Watched study")
    _pilot(alice, study["id"], 3)
    assert alice.post(f"/admin/studies/{study['id']}/members", data={"name": "vic"}).is_success
    sid = study["id"]

    assert vic.get(f"{STUDIES}/{sid}/counts?include_pilot=true").json()["participants"] == 3
    analysis = vic.get(f"{STUDIES}/{sid}/analysis?include_pilot=true")
    assert analysis.status_code == 200 and analysis.json()
    page = vic.get(f"/admin/studies/{sid}?include_pilot=true")
    assert page.status_code == 200 and 'id="read-only"' in page.text
    assert 'id="export-responses"' not in page.text and 'id="edit-form"' not in page.text
    for what in ("responses", "captions", "rounds", "bonuses"):
        refused = vic.get(f"{STUDIES}/{sid}/export/{what}.csv")
        assert refused.status_code == 403 and "viewer" in refused.json()["detail"], what
    flow = vic.get(f"{STUDIES}/{sid}/export/flow.csv?include_pilot=true")  # counts, no ids
    assert flow.status_code == 200 and "worker" not in flow.text, flow.text
    for method, path, body in (
        ("PATCH", f"{STUDIES}/{sid}", {"trials_per_participant": 6}),
        ("POST", f"{STUDIES}/{sid}/status", {"status": "closed"}),
        ("POST", f"{STUDIES}/{sid}/duplicate", None),
        ("DELETE", f"{STUDIES}/{sid}/pilots", None),
        ("DELETE", f"{STUDIES}/{sid}?confirm=Watched study", None),
        ("POST", STUDIES, {"name": "x", "kind": "token", "conditions": [{"name": "A"}]}),
    ):
        answer = vic.request(method, path, json=body)
        assert answer.status_code == 403, (method, path, answer.text)
    for path, form in (
        (f"/admin/studies/{sid}/status", {"status": "closed"}),
        (f"/admin/studies/{sid}/pilot", {"participants": "1"}),
        (f"/admin/studies/{sid}/settings", {"trials_per_participant": "6"}),
    ):
        assert vic.post(path, data=form).status_code == 403, path
    assert vic.get(f"{STUDIES}/{sid}").json()["status"] == "open"
    assert vic.post("/api/v1/api-keys", json={"label": "x"}).status_code == 403


# --- sessions and tokens stop when they must --------------------------------------------------


def test_a_disabled_users_sessions_and_tokens_stop_at_once(
    client: TestClient, admin: dict[str, str]
) -> None:
    alice_id = _add_user(client, admin, "alice", "experimenter")
    alice = _log_in(client, "alice")
    made = alice.post("/api/v1/tokens", json={"name": "notebook", "days": 30})
    assert made.status_code == 201
    token = made.json()["token"]
    script = TestClient(client.app, headers={"Authorization": f"Bearer {token}"})
    _study(script, "Scripted study")  # the token acts as alice
    assert [s["name"] for s in alice.get(STUDIES).json()] == ["Scripted study"]
    assert (
        client.get("/api/v1/tokens", headers={"Authorization": f"Bearer {token}"}).json()[0]["name"]
        == "notebook"
    )

    disabled = client.post(f"/admin/users/{alice_id}/disable", headers=admin)
    assert disabled.status_code == 200 and "alice is disabled" in disabled.text
    assert alice.get(STUDIES).status_code == 401
    assert alice.get("/admin", follow_redirects=False).headers["location"] == "/admin/login"
    assert script.get(STUDIES).status_code == 401
    again = TestClient(client.app).post(
        "/admin/login", data={"name": "alice", "password": PASSWORD}
    )
    assert again.status_code == 401 and "wrong user name or password" in again.text


def test_a_new_password_ends_every_session_and_a_revoked_token_opens_nothing(
    client: TestClient, admin: dict[str, str]
) -> None:
    alice_id = _add_user(client, admin, "alice", "experimenter")
    alice, other = _log_in(client, "alice"), _log_in(client, "alice")
    token = alice.post("/api/v1/tokens", json={"name": "cron"}).json()
    reset = client.post(
        f"/admin/users/{alice_id}/password", data={"password": "new-" + PASSWORD}, headers=admin
    )
    assert reset.status_code == 200 and "sessions ended" in reset.text
    assert alice.get(STUDIES).status_code == 401 and other.get(STUDIES).status_code == 401
    alice = _log_in(client, "alice", "new-" + PASSWORD)
    bearer = {"Authorization": f"Bearer {token['token']}"}
    assert client.get(STUDIES, headers=bearer).status_code == 200  # tokens outlive a password
    assert alice.delete(f"/api/v1/tokens/{token['id']}").status_code == 204
    assert client.get(STUDIES, headers=bearer).status_code == 401
    # Her own password change, on her account page, ends her sessions too.
    changed = alice.post(
        "/admin/account/password",
        data={"current": "new-" + PASSWORD, "password": "third-" + PASSWORD},
        follow_redirects=False,
    )
    assert changed.status_code == 303
    assert alice.get(STUDIES).status_code == 401
    _log_in(client, "alice", "third-" + PASSWORD)


def test_logout_ends_the_users_session(client: TestClient, admin: dict[str, str]) -> None:
    _add_user(client, admin, "alice", "experimenter")
    alice = _log_in(client, "alice")
    cookie = alice.cookies[COOKIE]
    assert alice.post("/admin/logout", follow_redirects=False).status_code == 303
    copy = TestClient(client.app, cookies={COOKIE: cookie})
    assert copy.get(STUDIES).status_code == 401


# --- bad input ------------------------------------------------------------------------------


def test_a_wrong_password_answers_as_an_unknown_user(
    client: TestClient, admin: dict[str, str]
) -> None:
    _add_user(client, admin, "alice", "experimenter")
    wrong = TestClient(client.app).post(
        "/admin/login", data={"name": "alice", "password": "not-" + PASSWORD}
    )
    unknown = TestClient(client.app).post(
        "/admin/login", data={"name": "mallory", "password": PASSWORD}
    )
    assert wrong.status_code == unknown.status_code == 401
    error = re.compile(r'<p class="error" id="error">([^<]*)</p>')
    assert (
        error.findall(wrong.text) == error.findall(unknown.text) == ["wrong user name or password"]
    )


def test_failed_logins_are_throttled_per_user_and_per_address(
    client: TestClient, admin: dict[str, str]
) -> None:
    _add_user(client, admin, "alice", "experimenter")
    _add_user(client, admin, "bob", "experimenter")
    # Alice's and Bob's browsers logged in before: each holds a device cookie of its own.
    alice, bob = _log_in(client, "alice"), _log_in(client, "bob")
    guesser = TestClient(client.app)
    for i in range(10):
        assert (
            guesser.post(
                "/admin/login", data={"name": "alice", "password": f"guess-{i}-{PASSWORD}"}
            ).status_code
            == 401
        )
    # The guesser's address waits, for any name ...
    locked = guesser.post("/admin/login", data={"name": "bob", "password": PASSWORD})
    assert locked.status_code == 429 and int(locked.headers["retry-after"]) > 0
    # ... and so does the user guessed at, even from her own browser ...
    again = alice.post("/admin/login", data={"name": "alice", "password": PASSWORD})
    assert again.status_code == 429 and "too many failed logins" in again.text
    # ... but not another user from theirs.
    assert (
        bob.post(
            "/admin/login", data={"name": "bob", "password": PASSWORD}, follow_redirects=False
        ).status_code
        == 303
    )


def test_weak_passwords_and_bad_names_are_refused_with_a_sentence(
    client: TestClient, admin: dict[str, str]
) -> None:
    for name, password, words in (
        ("alice", "short-pw", "at least 12 characters"),
        ("alice", "123qweasdzxc", "most common"),  # in zxcvbn's list
        ("alice", "alice-alice-alice", "user name"),
        ("bad name!", PASSWORD, "a user name has"),
    ):
        answer = client.post(
            "/admin/users",
            data={"name": name, "password": password, "role": "viewer"},
            headers=admin,
        )
        assert answer.status_code == 422 and words in answer.text, (password, answer.text)
    _add_user(client, admin, "alice", "viewer")
    twice = client.post(
        "/admin/users",
        data={"name": "ALICE", "password": PASSWORD, "role": "viewer"},
        headers=admin,
    )
    assert twice.status_code == 409 and "exists already" in twice.text
    bad_role = client.post(
        "/admin/users",
        data={"name": "carol", "password": PASSWORD, "role": "owner"},
        headers=admin,
    )
    assert bad_role.status_code == 422 and "role must be one of" in bad_role.text


def test_the_last_admin_can_be_neither_disabled_nor_demoted(
    client: TestClient, admin: dict[str, str]
) -> None:
    ann = _add_user(client, admin, "ann", "admin")
    for path, form in (
        (f"/admin/users/{ann}/disable", {}),
        (f"/admin/users/{ann}/role", {"role": "experimenter"}),
    ):
        refused = client.post(path, data=form, headers=admin)
        assert refused.status_code == 409 and "last admin" in refused.text, path
    cyd = _add_user(client, admin, "cyd", "admin")
    assert client.post(
        f"/admin/users/{ann}/role", data={"role": "viewer"}, headers=admin
    ).is_success
    assert client.post(f"/admin/users/{cyd}/disable", headers=admin).status_code == 409
    # Only admins manage users: an experimenter's request is refused.
    _add_user(client, admin, "eve", "experimenter")
    eve = _log_in(client, "eve")
    assert eve.get("/admin/users").status_code == 403
    assert eve.post(f"/admin/users/{cyd}/disable").status_code == 403
    assert eve.get("/api/v1/audit").status_code == 403


# --- the audit trail ------------------------------------------------------------------------


def test_the_audit_trail_records_each_action_with_its_user(
    client: TestClient, admin: dict[str, str]
) -> None:
    vic_id = _add_user(client, admin, "vic", "viewer")
    _add_user(client, admin, "alice", "experimenter")
    TestClient(client.app).post("/admin/login", data={"name": "alice", "password": "nope"})
    alice = _log_in(client, "alice")
    sid = _study(alice, "Audited study")["id"]
    assert alice.patch(f"{STUDIES}/{sid}", json={"trials_per_participant": 6}).is_success
    _pilot(alice, sid, 2)
    exported = alice.get(f"{STUDIES}/{sid}/export/responses.csv?include_pilot=true")
    rows = len(list(csv.DictReader(io.StringIO(exported.text))))
    assert rows == 2 * 6
    for status in ("paused", "closed"):
        assert alice.post(f"{STUDIES}/{sid}/status", json={"status": status}).is_success
    alice.post(f"/admin/studies/{sid}/members", data={"name": "vic"})
    alice.post(f"/admin/studies/{sid}/members/{vic_id}/remove")
    token = alice.post("/api/v1/tokens", json={"name": "script"}).json()
    assert alice.delete(f"/api/v1/tokens/{token['id']}").status_code == 204
    client.post(f"/admin/users/{vic_id}/disable", headers=admin)
    assert alice.delete(f"{STUDIES}/{sid}?confirm=Audited study").status_code == 204
    alice.post("/admin/logout")

    assert _audit(client, admin) == [
        ("admin token", "user_created"),
        ("admin token", "user_created"),
        ("alice", "login_failed"),
        ("alice", "login"),
        ("alice", "study_created"),
        ("alice", "study_edited"),
        ("alice", "pilot_run"),
        ("alice", "export"),
        ("alice", "study_paused"),
        ("alice", "study_closed"),
        ("alice", "member_added"),
        ("alice", "member_removed"),
        ("alice", "token_created"),
        ("alice", "token_revoked"),
        ("admin token", "user_disabled"),
        ("alice", "study_deleted"),
        ("alice", "logout"),
    ]
    lines = client.get("/api/v1/audit", headers=admin).json()
    export = next(line for line in lines if line["action"] == "export")
    assert export["detail"] == {"file": f"study-{sid}-responses.csv", "rows": rows}
    assert export["study_id"] == sid and export["address"] == "testclient"
    edited = next(line for line in lines if line["action"] == "study_edited")
    assert edited["detail"] == {"fields": "trials_per_participant"}
    failed = next(line for line in lines if line["action"] == "login_failed")
    assert failed["user_id"] is None  # the name claimed, not an account
    # The study's lines outlive it; the admin pages show them and audit.csv has them all.
    assert [
        line["action"] for line in client.get(f"/api/v1/audit?study_id={sid}", headers=admin).json()
    ][-1] == "study_created"
    page = client.get("/admin/audit", headers=admin)
    assert page.status_code == 200 and f"study-{sid}-responses.csv" in page.text
    body = client.get("/admin/audit.csv", headers=admin)
    table = list(csv.DictReader(io.StringIO(body.text)))
    assert body.headers["content-disposition"] == 'attachment; filename="audit.csv"'
    assert [r["action"] for r in table][-1] == "logout" and len(table) == len(lines)


def test_the_study_page_shows_owner_members_and_its_audit_lines(
    client: TestClient, admin: dict[str, str]
) -> None:
    _add_user(client, admin, "alice", "experimenter")
    _add_user(client, admin, "bob", "viewer")
    alice = _log_in(client, "alice")
    sid = _study(alice, "Page study")["id"]
    alice.post(f"/admin/studies/{sid}/members", data={"name": "bob"})
    page = alice.get(f"/admin/studies/{sid}").text
    assert "Owner: alice" in page and "members: bob" in page
    assert re.search(r"<td>alice</td><td>member_added</td><td>user=bob</td>", page)
    audit_csv = alice.get(f"/admin/studies/{sid}/audit.csv").text
    assert {r["action"] for r in csv.DictReader(io.StringIO(audit_csv))} == {
        "study_created",
        "member_added",
    }
    # A member who is not the owner sees neither the members form nor the study's trail.
    bob = _log_in(client, "bob")
    assert 'id="add-member-form"' not in bob.get(f"/admin/studies/{sid}").text
    assert bob.get(f"/admin/studies/{sid}/audit.csv").status_code == 403


class _AppTransport(httpx.BaseTransport):
    """The Python client's requests handed to the app in this process (no socket)."""

    def __init__(self, app_client: TestClient) -> None:
        self.app_client = app_client

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        answer = self.app_client.request(
            request.method,
            request.url.raw_path.decode(),
            headers=dict(request.headers),
            content=request.read(),
        )
        return httpx.Response(answer.status_code, headers=answer.headers, content=answer.content)


# --- the break-glass admin token and scripts ------------------------------------------------


def test_the_admin_token_still_opens_everything(client: TestClient, admin: dict[str, str]) -> None:
    _add_user(client, admin, "alice", "experimenter")
    sid = _study(_log_in(client, "alice"), "Alice study")["id"]
    browser = TestClient(client.app)
    logged = browser.post("/admin/login", data={"token": ADMIN_TOKEN}, follow_redirects=False)
    assert logged.status_code == 303
    page = browser.get("/admin").text
    assert "admin token (admin)" in page and "Alice study" in page
    assert browser.get("/admin/users").status_code == 200
    account = browser.get("/admin/account")
    assert "has no account" in account.text
    assert browser.post("/api/v1/tokens", json={"name": "x"}).status_code == 422
    assert client.delete(f"{STUDIES}/{sid}?confirm=Alice study", headers=admin).status_code == 204


def test_the_python_client_takes_a_personal_token(
    client: TestClient, admin: dict[str, str]
) -> None:
    _add_user(client, admin, "alice", "experimenter")
    alice = _log_in(client, "alice")
    sid = _study(alice, "Alice study")["id"]
    create_study(client, admin, name="Someone else")
    token = alice.post("/api/v1/tokens", json={"name": "analysis notebook"}).json()["token"]
    assert token.startswith("pcu_")
    transport = _AppTransport(TestClient(client.app))
    with pc.Client("http://testserver", key=token, transport=transport, retries=0) as lab:
        assert [(s.id, s.owner) for s in lab.studies()] == [(sid, "alice")]
        with pytest.raises(pc.ApiError) as missing:
            lab.study(sid + 1)
        assert missing.value.status == 404
        second = lab.create_token("cron job", days=7)
        assert second.token and second.token.startswith("pcu_")
        assert {t.name for t in lab.tokens()} == {"analysis notebook", "cron job"}
        lab.revoke_token(second.id)
        assert [t.revoked for t in lab.tokens() if t.name == "cron job"] == [True]
    with pc.Client(
        "http://testserver", key="pcu_" + "x" * 43, transport=transport, retries=0
    ) as wrong:
        with pytest.raises(pc.ApiError) as refused:
            wrong.studies()
        assert refused.value.status == 401


# --- protocomm users ------------------------------------------------------------------------


def test_protocomm_users_makes_lists_resets_and_disables_accounts(
    client: TestClient,
    admin: dict[str, str],
    settings: Settings,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    use_database(monkeypatch, settings)

    def users(*args: str, stdin: str = "") -> tuple[int, str]:
        monkeypatch.setattr("sys.stdin", io.StringIO(stdin))
        code = cli.main(["users", *args])
        out = capsys.readouterr()
        return code, out.out + out.err

    assert users("add", "ada", "--role", "admin", "--password-stdin", stdin=PASSWORD + "\n") == (
        0,
        "ada (admin) can log in at /admin/login\n",
    )
    ada = _log_in(client, "ada")
    assert ada.get("/admin/users").status_code == 200
    code, out = users("list")
    assert code == 0 and out.startswith("ada\tadmin\tactive\tcreated ")
    # Mistakes are one sentence and exit 2; a password is never an argument.
    for args, stdin, words in (
        (("add", "bo", "--password-stdin"), "short\n", "at least 12 characters"),
        (("add", "bo"), PASSWORD, "no terminal to ask for the password on"),
        (("add", "ADA", "--password-stdin"), PASSWORD, "exists already"),
        (("disable", "ada"), "", "ada is the last admin"),
        (("reset-password", "nobody", "--password-stdin"), PASSWORD, "no user named"),
    ):
        code, out = users(*args, stdin=stdin)
        assert code == 2 and words in out and "Traceback" not in out, (args, out)
    with pytest.raises(SystemExit) as refused:
        cli.main(["users", "add", "bo", "--password", PASSWORD])
    assert refused.value.code == 2
    capsys.readouterr()

    code, out = users("reset-password", "ada", "--password-stdin", stdin="new-" + PASSWORD)
    assert code == 0 and "sessions ended" in out
    assert ada.get(STUDIES).status_code == 401
    _add_user(client, admin, "bo", "experimenter")
    bo = _log_in(client, "bo")
    assert users("disable", "bo")[0] == 0
    assert bo.get(STUDIES).status_code == 401
    assert users("enable", "bo")[0] == 0
    _log_in(client, "bo")
    assert ("command line", "user_disabled") in _audit(client, admin)


def test_the_database_keeps_names_unique_in_any_case_and_the_audit_trail_append_only(
    client: TestClient, admin: dict[str, str]
) -> None:
    """What the service's own checks promise, the database holds too (migration 0010): two
    names that differ only in case, written past the service's check (two made at the same
    moment), are refused; a line of the audit trail cannot be changed or deleted."""
    from sqlalchemy import delete, update
    from sqlalchemy.exc import DBAPIError, IntegrityError

    from app.models import AuditEntry, User

    _add_user(client, admin, "Grace", "experimenter")
    sessions = client.app.state.sessions  # type: ignore[attr-defined]
    with sessions() as session:
        session.add(User(name="grace", password_hash="x", role="viewer"))
        with pytest.raises(IntegrityError):
            session.commit()
    with sessions() as session:
        line = session.query(AuditEntry).filter_by(action="user_created").one()
        for change in (
            update(AuditEntry).where(AuditEntry.id == line.id).values(actor="someone else"),
            delete(AuditEntry).where(AuditEntry.id == line.id),
        ):
            with pytest.raises(DBAPIError, match="the audit trail is append-only"):
                session.execute(change)
            session.rollback()
        assert session.get(AuditEntry, line.id).actor == "admin token"
