"""The Python client (clients/python, ``protocomm_client``) against a live server on SQLite.

The server is the real app under uvicorn with the real connection limits, so a 503 is the
service's own (one connection too many), and every refusal carries its own sentence.
"""

from __future__ import annotations

import contextlib
import re
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import protocomm_client as pc
import pytest
from live_server import free_port, serve_in_thread
from service_fixtures import make_settings
from study_helpers import ADMIN_TOKEN, answer_token_trial, consent_and_start, enter

from app.connection_limits import ConnectionLimits
from app.main import create_app

PAIR = ["test-00024", "test-00072"]  # a cat, a truck
REPO = Path(__file__).resolve().parents[2]


@dataclass
class Live:
    url: str
    port: int


@contextlib.contextmanager
def _serve(app: object, limits: ConnectionLimits) -> Iterator[Live]:
    """The app under uvicorn, as `protocomm serve` runs it (its HTTP protocol and limits)."""
    with serve_in_thread(app, **limits.uvicorn_kwargs()) as url:
        yield Live(url, int(url.rsplit(":", 1)[1]))


def _live(installed, tmp_path, embedder, **overrides: object) -> contextlib.AbstractContextManager:
    settings = make_settings(installed, f"sqlite:///{tmp_path / 'client.db'}", **overrides)
    app = create_app(settings)
    app.state.resources._embedder = embedder
    return _serve(app, ConnectionLimits.from_settings(settings))


@pytest.fixture
def live(
    installed: tuple[Path, Path], tmp_path: Path, embedder: object, teams: dict[str, str]
) -> Iterator[Live]:
    with _live(installed, tmp_path, embedder) as server:
        yield server


@pytest.fixture
def narrow(
    installed: tuple[Path, Path], tmp_path: Path, embedder: object, teams: dict[str, str]
) -> Iterator[Live]:
    """A live server that serves one connection at a time (a request on the next gets 503)."""
    with _live(installed, tmp_path, embedder, max_connections=1) as server:
        yield server


def test_every_public_call_against_a_live_server(live: Live, teams: dict[str, str]) -> None:
    with pc.Client(live.url) as client:
        assert client.health()["status"] in ("ok", "degraded")
        listed = {t.id: t for t in client.teams()}
        assert listed[teams["human"]].comm_dim == 2
        cats = client.images("cat", limit=3)
        assert [i.class_name for i in cats] == ["cat"] * 3
        assert cats[0].url.endswith(f"/images/{cats[0].id}.png")
        assert client.image_png(cats[0].id).startswith(b"\x89PNG")
        one = client.predict("a cat", PAIR)
        assert one.choice in PAIR and len(one.probabilities) == 2 and len(one.token) == 3
        items = [("a cat", PAIR), ("a truck", PAIR, teams["zero-shot"])] * 3
        client.batch_size = 4  # two requests
        batch = client.predict_batch(items)
        assert [p.team for p in batch[:2]] == [one.team, teams["zero-shot"]]
        assert batch[0] == one
        chosen = client.choose("a truck", [*PAIR, "test-00040"], team=teams["zero-shot"])
        assert len(chosen.probabilities) == 3
        tokens = client.embed(["a cat", "a truck"])
        assert len(tokens.tokens) == 2 and tokens.pca_version
        drawn = client.speaker_map(teams["human"], PAIR, target=0)
        assert drawn.svg.startswith("<svg") and "cat" not in drawn.labeled


def _participants(url: str, slug: str, workers: tuple[str, ...], trials: int) -> None:
    """Real participants through the study's pages, one after the other."""
    with httpx.Client(base_url=url, follow_redirects=True) as browser:
        for worker in workers:
            page = enter(browser, slug, participant=worker)
            consent_and_start(browser, page)
            for _ in range(trials):
                answer_token_trial(browser, page)


def test_a_study_from_creation_to_its_responses_and_analysis(
    live: Live, teams: dict[str, str]
) -> None:
    admin = pc.Client(live.url, key=ADMIN_TOKEN)
    study = admin.create_study(
        name="Client study",
        kind="token",
        trials_per_participant=4,
        attention_checks=0,
        conditions=[{"name": "BERT", "baseline": True}, {"name": "T", "team": teams["human"]}],
    )
    assert study.kind == "token" and [c.name for c in study.conditions] == ["BERT", "T"]
    assert study.created_at.tzinfo is not None
    assert admin.study(study.id) == study
    assert [s.id for s in admin.studies()] == [study.id]
    assert admin.edit_study(study.id, trials_per_participant=2).trials_per_participant == 2
    _participants(live.url, study.slug, ("w1", "w2"), trials=2)
    counts = admin.counts(study.id)
    assert (counts.participants, counts.completed) == (2, 2)
    assert sum(g.responses for g in counts.groups.values()) == 4
    text = admin.export_csv(study.id)
    assert "worker_id" in text.splitlines()[0].split(",")
    rows = pc.Client(live.url, key=ADMIN_TOKEN).responses(study.id)  # the README's two lines
    assert len(rows) == 4 and {r["worker_id"] for r in rows} == {"w1", "w2"}
    assert rows == admin.export_rows(study.id, "responses")
    result = admin.analysis(study.id, baseline="BERT", time_filter=False)
    assert sum(g["samples"] for g in result["groups"].values()) == 4
    assert set(result["groups"]) <= {"BERT", "T"}
    assert result["participant_flow"][-1]["analysed"] == 2
    # One participant per group: too few for power (the client passes the API's sentence).
    with pytest.raises(pc.InvalidRequest, match="power needs a pilot of 2 or more"):
        admin.power(study.id, 0.2, reps=50)
    captions = admin.create_study(name="Captions", kind="caption", trials_per_participant=2)
    with pytest.raises(pc.InvalidRequest, match="this study has no captions to evaluate with yet"):
        admin.evaluate(captions.id, teams["zero-shot"], trials=10)
    assert admin.export_rows(captions.id, "caption-texts") == []
    assert admin.set_status(study.id, "closed").status == "closed"
    with pytest.raises(pc.Conflict, match="participants have started this study"):
        admin.edit_study(study.id, trials_per_participant=3)


def held_connection(server: Live) -> socket.socket:
    """A connection the server has counted: once it is open, a fresh request gets the 503
    (polled rather than slept for, so a loaded machine cannot make the test flaky)."""
    held = socket.create_connection(("127.0.0.1", server.port))
    for _ in range(200):
        if httpx.get(f"{server.url}/api/v1/teams").status_code == 503:
            return held
        time.sleep(0.05)
    held.close()
    raise AssertionError("the server never counted the held connection")


def test_a_503_is_retried_after_the_retry_after_the_service_sends(narrow: Live) -> None:
    """The server takes one connection; a held one makes the client's first try 503 (Retry-
    After: 1); the client waits that second, by when the held one is gone, and succeeds."""
    held = held_connection(narrow)
    threading.Timer(0.5, held.close).start()
    waits: list[float] = []

    def sleep(seconds: float) -> None:
        waits.append(seconds)
        time.sleep(seconds)

    with pc.Client(narrow.url, sleep=sleep) as client:
        assert client.teams()
        assert client.attempts == 2
    assert waits == [1.0]


def test_a_503_that_lasts_raises_with_the_services_message(narrow: Live) -> None:
    held = held_connection(narrow)
    try:
        with pc.Client(narrow.url, retries=2, max_wait_s=0.05) as client:
            with pytest.raises(pc.ServiceUnavailable) as refused:
                client.teams()
            assert client.attempts == 3
    finally:
        held.close()
    assert refused.value.status == 503
    assert refused.value.retry_after == 1.0
    assert refused.value.detail == "the server has more than 1 open connections; retry in 1 s"


def test_a_422_carries_the_services_sentence(live: Live) -> None:
    with pc.Client(live.url) as client:
        with pytest.raises(pc.InvalidRequest) as refused:
            client.predict("   ", PAIR)
        assert client.attempts == 1  # a 4xx is never sent again
        exc = refused.value
        assert exc.status == 422
        assert exc.detail == "caption is empty: send a short description of the target image"
        assert str(exc) == f"{exc.detail} (HTTP 422 from POST /api/v1/listener/predict)"
        with pytest.raises(pc.InvalidRequest) as invalid:
            client.predict("a cat", PAIR[:1])
        assert invalid.value.errors[0]["loc"] == ["body", "image_ids"]
        assert "image_ids" in invalid.value.detail


def test_other_4xx_raise_their_own_classes(live: Live) -> None:
    with pc.Client(live.url) as anonymous:
        with pytest.raises(pc.Unauthorized, match="admin login required"):
            anonymous.studies()
        with pytest.raises(pc.NotFound, match="unknown class 'cats'"):
            anonymous.images("cats")
        with pytest.raises(pc.ClientError):
            anonymous.predict("a cat", PAIR, team="teams/none")
    with pc.Client(live.url, key=ADMIN_TOKEN) as admin, pytest.raises(pc.NotFound):
        admin.study(999)


def test_an_unreachable_service_raises_after_the_retries() -> None:
    waits: list[float] = []
    client = pc.Client(f"http://127.0.0.1:{free_port()}", retries=3, sleep=waits.append)
    with client, pytest.raises(pc.Unreachable, match="cannot connect"):
        client.health()
    assert waits == [0.5, 1.0, 2.0]


def test_keys_and_browser_keys_through_the_client(
    installed: tuple[Path, Path], tmp_path: Path, embedder: object, teams: dict[str, str]
) -> None:
    lab = "http://lab.example.org"
    with (
        _live(installed, tmp_path, embedder, api_access="keys", cors_origins=[lab]) as server,
        pc.Client(server.url, key=ADMIN_TOKEN) as admin,
    ):
        made = admin.create_api_key("script")
        browser = admin.create_api_key("jsPsych", origins=[lab])
        assert made.key and browser.origins == [lab]
        assert {k.id: k.origins for k in admin.api_keys()} == {made.id: None, browser.id: [lab]}
        assert pc.Client(server.url, key=made.key).predict("a cat", PAIR).choice in PAIR
        with pytest.raises(pc.Forbidden, match="works only from pages of http://lab.example.org"):
            pc.Client(server.url, key=browser.key).predict("a cat", PAIR)
        with pytest.raises(pc.Unauthorized, match="this API needs a key"):
            pc.Client(server.url).predict("a cat", PAIR)
        admin.revoke_api_key(made.id)
        with pytest.raises(pc.Unauthorized, match="not valid"):
            pc.Client(server.url, key=made.key).predict("a cat", PAIR)


def test_the_readme_notebook_runs_against_a_live_server(
    live: Live,
    teams: dict[str, str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """README's "The Python client": its two lines and its notebook, as printed there."""
    admin = pc.Client(live.url, key=ADMIN_TOKEN)
    study = admin.create_study(
        name="Human study",
        kind="token",
        trials_per_participant=4,
        attention_checks=1,
        conditions=[{"name": "BERT", "baseline": True}, {"name": "T", "team": teams["human"]}],
    )
    _participants(live.url, study.slug, ("w1", "w2", "w3"), trials=5)
    readme = (REPO / "README.md").read_text()
    section = readme.split("### The Python client", 1)[1]
    two_lines, notebook = re.findall(r"```python\n(.*?)```", section, re.S)[:2]
    monkeypatch.chdir(tmp_path)
    namespace = {"ADMIN_TOKEN": ADMIN_TOKEN}
    exec(
        two_lines.replace("https://study.example.org", live.url).replace("(3)", f"({study.id})"),
        namespace,
    )  # noqa: S102
    assert len(namespace["rows"]) == 15
    exec(notebook.replace("https://study.example.org", live.url), namespace)  # noqa: S102
    printed = capsys.readouterr().out
    assert re.search(r"^BERT +\d+\.\d% of \d+$", printed, re.M), printed
    assert "422 caption is empty" in printed
    assert (tmp_path / "responses.csv").read_text() == admin.export_csv(study.id)
