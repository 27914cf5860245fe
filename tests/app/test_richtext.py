"""A study's own consent and instruction texts: Markdown rendered through the sanitiser,
hostile input made harmless, and the pages that show them (defaults where a study has none)."""

from __future__ import annotations

from html.parser import HTMLParser

import pytest
from fastapi.testclient import TestClient
from study_helpers import create_study, enter

from app.models import Study
from app.services.text.rich import ALLOWED_TAGS, render_inline, render_markdown, study_texts

HOSTILE = [
    "<script>alert(1)</script>",
    "<SCRIPT SRC=//evil.example/x.js></SCRIPT>",
    '<img src="x" onerror="alert(1)">',
    '<a href="https://ok.example" onclick="alert(1)">raw link</a>',
    "<iframe src=https://evil.example></iframe><form action=/admin><input></form>",
    "<style>body { display: none }</style>",
    "<svg onload=alert(1)>",
    "[a](javascript:alert(1))",
    "[a](JaVaScRiPt:alert(1))",
    "[a](java\tscript:alert(1))",
    "[a](&#106;avascript:alert(1))",
    "[a](%6Aavascript:alert(1))",
    "[a](vbscript:msgbox(1))",
    "[a](data:text/html;base64,PHNjcmlwdD5hbGVydCgxKTwvc2NyaXB0Pg==)",
    "[a][ref]\n\n[ref]: javascript:alert(1)",
    "<javascript:alert(1)>",
    '[a](https://ok.example "t\\" onmouseover=\\"alert(1)")',
    "![pic](https://tracker.example/pixel.png)",
    "[relative](/admin/studies) [scheme-relative](//evil.example/x)",
    "<!-- a comment --><p style='color:red'>styled</p>",
]


class Elements(HTMLParser):
    """Every (tag, attributes) of an HTML fragment."""

    def __init__(self) -> None:
        super().__init__()
        self.found: list[tuple[str, dict[str, str | None]]] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.found.append((tag, dict(attrs)))


def elements(html: str) -> list[tuple[str, dict[str, str | None]]]:
    parser = Elements()
    parser.feed(html)
    return parser.found


@pytest.mark.parametrize("text", HOSTILE)
def test_hostile_markdown_keeps_only_formatting_and_safe_links(text: str) -> None:
    html = str(render_markdown(text))
    for tag, attrs in elements(html):
        assert tag in ALLOWED_TAGS, (tag, html)
        if tag == "a":
            assert set(attrs) <= {"href", "target", "rel"}, html
            assert attrs["rel"] == "noopener noreferrer" and attrs["target"] == "_blank"
            href = attrs.get("href")
            assert href is None or href.startswith(("https://", "http://", "mailto:")), html
        else:
            assert attrs == {}, html
    assert "<script" not in html.lower() and "<!--" not in html


def test_markdown_formats_and_headings_stay_below_the_pages_h1() -> None:
    html = str(
        render_markdown(
            "# Consent\n\n## Data\n\nWe keep **answers**, not *names*.\n\n"
            "- one\n- two\n\n[Lab](https://lab.example.org) or <ada@lab.example.org>"
        )
    )
    assert "<h1" not in html and "<h2>Consent</h2>" in html and "<h3>Data</h3>" in html
    assert "<strong>answers</strong>" in html and "<em>names</em>" in html
    assert "<li>one</li>" in html
    assert (
        '<a href="https://lab.example.org" target="_blank" rel="noopener noreferrer">Lab</a>'
        in html
    )
    assert 'href="mailto:ada@lab.example.org"' in html


def test_plain_text_is_escaped_and_empty_text_means_the_default() -> None:
    assert str(render_markdown("Fish & chips < 5 € > 2")) == (
        "<p>Fish &amp; chips &lt; 5 € &gt; 2</p>\n"
    )
    assert render_markdown(None) is None and render_markdown(" \n\t") is None
    assert str(render_inline("Dr  Ada\nExample")) == "Dr Ada Example"  # one line, no <p>
    assert render_inline("") is None
    assert study_texts({}) == dict.fromkeys(("consent", "instructions", "contact", "ethics"))
    assert study_texts({"consent_text": 7})["consent"] is None  # not text: ignored


def test_the_consent_page_shows_the_studys_texts(client: TestClient, admin: dict[str, str]) -> None:
    study = create_study(
        client,
        admin,
        consent_text="## Your data\n\nWe keep it **safe**. <script>alert(1)</script>",
        researcher_contact="Dr Ada Example <ada@lab.example.org>",
        ethics_approval="Board of Example University, EX-2026-17",
    )
    page = client.get(enter(client, study["slug"], participant="texts-1")).text
    assert "<h3>Your data</h3>" in page and "<strong>safe</strong>" in page
    assert "<script>alert" not in page and "&lt;script&gt;" in page
    assert "This is a research study" not in page  # the study's text replaces the default
    assert 'href="mailto:ada@lab.example.org"' in page and "EX-2026-17" in page
    assert page.count("<h1") == 1


def test_older_studies_without_the_settings_show_the_default_texts(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_study(client, admin, instructions_text="Pick fast.")
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        row = session.get(Study, study["id"])
        row.config = {
            k: v
            for k, v in row.config.items()
            if k not in ("consent_text", "instructions_text", "researcher_contact")
        }
        session.commit()
    page = enter(client, study["slug"], participant="texts-2")
    consent = client.get(page).text
    assert "This is a research study" in consent and 'id="study-details"' not in consent
    instructions = client.post(f"{page}/consent", data={"agree": "yes"}).text
    assert "A computer agent looked at a picture" in instructions
    assert "Pick fast." not in instructions


@pytest.mark.parametrize("checks", [0, 2])
def test_token_instructions_say_what_the_question_mark_is(
    client: TestClient, admin: dict[str, str], checks: int
) -> None:
    study = create_study(client, admin, attention_checks=checks, instructions_text="*Our* words.")
    page = enter(client, study["slug"], participant=f"rules-{checks}")
    instructions = client.post(f"{page}/consent", data={"agree": "yes"}).text
    assert "<em>Our</em> words." in instructions  # the study's own text ...
    assert "A computer agent looked" not in instructions
    said = "the <strong>?</strong> sits exactly on its point: pick that picture"
    assert (said in instructions) == bool(checks)  # ... and the service's rules, always
    assert ("is always a kind of picture that has no name" in instructions) == (not checks)
    preview = client.get(
        f"/s/{study['slug']}", params={"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE"}
    )
    assert "<em>Our</em> words." in preview.text and (said in preview.text) == bool(checks)


def test_page_texts_are_stored_without_control_characters(
    client: TestClient, admin: dict[str, str]
) -> None:
    body = {
        "name": "Texts",
        "kind": "caption",
        "completion_codes": "fixed",
        "completion_code": "T-1",
    }
    created = client.post(
        "/api/v1/studies",
        json={
            **body,
            "consent_text": "line one\r\nline\x00 two\x1b",
            "researcher_contact": "  \n ",
        },
        headers=admin,
    )
    assert created.status_code == 201, created.text
    config = created.json()["config"]
    assert config["consent_text"] == "line one\nline two"
    assert config["researcher_contact"] is None  # blank: the default (none shown)
