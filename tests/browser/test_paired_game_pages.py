"""Games between people in real Chromium browsers, each its own participant (own profile,
own cookies): two wait in the lobby, are paired and play a whole game live, one on a
desktop and one on a phone; one closes their tab mid-game and the other is told, then
plays the fallback team; a lobby nobody else comes to releases with a code; a pair with
JavaScript switched off completes by the pages' own refreshing; a browser whose WebSockets
cannot open plays on the event stream; a socket that drops opens again and misses nothing.

Nobody reloads a page by hand here: the pages follow their live links (static/study.js: a
WebSocket, else the event stream) or, without JavaScript, refresh themselves (<noscript>
meta refresh). Every key page is screenshotted into test-artifacts/browser/.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from conftest import click
from game_fixtures import LISTENS_AND_SPEAKS, GameServer
from selenium.common.exceptions import TimeoutException, WebDriverException
from selenium.webdriver.common.by import By
from selenium.webdriver.remote.webdriver import WebDriver
from selenium.webdriver.remote.webelement import WebElement
from selenium.webdriver.support import expected_conditions as seen
from selenium.webdriver.support.ui import WebDriverWait
from sqlalchemy import select
from test_game_pages import PHONE, marked_label, new_game, play
from test_participant_runs import fits_phone

from app.models import GameEvent, Participant, Round
from app.routes.live import HEARTBEAT_S

pytestmark = pytest.mark.browser

DESKTOP = (1280, 1000)
PEOPLE = {"name": "people", "partner": "human", "fallback": LISTENS_AND_SPEAKS}
Shot = Callable[[WebDriver, str], Path]


def people_game(server: GameServer, admin: dict[str, str], **spec: object) -> dict:
    """A game study of one ``partner: human`` group (alternating roles, both in 4 rounds)."""
    body: dict[str, object] = {
        "roles": "alternate",
        "block_rounds": 2,
        "trials_per_participant": 4,
        "candidates": 3,
        "conditions": [PEOPLE],
    }
    body.update(spec)
    return new_game(server, admin, **body)


def shows(driver: WebDriver, css: str, timeout: float = 20) -> WebElement:
    """Wait until ``css`` is on the page and visible (the page moved on by itself)."""
    wait = WebDriverWait(driver, timeout, ignored_exceptions=(WebDriverException,))
    try:
        return wait.until(seen.visibility_of_element_located((By.CSS_SELECTOR, css)))
    except TimeoutException:
        main = driver.find_element(By.TAG_NAME, "main").text
        raise AssertionError(f"{css} did not show in {timeout} s; the page says: {main}") from None


def screen_name(driver: WebDriver) -> str:
    return "phone" if getattr(driver, "screen", None) else "desktop"


def heading(driver: WebDriver) -> str:
    """The page's heading; read again if the page was replaced meanwhile (both seats'
    ``paired`` events may arrive apart, and the page follows each; a page without scripts
    refreshes itself)."""
    for _ in range(5):
        try:
            return str(driver.find_element(By.TAG_NAME, "h1").text)
        except WebDriverException:  # stale, or a node of the document just replaced
            time.sleep(0.2)
    raise AssertionError("the page kept changing under its heading")


SENT, READING = "Message sent", "Your partner is reading your message"
"""The speaker's waiting page, before and after the listener's page shows the message."""


def reads(speaker: WebDriver, timeout: float = 20) -> None:
    """Wait until the speaker's page says the partner is reading (it moved on by itself)."""
    wait = WebDriverWait(speaker, timeout, ignored_exceptions=(WebDriverException,))
    wait.until(lambda d: heading(d) == READING)


def count_new_streams(driver: WebDriver) -> None:
    """From now on, count the live links the page's script opens (window.newStreams): its
    sockets and event streams (window.liveLinks: those)."""
    driver.execute_script(
        """window.newStreams = 0;
        window.liveLinks = [];
        for (const name of ["WebSocket", "EventSource"]) {
          const Real = window[name];
          window[name] = Object.assign(function (...args) {
            window.newStreams += 1;
            const link = new Real(...args);
            window.liveLinks.push(link);
            return link;
          }, {
            CLOSED: Real.CLOSED, OPEN: Real.OPEN, CONNECTING: Real.CONNECTING,
            prototype: Real.prototype,  // what count_requests counts on
          });
        }"""
    )


def count_requests(driver: WebDriver) -> None:
    """From now on, count the pages the page's script asks for (window.requests): over
    HTTP, and over its live socket (window.socketAsks: those)."""
    driver.execute_script(
        """window.requests = 0;
        window.socketAsks = 0;
        if (!window.countsRequests) {
          const real = window.fetch;
          window.fetch = (...args) => { window.requests += 1; return real(...args); };
          const send = WebSocket.prototype.send;
          WebSocket.prototype.send = function (...args) {
            window.requests += 1;
            window.socketAsks += 1;
            return send.apply(this, args);
          };
          window.countsRequests = true;
        }"""
    )


def enter(driver: WebDriver, server: GameServer, study: dict, worker: str) -> None:
    """Open the study's link, consent and start (a person's game begins in the lobby)."""
    driver.get(f"{server.url}/s/{study['slug']}?participant={worker}")
    click(driver, "#agree")
    click(driver, "#start")


def speaker_first(a: WebDriver, b: WebDriver, number: int, total: int) -> tuple[WebDriver, ...]:
    """Both on round ``number``'s page: (whoever describes, whoever picks)."""
    for driver in (a, b):
        WebDriverWait(driver, 20, ignored_exceptions=(WebDriverException,)).until(
            lambda d: f"Round {number} of {total}" in d.find_element(By.ID, "progress").text
        )
    return (a, b) if a.find_elements(By.ID, "message-form") else (b, a)


def live_round(
    server: GameServer,
    a: WebDriver,
    b: WebDriver,
    number: int,
    total: int,
    shot_of: Shot,
    no_socket: tuple[WebDriver, ...] = (),
) -> tuple[WebDriver, WebDriver]:
    """One round between the two browsers: the speaker writes the marked picture's label
    word, the listener sees it arrive (same document, no reload) and picks the first
    picture; the speaker's waiting page moves to the feedback by itself. Returns (speaker,
    listener), both on their feedback pages. In the first round the two wait a heartbeat
    once the message is read: the events each stream sends then (the mover's own, at its
    next look) must not cost a page a second request (over the page's socket; over HTTP for
    the browsers in ``no_socket``, where none opens)."""
    speaker, listener = speaker_first(a, b, number, total)
    for driver in (speaker, listener):
        count_requests(driver)
    tag = {id(driver): screen_name(driver) for driver in (a, b)}
    assert heading(listener) == "Your partner is writing a message"
    assert not listener.find_elements(By.CSS_SELECTOR, ".pick")  # nothing to pick yet
    listener.execute_script("window.sameDocument = true")
    speaker.execute_script("window.sameDocument = true")
    label = marked_label(speaker, server)
    speaker.find_element(By.ID, "message").send_keys(label)
    click(speaker, "#send")
    assert heading(speaker) in (SENT, READING)  # READING once the listener's page shows it
    assert label in speaker.find_element(By.ID, "sent").text
    message = shows(listener, "#partner-message")
    assert label in message.text
    reads(speaker)  # told live that the partner has the message on screen
    if number == 1:
        time.sleep(HEARTBEAT_S + 1)
        # The message posted (its answer the waiting page); the message's page fetched;
        # both over the live socket where one opened.
        assert [d.execute_script("return window.requests") for d in (speaker, listener)] == [1, 1]
        over_socket = [int(d not in no_socket) for d in (speaker, listener)]
        assert [d.execute_script("return window.socketAsks") for d in (speaker, listener)] == (
            over_socket
        )
    shot_of(speaker, f"speaker-waits-{number}-{tag[id(speaker)]}")
    assert heading(listener) == "Which picture does your partner mean?"
    assert listener.execute_script("return window.sameDocument === true")  # no reload
    assert listener.switch_to.active_element.tag_name == "h1"  # focus follows the page
    shot_of(listener, f"listener-reads-{number}-{tag[id(listener)]}")
    click(listener, "#pick-1")
    for driver in (listener, speaker):
        assert shows(driver, "#result").text in ("Right!", "Not this time")
        assert "Your score" in driver.find_element(By.ID, "score").text
    assert speaker.execute_script("return window.sameDocument === true")
    assert "Your partner picked" in speaker.find_element(By.ID, "outcome").text
    assert label in listener.find_element(By.ID, "said").text
    for driver in (speaker, listener):
        assert fits_phone(driver)
        shot_of(driver, f"feedback-{number}-{tag[id(driver)]}")
    return speaker, listener


@pytest.mark.slow
def test_two_browsers_pair_in_the_lobby_and_play_a_whole_game_live(
    game_server,
    more_browsers,
    shot_of,
    admin,
) -> None:
    study = people_game(game_server, admin, completion_code="PAIRED-1")
    desktop, phone = more_browsers(size=DESKTOP), more_browsers(size=PHONE)
    enter(desktop, game_server, study, "P-desktop")
    assert heading(desktop) == "Waiting for a partner"
    countdown = desktop.find_element(By.ID, "countdown")
    first = int(countdown.text)
    assert 0 < first <= 120
    assert "paid" not in desktop.find_element(By.ID, "countdown-line").text  # no waiting pay
    WebDriverWait(desktop, 5).until(lambda d: int(countdown.text) < first)  # it counts down
    shot_of(desktop, "lobby-desktop")
    desktop.execute_script("window.sameDocument = true")
    count_new_streams(desktop)
    enter(phone, game_server, study, "P-phone")  # a partner: both begin round 1
    count_new_streams(phone)
    speaker, _ = speaker_first(desktop, phone, 1, 4)
    assert desktop.execute_script("return window.sameDocument === true")  # the lobby moved on
    for number in range(1, 5):
        speaker, listener = live_round(game_server, desktop, phone, number, 4, shot_of)
        for driver in (speaker, listener):
            click(driver, "#next")
        # The whole game in one document and on one event stream: Next shows the next
        # round in place, and no page opened a stream of its own.
        for driver in (desktop, phone):
            assert driver.execute_script("return window.sameDocument === true")
            assert driver.execute_script("return window.newStreams") == 0
    for driver, tag in ((desktop, "desktop"), (phone, "phone")):
        assert shows(driver, "#completion-code").text == "PAIRED-1"
        assert fits_phone(driver)
        shot_of(driver, f"done-{tag}")
    with game_server.app.state.sessions() as session:
        rounds = list(session.scalars(select(Round)))
        assert len(rounds) == 8 and {r.partner_source for r in rounds} == {"human"}
        roles = {
            p.id: [r.role for r in rounds if r.participant_id == p.id]
            for p in session.scalars(select(Participant))
        }
        assert sorted(map(tuple, roles.values())) == [
            ("listener", "listener", "speaker", "speaker"),
            ("speaker", "speaker", "listener", "listener"),
        ]


def record_sockets(driver: WebDriver) -> None:
    """Keep every WebSocket the browser's pages open in window.sockets, from before any page
    script runs."""
    source = """const Real = window.WebSocket;
      window.sockets = [];
      window.WebSocket = class extends Real {
        constructor(...args) {
          super(...args);
          window.sockets.push(this);
        }
      };"""
    driver.execute_cdp_cmd("Page.addScriptToEvaluateOnNewDocument", {"source": source})


@pytest.mark.slow
def test_a_dropped_socket_opens_again_and_misses_nothing(
    game_server,
    more_browsers,
    admin,
) -> None:
    """The listener's socket drops (a network hiccup) just before the message is sent: the
    page opens a new one a second later, from the last event it received, and the message
    sent meanwhile still shows; the round plays on."""
    study = people_game(game_server, admin)
    a, b = more_browsers(size=DESKTOP), more_browsers(size=PHONE)
    for driver in (a, b):
        record_sockets(driver)
    enter(a, game_server, study, "P-a")
    enter(b, game_server, study, "P-b")
    speaker, listener = speaker_first(a, b, 1, 4)
    listener.execute_script("window.sameDocument = true")
    assert listener.execute_script("return window.sockets.length") == 1
    listener.execute_script("window.sockets[0].close(4000, 'a hiccup')")  # not 1000: not done
    speaker.find_element(By.ID, "message").send_keys("the first one")
    click(speaker, "#send")
    assert "the first one" in shows(listener, "#partner-message").text
    assert listener.execute_script("return window.sockets.length") == 2  # opened once more
    assert listener.execute_script("return window.sameDocument === true")
    reads(speaker)
    click(listener, "#pick-1")
    for driver in (listener, speaker):
        assert shows(driver, "#result").text in ("Right!", "Not this time")


def both_finish(server: GameServer, drivers: tuple[WebDriver, ...], code: str, rounds: int) -> None:
    """Both browsers show the completion code, and the database has every round of the
    game, each against a person."""
    for driver in drivers:
        assert shows(driver, "#completion-code").text == code
    with server.app.state.sessions() as session:
        played = list(session.scalars(select(Round)))
        assert len(played) == rounds and {r.partner_source for r in played} == {"human"}


def block_sockets(driver: WebDriver) -> None:
    """Make every WebSocket the browser's pages open fail, as behind a proxy without them:
    each goes to a port nobody listens on (9, discard) before any page script runs."""
    source = """const Real = window.WebSocket;
      window.WebSocket = class extends Real {
        constructor(url, ...rest) {
          const nowhere = new URL(url);
          nowhere.port = "9";
          super(nowhere.href, ...rest);
        }
      };"""
    driver.execute_cdp_cmd("Page.addScriptToEvaluateOnNewDocument", {"source": source})


@pytest.mark.slow
def test_where_no_socket_opens_a_page_follows_the_event_stream(
    game_server,
    more_browsers,
    shot_of,
    admin,
) -> None:
    """A browser whose WebSockets cannot open (a proxy, a policy) plays the same game on the
    event stream, asking for its pages over HTTP, beside a partner on a socket."""
    study = people_game(game_server, admin, completion_code="NO-SOCKET")
    blocked, partner = more_browsers(size=DESKTOP), more_browsers(size=PHONE)
    block_sockets(blocked)
    enter(blocked, game_server, study, "P-blocked")
    enter(partner, game_server, study, "P-partner")
    for number in range(1, 5):
        for driver in live_round(game_server, blocked, partner, number, 4, shot_of, (blocked,)):
            click(driver, "#next")
    both_finish(game_server, (blocked, partner), "NO-SOCKET", rounds=8)


@pytest.mark.slow
def test_a_closed_tab_is_noticed_and_the_fallback_team_takes_over(
    game_server,
    more_browsers,
    shot_of,
    admin,
) -> None:
    study = people_game(game_server, admin, dropout_policy="takeover", grace_s=5)
    stays, leaves = more_browsers(size=PHONE), more_browsers(size=DESKTOP)
    enter(stays, game_server, study, "P-stays")
    enter(leaves, game_server, study, "P-leaves")
    for driver in live_round(game_server, stays, leaves, 1, 4, shot_of):
        click(driver, "#next")
    speaker_first(stays, leaves, 2, 4)
    leaves.quit()  # the tab closes mid-game: its event stream ends
    away = shows(stays, "#partner-away", timeout=15)
    assert "partner seems to be away" in away.text
    assert away.get_attribute("role") == "status"
    assert "partner seems to be away" in announced(stays)
    shot_of(stays, "partner-away")
    # After grace_s the fallback team plays the missing role: the page turns into its round.
    WebDriverWait(stays, 20, ignored_exceptions=(WebDriverException,)).until(
        lambda d: (
            "the agent" in d.find_element(By.ID, "question").text
            or d.find_elements(By.CSS_SELECTOR, "svg.space")
        )
    )
    assert not stays.find_elements(By.ID, "partner-away")
    assert "Your partner left the game" in stays.find_element(By.ID, "takeover").text
    assert "Your partner left the game" in announced(stays)
    shot_of(stays, "takeover")
    play(stays, game_server, functools.partial(shot_of, stays), 4, "phone", first=2)
    assert shows(stays, "#completion-code").text == "G-1"
    shot_of(stays, "done-after-takeover")
    with game_server.app.state.sessions() as session:
        sources = [r.partner_source for r in session.scalars(select(Round).order_by(Round.id))]
        assert sources[:2] == ["human", "human"] and sources[2:] == ["takeover"] * 3
        kinds = [e.kind for e in session.scalars(select(GameEvent).order_by(GameEvent.id))]
        assert kinds.index("away") < kinds.index("gone") < kinds.index("takeover")


def test_a_lobby_nobody_comes_to_releases_with_a_code(
    game_server,
    more_browsers,
    shot_of,
    admin,
) -> None:
    study = people_game(game_server, admin, max_wait_s=5, waiting_pay=0.25)
    browser = more_browsers(size=PHONE)
    shot = functools.partial(shot_of, browser)
    enter(browser, game_server, study, "P-alone")
    assert heading(browser) == "Waiting for a partner"
    assert "paid for your time" in browser.find_element(By.ID, "countdown-line").text
    assert fits_phone(browser)
    shot("lobby-phone")
    browser.execute_script("window.sameDocument = true")
    assert shows(browser, "#completion-code", timeout=15).text == "G-1"
    assert browser.execute_script("return window.sameDocument === true")
    assert "Nobody arrived" in browser.find_element(By.ID, "outcome").text
    shot("released")
    with game_server.app.state.sessions() as session:
        alone = session.scalars(select(Participant)).one()
        assert alone.outcome == "released" and alone.wait_s is not None and alone.wait_s >= 5


def announced(driver: WebDriver) -> str:
    """What the page's live region says (static/study.js writes it after a short pause)."""
    region = driver.find_element(By.ID, "announce")
    WebDriverWait(driver, 5).until(lambda d: (region.get_attribute("textContent") or "").strip())
    return str(region.get_attribute("textContent"))


def moves_on(driver: WebDriver, css: str) -> None:
    """Click ``css`` once it shows and wait for the next document (pages without
    JavaScript refresh themselves, so the control may take a refresh to appear)."""
    shows(driver, css)
    click(driver, css, timeout=20)


@pytest.mark.slow
def test_without_javascript_a_pair_completes_by_refreshing(
    game_server,
    more_browsers,
    shot_of,
    admin,
) -> None:
    study = people_game(game_server, admin, block_rounds=1, trials_per_participant=2)
    a = more_browsers(size=DESKTOP, javascript=False)
    b = more_browsers(size=PHONE, javascript=False)
    for driver, worker in ((a, "P-nojs-a"), (b, "P-nojs-b")):
        driver.get(f"{game_server.url}/s/{study['slug']}?participant={worker}")
        moves_on(driver, "#agree")
        moves_on(driver, "#start")
        if driver is a:  # the first waits in the lobby
            assert heading(a) == "Waiting for a partner"
            # Scripts are off: the <noscript> refresh is parsed as an element (else text).
            assert a.find_elements(By.CSS_SELECTOR, 'noscript > meta[http-equiv="refresh"]')
            shot_of(a, "lobby-nojs")
    for number in (1, 2):
        speaker, listener = speaker_first(a, b, number, 2)  # a's lobby refreshed itself
        label = marked_label(speaker, game_server)
        speaker.find_element(By.ID, "message").send_keys(label)
        moves_on(speaker, "#send")
        assert heading(speaker) in (SENT, READING)  # READING once the listener's page shows it
        assert label in shows(listener, "#partner-message", timeout=15).text
        shot_of(listener, f"listener-reads-nojs-{number}")
        # The pick form cannot refresh: its frame (scripts off: a real one) tells presence.
        listener.switch_to.frame(listener.find_element(By.ID, "presence-frame"))
        assert "Your partner is here" in shows(listener, "#presence").text
        listener.switch_to.default_content()
        moves_on(listener, "#pick-1")
        for driver in (listener, speaker):
            assert shows(driver, "#result", timeout=15).text in ("Right!", "Not this time")
        shot_of(speaker, f"speaker-feedback-nojs-{number}")
        for driver in (speaker, listener):
            moves_on(driver, "#next")
    both_finish(game_server, (a, b), "G-1", rounds=4)
