"""Games between people through HTTP, as browsers without JavaScript play them (each page
refreshes): the lobby pairs two participants of a human group while a third plays the
agent group, the pair plays every round live on the same balanced design, each in their
own screen order, and the rounds, the events and the partner sources are in the database.
The lobby's wait and a partner who leaves apply the study's policies; bad moves change
nothing and get a sentence."""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from game_fixtures import (  # noqa: F401 - game_client (client) and game_models are fixtures
    LISTENS_AND_SPEAKS,
    game_client,
    game_models,
)
from sqlalchemy import event, func, select, update
from study_helpers import ADMIN_TOKEN, CHOICE, TRIAL_FORM, enter
from test_game_study import create_game, describe, refusal, trial_of

from app.models import GameEvent, Pair, Participant, Round, Trial, utcnow
from app.routes import live
from app.services.game import pairs
from app.services.game.live import Announced, announcer
from app.services.participation import runs

ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
NEXT = re.compile(r'href="(/p/[^"]+)" autofocus>(Next round|Finish)<')
PEOPLE = {"name": "people", "partner": "human", "fallback": LISTENS_AND_SPEAKS}
REFRESH = re.compile(r'http-equiv="refresh" content="\d+;url=([^"]+)"')
LIVE = re.compile(r'data-live="(/p/[^"]+/events\?after=\d+)"')


def people_study(client: TestClient, **spec: object) -> dict:
    body: dict[str, object] = {
        "roles": "alternate",
        "block_rounds": 2,
        "trials_per_participant": 4,
        "conditions": [PEOPLE],
    }
    body.update(spec)
    return create_game(client, ADMIN, **body)


def arrive(client: TestClient, slug: str, worker: str) -> str:
    """Enter, consent and start: the participant's page (the lobby, for a human group)."""
    page = enter(client, slug, participant=worker)
    client.post(f"{page}/consent", data={"agree": "yes"})
    client.post(f"{page}/start")
    return page


def other_browser(client: TestClient) -> TestClient:
    """A second browser on the same server (its own cookies)."""
    return TestClient(client.app)


def participant(client: TestClient, page: str) -> Participant:
    token = page.rsplit("/", 1)[1]
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        found = session.scalars(select(Participant).where(Participant.token == token)).one()
        session.expunge(found)
        return found


def play_round(a: TestClient, page_a: str, b: TestClient, page_b: str) -> tuple[str, str]:
    """Whoever speaks sends a description, the other picks the first picture; returns
    both feedback pages."""
    html_a, html_b = a.get(page_a).text, b.get(page_b).text
    first, second = (a, page_a, html_a), (b, page_b, html_b)
    if "Tell your partner" not in html_a:
        first, second = second, first
    (speaker, s_page, s_html), (listener, l_page, l_html) = first, second
    assert "Tell your partner" in s_html, s_html
    assert "Your partner is writing" in l_html, l_html
    trial = trial_of(speaker, s_html)
    action = TRIAL_FORM.search(s_html)
    assert action
    sent = speaker.post(action.group(1), data={"message": describe(trial)}, follow_redirects=False)
    assert sent.status_code == 303
    waiting = speaker.get(s_page).text
    assert "Message sent" in waiting and describe(trial) in waiting
    listening = listener.get(l_page).text
    assert describe(trial) in listening
    heading = re.compile(r'id="question"[^>]*>([^<]+)<')
    assert heading.findall(waiting) == ["Message sent"]
    read = speaker.get(s_page).text
    assert heading.findall(read) == ["Your partner is reading your message"]
    keys = CHOICE.findall(listening)
    action = TRIAL_FORM.search(listening)
    assert action and keys
    picked = listener.post(action.group(1), data={"choice": keys[0]}, follow_redirects=False)
    assert picked.status_code == 303, picked.text
    listener_feedback = listener.get(picked.headers["location"]).text
    refresh = REFRESH.search(waiting)  # where the waiting page refreshes to without JavaScript
    assert refresh, waiting
    speaker_feedback = speaker.get(refresh.group(1)).text
    return listener_feedback, speaker_feedback


def test_people_study_settings_are_checked_with_a_sentence(client: TestClient) -> None:
    people = {"name": "people", "partner": "human"}
    assert "roles 'alternate'" in refusal(client, ADMIN, conditions=[people])
    detail = refusal(
        client, ADMIN, roles="alternate", conditions=[people], dropout_policy="takeover"
    )
    assert "names none" in detail
    detail = refusal(
        client,
        ADMIN,
        roles="alternate",
        conditions=[{**people, "fallback": "teams/proto-free-all-s0"}],
    )
    assert "reads no language" in detail
    detail = refusal(
        client, ADMIN, roles="alternate", conditions=[{**people, "team": LISTENS_AND_SPEAKS}]
    )
    assert "names no team" in detail


def test_two_people_play_each_other_while_a_third_plays_the_agent(client: TestClient) -> None:
    study = people_study(client, conditions=[PEOPLE, {"name": "agent", "team": LISTENS_AND_SPEAKS}])
    b = other_browser(client)
    c = other_browser(client)
    page_a = arrive(client, study["slug"], "A")
    lobby = client.get(page_a).text
    assert "Waiting for a partner" in lobby and 'id="countdown"' in lobby
    assert LIVE.search(lobby)
    page_c = arrive(c, study["slug"], "C")  # the emptiest group: the agent's
    assert "Tell the agent" in c.get(page_c).text or "agent" in c.get(page_c).text
    page_b = arrive(b, study["slug"], "B")
    a_row, b_row = participant(client, page_a), participant(b, page_b)
    assert a_row.pair_id is not None and a_row.pair_id == b_row.pair_id
    assert {a_row.seat, b_row.seat} == {0, 1}
    for _ in range(4):
        feedback_l, feedback_s = play_round(client, page_a, b, page_b)
        assert "Your partner" in feedback_l and "Your partner picked" in feedback_s
    assert "completion code" in client.get(page_a).text
    assert "completion code" in b.get(page_b).text
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        rounds = list(session.scalars(select(Round).where(Round.pair_id == a_row.pair_id)))
        assert len(rounds) == 8  # each round twice: the speaker's row and the listener's
        assert {r.partner_source for r in rounds} == {"human"}
        for index in range(4):
            both = [r for r in rounds if r.index == index]
            assert {r.role for r in both} == {"speaker", "listener"}
            assert len({r.speaker_id for r in both}) == 1 and len({r.choice for r in both}) == 1
            assert len({r.target_image for r in both}) == 1
        trials = list(session.scalars(select(Trial).where(Trial.participant_id == a_row.id)))
        roles = [t.role for t in sorted(trials, key=lambda t: t.index)]
        assert roles in (["speaker"] * 2 + ["listener"] * 2, ["listener"] * 2 + ["speaker"] * 2)
        kinds = [e.kind for e in session.scalars(select(GameEvent).order_by(GameEvent.id))]
        assert kinds.count("paired") == 2 and kinds.count("message") == kinds.count("pick") == 4
        pair = session.get(Pair, a_row.pair_id)
        assert pair is not None and pair.state == "done"
    assert participant(c, page_c).pair_id is None
    listed = client.get(f"/api/v1/studies/{study['id']}", headers=ADMIN).json()["conditions"]
    assert [(g["partner"], g["fallback"]) for g in listed] == [("human", "team"), ("agent", None)]


def test_bad_moves_change_nothing_and_get_a_sentence(client: TestClient) -> None:
    study = people_study(client, conditions=[{"name": "people", "partner": "human"}])
    b = other_browser(client)
    page_a, page_b = arrive(client, study["slug"], "A"), arrive(b, study["slug"], "B")
    html_a, html_b = client.get(page_a).text, b.get(page_b).text
    a_speaks = "Tell your partner" in html_a
    speaker, listener = (client, b) if a_speaks else (b, client)
    s_html, l_html = (html_a, html_b) if a_speaks else (html_b, html_a)
    listen_action = TRIAL_FORM.search(l_html)
    assert listen_action is None  # nothing to pick before the message
    s_action = TRIAL_FORM.search(s_html)
    assert s_action
    l_trial = s_action.group(1).replace(
        s_action.group(1).split("/")[2], (page_b if speaker is client else page_a).split("/")[2]
    )
    early = listener.post(l_trial, data={"choice": "x"})
    assert early.status_code in (404, 409), early.text  # not the listener's trial id
    assert speaker.post(s_action.group(1), data={"message": "  "}).status_code == 422
    speaker.post(s_action.group(1), data={"message": "a small dog"})
    speaker.post(s_action.group(1), data={"message": "a big plane"})  # a second send
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        sent = list(session.scalars(select(GameEvent).where(GameEvent.kind == "message")))
        assert [e.data for e in sent] == [{"text": "a small dog"}]
    listening = listener.get(page_b if listener is b else page_a).text
    action = TRIAL_FORM.search(listening)
    assert action
    wrong = listener.post(action.group(1), data={"choice": "not-a-key"})
    assert wrong.status_code == 422 and "choose one of the pictures" in wrong.text
    key = CHOICE.findall(listening)[1]
    assert listener.post(action.group(1), data={"choice": key}).status_code == 200
    assert listener.post(action.group(1), data={"choice": key}).status_code == 200  # a repeat
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        assert len(list(session.scalars(select(Round)))) == 2


def test_a_pick_whose_partners_seat_is_recorded_already_records_neither(
    client: TestClient,
) -> None:
    """The pick claims both seats' trials in one commit: if the speaker's was recorded first
    (another request), the pick is refused with a sentence and the listener's stays open."""
    study = people_study(client, conditions=[{"name": "people", "partner": "human"}])
    b = other_browser(client)
    page_a, page_b = arrive(client, study["slug"], "A"), arrive(b, study["slug"], "B")
    a_speaks = "Tell your partner" in client.get(page_a).text
    (speaker, s_page), (listener, l_page) = (
        ((client, page_a), (b, page_b)) if a_speaks else ((b, page_b), (client, page_a))
    )
    s_action = TRIAL_FORM.search(speaker.get(s_page).text)
    assert s_action
    speaker.post(s_action.group(1), data={"message": "a small dog"})
    listening = listener.get(l_page).text
    action = TRIAL_FORM.search(listening)
    assert action
    speaker_id = participant(speaker, s_page).id
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        session.execute(
            update(Trial)
            .where(Trial.participant_id == speaker_id, Trial.index == 0)
            .values(submitted_at=utcnow())
        )
        session.commit()
    refused = listener.post(action.group(1), data={"choice": CHOICE.findall(listening)[0]})
    assert refused.status_code == 409 and "already played" in refused.text
    listener_id = participant(listener, l_page).id
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        assert list(session.scalars(select(Round))) == []
        mine = session.scalars(
            select(Trial).where(Trial.participant_id == listener_id, Trial.index == 0)
        ).one()
        assert mine.submitted_at is None and mine.chosen_image is None
        assert session.scalar(select(func.count()).where(GameEvent.kind == "pick")) == 0


def _age(client: TestClient, page: str, **times: timedelta) -> None:
    token = page.rsplit("/", 1)[1]
    values = {name: utcnow() - ago for name, ago in times.items()}
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        session.execute(update(Participant).where(Participant.token == token).values(**values))
        session.commit()


def test_nobody_waits_beyond_max_wait(client: TestClient) -> None:
    study = people_study(client, max_wait_s=5, waiting_pay=0.5)
    page = arrive(client, study["slug"], "A")
    assert "Waiting for a partner" in client.get(page).text
    _age(client, page, lobby_at=timedelta(seconds=6))
    done = client.get(page).text
    assert "completion code" in done and "Nobody arrived" in done, done[done.find("<main") :]
    row = participant(client, page)
    assert row.state == "done" and row.outcome == "released" and row.wait_s >= 5


@pytest.mark.parametrize("fallback", [LISTENS_AND_SPEAKS, "baseline"])
def test_the_fallback_plays_whoever_nobody_arrived_for(client: TestClient, fallback: str) -> None:
    group = {**PEOPLE, "fallback": fallback}
    study = people_study(client, max_wait_s=5, wait_policy="fallback", conditions=[group])
    page = arrive(client, study["slug"], "A")
    _age(client, page, lobby_at=timedelta(seconds=6))
    html = client.get(page).text
    assert "agent" in html and TRIAL_FORM.search(html)
    trial = trial_of(client, html)
    action = TRIAL_FORM.search(html)
    assert action
    if trial.role == "speaker":
        client.post(action.group(1), data={"message": describe(trial)})
    else:
        client.post(action.group(1), data={"choice": CHOICE.findall(html)[0]})
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        played = session.scalars(select(Round)).one()
        assert played.partner_source == "fallback"
        assert played.team_id == (None if fallback == "baseline" else fallback)


@pytest.mark.parametrize(
    ("policy", "fallback"),
    [("takeover", LISTENS_AND_SPEAKS), ("takeover", "baseline"), ("end", LISTENS_AND_SPEAKS)],
)
def test_a_partner_who_leaves_is_noticed_then_replaced_or_the_game_ends(
    client: TestClient, policy: str, fallback: str
) -> None:
    group = {**PEOPLE, "fallback": fallback}
    study = people_study(client, dropout_policy=policy, grace_s=5, conditions=[group])
    b = other_browser(client)
    page_a, page_b = arrive(client, study["slug"], "A"), arrive(b, study["slug"], "B")
    play_round(client, page_a, b, page_b)
    _age(b, page_b, live_at=timedelta(seconds=31))  # B's tab closed a second ago
    away = client.get(page_a).text
    assert 'id="partner-away"' in away and 'id="partner-away" role="status" hidden' not in away
    _age(b, page_b, live_at=timedelta(seconds=37))  # away for longer than grace_s
    html = client.get(page_a).text
    if policy == "end":
        assert "completion code" in html and "Your partner left" in html
        assert participant(client, page_a).outcome == "partner_left"
    else:
        assert "agent" in html and TRIAL_FORM.search(html)
        trial = trial_of(client, html)
        action = TRIAL_FORM.search(html)
        assert action
        if trial.role == "speaker":
            client.post(action.group(1), data={"message": describe(trial)})
        else:
            client.post(action.group(1), data={"choice": CHOICE.findall(html)[0]})
        with client.app.state.sessions() as session:  # type: ignore[attr-defined]
            played = list(session.scalars(select(Round).order_by(Round.id)))
            assert [r.partner_source for r in played] == ["human", "human", "takeover"]
            expected = None if fallback == "baseline" else fallback
            assert played[-1].team_id == expected
    back = b.get(page_b).text  # whoever left gets a code when they return
    assert "completion code" in back and "went on without you" in back
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        kinds = [e.kind for e in session.scalars(select(GameEvent).order_by(GameEvent.id))]
        assert "away" in kinds and "gone" in kinds
        assert ("takeover" if policy == "takeover" else "ended") in kinds


def test_a_partner_back_within_the_grace_period_keeps_the_game(client: TestClient) -> None:
    study = people_study(client, dropout_policy="end", grace_s=30)
    b = other_browser(client)
    page_a, page_b = arrive(client, study["slug"], "A"), arrive(b, study["slug"], "B")
    _age(b, page_b, live_at=timedelta(seconds=40))
    assert 'role="status" hidden' not in client.get(page_a).text.split('id="partner-away"')[1][:30]
    b.get(page_b)  # back
    html = client.get(page_a).text
    assert 'id="partner-away" role="status" hidden' in html
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        kinds = [e.kind for e in session.scalars(select(GameEvent).order_by(GameEvent.id))]
        assert kinds[-2:] == ["away", "back"]


def test_closing_the_study_releases_whoever_waits_with_a_code(client: TestClient) -> None:
    study = people_study(client)
    page = arrive(client, study["slug"], "A")
    changed = client.post(
        f"/api/v1/studies/{study['id']}/status", json={"status": "closed"}, headers=ADMIN
    )
    assert changed.status_code == 200, changed.text
    row = participant(client, page)
    assert row.state == "done" and row.outcome == "released"
    done = client.get(page).text
    assert "completion code" in done and "Nobody arrived" in done


def test_a_page_that_waits_for_an_answer_keeps_its_player_live(client: TestClient) -> None:
    """Without JavaScript a form page has no stream and cannot refresh (typing would be
    lost): showing it counts as a sign of life for pairs.ANSWER_S, so a partner who thinks
    is not taken for gone; a page that only waits is live for LIVE_S as ever."""
    study = people_study(client)
    b = other_browser(client)
    page_a, page_b = arrive(client, study["slug"], "A"), arrive(b, study["slug"], "B")
    for browser, page in ((client, page_a), (b, page_b)):
        html = browser.get(page).text
        live_at = participant(browser, page).live_at
        assert live_at is not None
        ahead = (live_at.replace(tzinfo=utcnow().tzinfo) - utcnow()).total_seconds()
        if "Tell your partner" in html:  # the speaker's form
            assert ahead > pairs.ANSWER_S - 10
        else:  # the listener waits for the message: its page refreshes itself
            assert ahead <= 1


def test_a_rounds_pages_write_the_sign_of_life_only_when_it_moves(client: TestClient) -> None:
    """Every page of a round is a sign of life, but one within pairs.FRESH_S of the recorded
    one (or before an answer page's longer one) is not written again; a lapsed one is."""
    study = people_study(client)
    b = other_browser(client)
    page_a, page_b = arrive(client, study["slug"], "A"), arrive(b, study["slug"], "B")
    writes: list[str] = []

    def note(_conn: object, _cursor: object, statement: str, *_args: object) -> None:
        if statement.startswith("UPDATE participants SET live_at"):
            writes.append(statement)

    engine = client.app.state.engine  # type: ignore[attr-defined]
    event.listen(engine, "before_cursor_execute", note)
    try:
        play_round(client, page_a, b, page_b)  # nine pages and moves, in well under FRESH_S
    finally:
        event.remove(engine, "before_cursor_execute", note)
    assert 1 <= len(writes) <= 3, writes  # each player's first answer page, at most
    _age(b, page_b, live_at=timedelta(seconds=20))
    b.get(page_b)
    live_at = participant(b, page_b).live_at
    assert live_at is not None
    assert (utcnow() - live_at.replace(tzinfo=utcnow().tzinfo)).total_seconds() < 5


def test_a_move_wakes_the_partners_stream_not_the_movers(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The page that answers a move already shows it: only the partner's stream is woken
    (the mover's keeps the event quietly). The announcement carries the event and the pair's
    event before it, so a stream that sent that one sends this one without a read."""
    study = people_study(client)
    b = other_browser(client)
    page_a, page_b = arrive(client, study["slug"], "A"), arrive(b, study["slug"], "B")
    told: list[tuple[list[int], list[int], list[Announced]]] = []
    real = announcer.announce

    def record(
        ids: Iterable[int],
        look: bool = False,
        events: Sequence[Announced] = (),
        quiet: Iterable[int] = (),
    ) -> None:
        told.append((list(ids), list(quiet), list(events)))
        real(told[-1][0], look, events, told[-1][1])

    monkeypatch.setattr(announcer, "announce", record)  # the real one, recorded
    play_round(client, page_a, b, page_b)
    monkeypatch.undo()
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        logged = session.scalars(select(GameEvent).order_by(GameEvent.id)).all()
        seats = {r.id for r in session.scalars(select(Participant))}
    moves = [e for e in logged if e.kind in ("message", "read", "pick")]
    assert [e.kind for e in moves] == ["message", "read", "pick"]
    before = {e.id: max(o.id for o in logged if o.id < e.id) for e in moves}
    assert told == [
        (
            sorted(seats - {e.participant_id}),
            [e.participant_id],
            [Announced(e.id, e.kind, e.round, after=before[e.id])],
        )
        for e in moves
    ]


def test_a_page_with_nothing_to_follow_gets_no_stream(client: TestClient) -> None:
    """The event stream is for waiting and playing a person: a participant of an agent
    group (or one who finished) gets 204, which tells EventSource not to come back."""
    study = create_game(client, ADMIN, conditions=[{"name": "agent", "team": LISTENS_AND_SPEAKS}])
    page = arrive(client, study["slug"], "A")
    assert participant(client, page).state == "task"
    assert client.get(f"{page}/events").status_code == 204
    assert client.head(f"{page}/events").status_code == 204


PRESENCE = re.compile(r'<iframe class="presence" id="presence-frame" src="(/p/[^"]+/presence)"')


def test_a_page_without_javascript_is_told_in_its_frame_that_the_partner_left(
    client: TestClient,
) -> None:
    """A form page cannot refresh without JavaScript: its presence frame (in <noscript>)
    refreshes itself, keeps its player live, says whether the partner is here, and once the
    dropout policy applied offers the way on; the page itself may frame it."""
    study = people_study(client, dropout_policy="end", grace_s=5)
    b = other_browser(client)
    page_a, page_b = arrive(client, study["slug"], "A"), arrive(b, study["slug"], "B")
    html_a, html_b = client.get(page_a).text, b.get(page_b).text
    speaker, s_page, s_html = (
        (client, page_a, html_a) if "Tell your partner" in html_a else (b, page_b, html_b)
    )
    listener, l_page, l_html = (
        (b, page_b, html_b) if speaker is client else (client, page_a, html_a)
    )
    frame = PRESENCE.search(s_html)  # the speaker's form: a frame
    assert frame and frame.group(1) == f"{s_page}/presence"
    assert PRESENCE.search(l_html) is None  # the listener's waiting page refreshes itself
    shown = speaker.get(frame.group(1))
    assert shown.status_code == 200
    assert "Your partner is here" in shown.text and 'http-equiv="refresh"' in shown.text
    assert "'self'" in shown.headers["content-security-policy"]
    before = participant(speaker, s_page).live_at
    _age(speaker, s_page, live_at=timedelta(seconds=20))
    speaker.get(frame.group(1))  # a sign of life
    after = participant(speaker, s_page).live_at
    assert before is not None and after is not None
    assert (utcnow() - after.replace(tzinfo=utcnow().tzinfo)).total_seconds() < 5
    _age(listener, l_page, live_at=timedelta(seconds=31))  # the listener's tab closed
    away = speaker.get(frame.group(1)).text
    assert "Your partner seems to be away" in away and 'http-equiv="refresh"' in away
    _age(listener, l_page, live_at=timedelta(seconds=37))  # past grace_s: the game ends
    moved = speaker.get(frame.group(1)).text
    assert 'target="_top"' in moved and 'http-equiv="refresh"' not in moved
    assert participant(speaker, s_page).outcome == "partner_left"
    assert "Your partner left" in speaker.get(s_page).text
    assert client.get("/p/not-a-token/presence").status_code == 404


def test_the_speakers_refresh_before_the_pick_waits_at_the_feedback_address(
    client: TestClient,
) -> None:
    """Without JavaScript the speaker's waiting page refreshes to the round's feedback
    address: before the pick it shows the waiting page there (a redirect to the current page
    could land after the pick, on the next round, and skip this round's feedback)."""
    study = people_study(client)
    b = other_browser(client)
    page_a, page_b = arrive(client, study["slug"], "A"), arrive(b, study["slug"], "B")
    html_a = client.get(page_a).text
    (speaker, s_page, s_html), (listener, l_page) = (
        ((client, page_a, html_a), (b, page_b))
        if "Tell your partner" in html_a
        else ((b, page_b, b.get(page_b).text), (client, page_a))
    )
    action = TRIAL_FORM.search(s_html)
    assert action
    speaker.post(action.group(1), data={"message": describe(trial_of(speaker, s_html))})
    refresh = REFRESH.search(speaker.get(s_page).text)
    assert refresh
    early = speaker.get(refresh.group(1), follow_redirects=False)
    assert early.status_code == 200 and "Message sent" in early.text, early.text[-800:]
    assert REFRESH.search(early.text).group(1) == refresh.group(1)  # type: ignore[union-attr]
    listening = listener.get(l_page).text
    pick = TRIAL_FORM.search(listening)
    assert pick
    listener.post(pick.group(1), data={"choice": CHOICE.findall(listening)[0]})
    feedback = speaker.get(refresh.group(1), follow_redirects=False)
    assert feedback.status_code == 200 and "Your partner picked" in feedback.text


def test_the_pairs_seats_carry_the_log_of_a_round(client: TestClient) -> None:
    """A round's page reads the pair and what the log says of the round (its message, and
    whether the listener has read it) in one query: the seats carry the current round's
    log, or that of the round asked for."""
    study = people_study(client)
    b = other_browser(client)
    page_a, page_b = arrive(client, study["slug"], "A"), arrive(b, study["slug"], "B")
    speaker, s_page, listener, l_page = client, page_a, b, page_b
    if "Tell your partner" not in client.get(page_a).text:
        speaker, s_page, listener, l_page = b, page_b, client, page_a

    def logs() -> list[pairs.RoundLog]:
        with client.app.state.sessions() as session:  # type: ignore[attr-defined]
            found = [runs.by_token(session, page.rsplit("/", 1)[1]) for page in (s_page, l_page)]
            connection = session.connection()
            return [pairs.seats_of(connection, run).round for run in found] + [
                pairs.seats_of(connection, found[0], 1).round
            ]

    assert logs() == [pairs.RoundLog(0, None, False)] * 2 + [pairs.RoundLog(1, None, False)]
    s_html = speaker.get(s_page).text
    text = describe(trial_of(speaker, s_html))
    action = TRIAL_FORM.search(s_html)
    assert action
    speaker.post(action.group(1), data={"message": text})
    assert logs()[:2] == [pairs.RoundLog(0, text, False)] * 2
    shown = listener.get(l_page).text  # the listener's page shows it: read
    assert logs()[:2] == [pairs.RoundLog(0, text, True)] * 2
    keys, pick = CHOICE.findall(shown), TRIAL_FORM.search(shown)
    assert keys and pick
    listener.post(pick.group(1), data={"choice": keys[0]})
    assert logs() == [pairs.RoundLog(1, None, False)] * 3


def test_a_page_reflects_every_event_up_to_the_one_it_follows_from(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A live page follows its stream after the latest event read with the state it shows:
    a message committed while the listener's page is being built (after its state was read)
    comes to it as news. Before, the page read that number last, so it counted the message
    its text did not show, and the script waited for it for ever (PostgreSQL's reads each see
    what is committed by then; SQLite's transaction sees one moment)."""
    study = people_study(client)
    b = other_browser(client)
    page_a, page_b = arrive(client, study["slug"], "A"), arrive(b, study["slug"], "B")
    client.get(page_a)
    listener, l_page, speaker_page = (b, page_b, page_a)
    if "Tell your partner" in b.get(page_b).text:
        listener, l_page, speaker_page = client, page_a, page_b
    speaker_token = speaker_page.rsplit("/", 1)[1]
    real = pairs.round_seats

    def message_meanwhile(session, run, index, seats=None):  # type: ignore[no-untyped-def]
        state = real(session, run, index, seats)
        if not sent:
            with client.app.state.sessions() as other:  # type: ignore[attr-defined]
                speaker = runs.by_token(other, speaker_token)
                pairs.play(
                    other, speaker, speaker.trials[index].public_id, resources, "the red one"
                )
                sent.append(other.scalar(select(func.max(GameEvent.id))))
        return state

    sent: list[int] = []
    resources = client.app.state.resources  # type: ignore[attr-defined]
    monkeypatch.setattr(pairs, "round_seats", message_meanwhile)
    waiting = listener.get(l_page).text
    monkeypatch.undo()
    after = int(re.search(r"events\?after=(\d+)", waiting).group(1))  # type: ignore[union-attr]
    assert "Your partner is writing" in waiting and "the red one" not in waiting
    assert sent and after < sent[0], "the page must not count the message it does not show"
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        run = runs.by_token(session, l_page.rsplit("/", 1)[1])
        news = pairs.events_after(session, run.id, run.pair_id, after)  # what its stream sends
    assert ("message", sent[0]) in [(e.kind, e.seq) for e in news]


@contextmanager
def ends_of_transactions(engine: object) -> Iterator[list[str]]:
    """The transactions' ends ("commit", "rollback") while the block runs."""
    ended: list[str] = []
    listeners = {k: (lambda _conn, k=k: ended.append(k)) for k in ("commit", "rollback")}
    for kind, listener in listeners.items():
        event.listen(engine, kind, listener)
    try:
        yield ended
    finally:
        for kind, listener in listeners.items():
            event.remove(engine, kind, listener)


def test_a_request_that_only_reads_ends_in_a_commit_and_a_refused_move_rolls_back(
    client: TestClient,
) -> None:
    """A picture's GET only reads: its transaction ends in a COMMIT (deps.get_session), as a
    ROLLBACK would make psycopg forget its prepared statements. A move for a round that is
    not the player's rolls back."""
    study = people_study(client)
    b = other_browser(client)
    page_a = arrive(client, study["slug"], "A")
    arrive(b, study["slug"], "B")
    html = client.get(page_a).text
    picture = re.search(r'src="(/p/[^"]+/img/[^"]+\.png)"', html)
    assert picture, html
    engine = client.app.state.engine  # type: ignore[attr-defined]
    with ends_of_transactions(engine) as ended:
        assert client.get(picture.group(1)).status_code == 200
    assert ended == ["commit"]
    action = TRIAL_FORM.search(html)
    assert action
    with ends_of_transactions(engine) as ended:
        elsewhere = f"{action.group(1).rsplit('/', 1)[0]}/nope"
        refused = client.post(elsewhere, data={"message": "the red one"})
    assert refused.status_code >= 400
    assert "commit" not in ended, ended


def test_a_streams_look_ends_its_reads_in_a_commit_not_a_rollback(client: TestClient) -> None:
    """A stream looks every few seconds for each open page; its reads end in a COMMIT, because
    at a ROLLBACK psycopg forgets every statement it has prepared on the connection
    (db.end_reads)."""
    study = people_study(client)
    b = other_browser(client)
    page_a, page_b = arrive(client, study["slug"], "A"), arrive(b, study["slug"], "B")
    play_round(client, page_a, b, page_b)
    engine = client.app.state.engine  # type: ignore[attr-defined]
    sessions, res = client.app.state.sessions, client.app.state.resources  # type: ignore[attr-defined]
    with ends_of_transactions(engine) as ended:
        tick = live._tick(sessions, page_a.rsplit("/", 1)[1], 0, res)
    moves = [e.kind for e in tick.events if e.kind in ("message", "read", "pick")]
    assert moves == ["message", "read", "pick"]
    assert ended and "rollback" not in ended, ended
