"""Small helpers the service tests share: create a study, walk a participant through it."""

from __future__ import annotations

import re
import threading
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from app.config import Settings
from app.services import start
from app.services.participation import runs

ADMIN_TOKEN = "test-admin-token-0123456789"
TRIAL_FORM = re.compile(r'action="(/p/[^"]+/trial/[^"]+)"')
CHOICE = re.compile(r'name="choice" value="([^"]+)"')


def create_study(client: TestClient, admin: dict[str, str], **spec: object) -> dict:
    body = {
        "name": "Token study",
        "kind": "token",
        "trials_per_participant": 4,
        "completion_code": "CODE-1234",
        "conditions": [{"name": "BERT", "baseline": True}],
    }
    body.update(spec)
    response = client.post("/api/v1/studies", json=body, headers=admin)
    assert response.status_code == 201, response.text
    return response.json()


def enter(client: TestClient, slug: str, **params: str) -> str:
    """Open the entry link; returns the participant page path it redirects to."""
    response = client.get(f"/s/{slug}", params=params, follow_redirects=False)
    assert response.status_code == 303, response.text
    return response.headers["location"]


def consent_and_start(client: TestClient, page: str) -> None:
    assert client.post(f"{page}/consent", data={"agree": "yes"}).status_code == 200
    assert client.post(f"{page}/start").status_code == 200


def answer_token_trial(client: TestClient, page: str, pick: int = 0) -> str:
    """Answer the current trial by picking image ``pick``; returns that page's HTML."""
    html = client.get(page).text
    action = TRIAL_FORM.search(html)
    assert action, html
    keys = CHOICE.findall(html)
    assert len(keys) == 2
    response = client.post(action.group(1), data={"choice": keys[pick]})
    assert response.status_code == 200, response.text
    return html


def answer_caption_trial(client: TestClient, page: str, labels: list[str]) -> str:
    html = client.get(page).text
    action = TRIAL_FORM.search(html)
    assert action, html
    check = re.search(r"type the word <strong>(\w+)</strong>", html)
    if check:
        labels = [check.group(1), *labels[1:]]
    form = {f"label_{i + 1}": v for i, v in enumerate(labels)}
    response = client.post(action.group(1), data=form)
    assert response.status_code == 200, response.text
    return html


def start_at_once(engine: Any, res: Any, pages: list[str]) -> None:
    """Start these consented participants at the same moment, each in a thread with its own
    session (as two workers would); fails with whatever a start raised."""
    barrier = threading.Barrier(len(pages))
    errors: list[BaseException] = []

    def start_one(page: str) -> None:
        with Session(engine) as session:
            run = runs.by_token(session, page.rsplit("/", 1)[1])
            barrier.wait()
            try:
                start.start(session, run, res)
            except BaseException as exc:  # reported below, not lost in the thread
                errors.append(exc)

    threads = [threading.Thread(target=start_one, args=(page,)) for page in pages]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors, errors


def use_database(monkeypatch: pytest.MonkeyPatch, settings: Settings) -> None:
    """Point the ``protocomm`` commands run in this test at the test service's database,
    pictures and models."""
    monkeypatch.setenv("PROTOCOMM_DATABASE_URL", settings.resolved_database_url)
    monkeypatch.setenv("PROTOCOMM_DATA_DIR", str(settings.data_dir))
    monkeypatch.setenv("PROTOCOMM_MODELS_DIR", str(settings.models_dir))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
