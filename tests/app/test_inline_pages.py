"""Form posts from static/study.js (header ``X-Next-Page: inline``) are answered with the
next page itself, one request per answer; plain form posts still redirect."""

from __future__ import annotations

import csv
import io

from fastapi.testclient import TestClient
from study_helpers import CHOICE, TRIAL_FORM, create_study, enter

INLINE = {"X-Next-Page": "inline"}


def post(client: TestClient, url: str, data: dict[str, str], inline: bool = True):  # type: ignore[no-untyped-def]
    return client.post(url, data=data, headers=INLINE if inline else {}, follow_redirects=False)


def test_each_inline_post_returns_the_page_a_reload_would_show(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_study(client, admin, trials_per_participant=3, attention_checks=1)
    page = enter(client, study["slug"], participant="inline-1")
    instructions = post(client, f"{page}/consent", {"agree": "yes"})
    assert instructions.status_code == 200 and 'id="start"' in instructions.text
    shown = post(client, f"{page}/start", {})
    for number in range(1, 5):
        assert shown.status_code == 200 and f"Question {number} of 4" in shown.text
        assert shown.text == client.get(page).text  # the same page, not a different one
        action = TRIAL_FORM.search(shown.text).group(1)  # type: ignore[union-attr]
        answer = {"choice": CHOICE.findall(shown.text)[0]}
        shown = post(client, action, answer)
        assert post(client, action, answer).text == shown.text  # a double click: same page
    assert shown.status_code == 200 and "CODE-1234" in shown.text
    export = client.get(f"/api/v1/studies/{study['id']}/export/responses.csv", headers=admin)
    assert len(list(csv.DictReader(io.StringIO(export.text)))) == 4


def test_plain_form_posts_still_redirect(client: TestClient, admin: dict[str, str]) -> None:
    study = create_study(client, admin)
    page = enter(client, study["slug"], participant="plain-1")
    for url, body in ((f"{page}/consent", {"agree": "yes"}), (f"{page}/start", {})):
        response = post(client, url, body, inline=False)
        assert response.status_code == 303 and response.headers["location"] == page
    html = client.get(page).text
    action = TRIAL_FORM.search(html).group(1)  # type: ignore[union-attr]
    response = post(client, action, {"choice": CHOICE.findall(html)[1]}, inline=False)
    assert response.status_code == 303 and "Question 2 of 4" in client.get(page).text


def test_an_inline_caption_with_an_empty_label_comes_back_with_the_error(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_study(client, admin, kind="caption", conditions=[], trials_per_participant=2)
    page = enter(client, study["slug"], participant="inline-2")
    post(client, f"{page}/consent", {"agree": "yes"})
    shown = post(client, f"{page}/start", {})
    action = TRIAL_FORM.search(shown.text).group(1)  # type: ignore[union-attr]
    refused = post(client, action, {"label_1": "cat", "label_2": "  ", "label_3": "grey"})
    assert refused.status_code == 422 and "label 2 is empty" in refused.text
    assert "Picture 1 of" in refused.text  # the same trial, to correct
