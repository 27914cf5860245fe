"""Participant pages: entry (MTurk / Prolific / direct), consent, instructions, trials (or a
game's rounds and their feedback), done.

Routes are thin; the flow lives in app.services.participation and app.services.start. Pages
and image URLs carry only opaque keys: no class names of held-out images, dataset ids or answers.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Form, Request
from fastapi.responses import RedirectResponse, Response
from sqlalchemy.orm import Session

from app import db
from app.config import Settings
from app.deps import ResourcesDep, SecretsDep, SessionDep, SettingsDep, set_framed_cookie
from app.models import Participant, Study
from app.services import design, plot, start, studies
from app.services.assets import images
from app.services.errors import Invalid, NotFound
from app.services.game import pairs, play
from app.services.participation import completion, runs
from app.services.participation.entry import (
    RUN_COOKIE_MAX_AGE,
    Browser,
    NotThisBrowser,
    enter,
    parse_entry,
)
from app.services.participation.runs import Run, TrialContent
from app.services.text import rich

router = APIRouter(tags=["participant"], include_in_schema=False)

NO_STORE = {"Cache-Control": "no-store"}
INLINE = "x-next-page"
"""Header set by static/study.js: answer a form post with the next page itself, not a redirect."""
CHOICE_MAX_CHARS = 64
TEXT_MAX_CHARS = 2000
ANSWER_FIELDS = {
    "choice": CHOICE_MAX_CHARS,
    "label_1": TEXT_MAX_CHARS,
    "label_2": TEXT_MAX_CHARS,
    "label_3": TEXT_MAX_CHARS,
    "message": TEXT_MAX_CHARS,
}
"""An answer's form fields and their longest values (longer: 422)."""


def _page(request: Request, name: str, context: dict[str, Any], status: int = 200) -> Response:
    return request.app.state.templates.TemplateResponse(
        request=request, name=name, context=context, status_code=status, headers=NO_STORE
    )


@router.get("/s/{slug}")
def entry(
    slug: str,
    request: Request,
    session: SessionDep,
    res: ResourcesDep,
    secrets: SecretsDep,
    settings: SettingsDep,
) -> Response:
    """The link a platform opens; MTurk's preview shows the task and records nothing.

    An admitted entry leaves the run's cookie, scoped to this link, so the browser can come
    back to the run; a re-entry that proves no claim to the run sees a refusal (409)."""
    study = studies.get_study_by_slug(session, slug)
    ids = parse_entry(dict(request.query_params), settings.turk_submit_origins)
    if ids is None or ids.preview:
        return _preview(request, study, res, secrets.signing_key)
    salt = secrets.worker_salt if settings.hash_worker_ids else None
    browser = Browser(secrets.signing_key, request.cookies)
    try:
        participant = enter(session, study, ids, salt, browser)
    except NotThisBrowser:
        texts = rich.study_texts(study.config)
        return _page(request, "elsewhere.html", {"study": study, "texts": texts}, 409)
    response = RedirectResponse(f"/p/{participant.token}", status_code=303)
    name, value = browser.cookie(participant.token)
    max_age = RUN_COOKIE_MAX_AGE
    set_framed_cookie(request, response, name, value, max_age, path=f"/s/{study.slug}")
    return response


def _preview(request: Request, study: Study, res: ResourcesDep, key: str) -> Response:
    split = str(study.config["split"])
    pool = images.preview_pool(res, split)
    context: dict[str, Any] = {
        "study": study,
        "preview": True,
        "texts": rich.study_texts(study.config),
    }
    shown = play.game_settings(study.config).candidates if study.kind == "game" else 2
    by_class = {res.image_class(i): i for i in pool}
    if study.kind == "token":  # a made-up example map: it helps in no trial
        labeled, token = design.preview_map(study)
        context["svg"] = plot.communication_plot(labeled, token)
        # As the instructions say of the trials: pictures of kinds the map does not name.
        by_class = {c: i for c, i in by_class.items() if c not in labeled}
    ids = list(by_class.values())[:shown]
    context["image_urls"] = [
        f"/s/{study.slug}/preview/{images.preview_key(key, study.slug, i)}.png" for i in ids
    ]
    if study.kind == "game":
        context["game"] = play.game_settings(study.config)
        return _page(request, "game_preview.html", context)
    return _page(request, "preview.html", context)


@router.get("/s/{slug}/preview/{key}.png")
def preview_image(
    slug: str, key: str, session: SessionDep, res: ResourcesDep, secrets: SecretsDep
) -> Response:
    study = studies.get_study_by_slug(session, slug)
    for image_id in images.preview_pool(res, str(study.config["split"])):
        if images.preview_key(secrets.signing_key, slug, image_id) == key:
            picture = images.keyed_png_bytes(res.image(image_id), key)
            return Response(picture, media_type="image/png")
    raise NotFound("no such image")


@router.get("/p/{token}")
def participant_page(
    token: str, request: Request, session: SessionDep, settings: SettingsDep
) -> Response:
    """Whatever this participant should see now; a reload resumes where they left."""
    return _current_page(request, session, runs.by_token(session, token), settings)


def _current_page(request: Request, session: Session, p: Run, settings: Settings) -> Response:
    base: dict[str, Any] = {"study": p.study, "p": p, "hashed": settings.hash_worker_ids}
    if p.state == "done":
        return _done_page(request, session, p, base)
    if p.study.status == "closed" and p.state != "declined":  # say so rather than ask
        return _page(request, "closed.html", base, 409)
    if p.state in ("consent", "instructions"):
        config = studies.get_study(session, p.study.id).config
        texts = rich.study_texts(config)
        if p.state == "instructions" and p.study.kind == "game":
            context = {**base, "texts": texts, "game": play.game_settings(config)}
            return _page(request, "game_instructions.html", context)
        return _page(request, f"{p.state}.html", {**base, "texts": texts})
    if p.state == "declined":
        return _page(request, "declined.html", base)
    seats = None
    if p.state == "lobby" or p.pair_id is not None:  # a person waits, or plays a person
        kept = pairs.keep_going(session, p, request.app.state.resources, note_life=False)
        if kept.changed:
            p = base["p"] = runs.by_token(session, p.token)
        seats = kept.seats
        if p.state == "done":
            return _done_page(request, session, p, base)
        if p.state == "lobby":
            return _lobby_page(request, session, p)
    # A round against a person records its display with the page's sign of life (one commit).
    trial = runs.current_trial(session, p, record_shown=not pairs.follows_live(p))
    if trial is None:  # all answered between requests
        return _done_page(request, session, p, base)
    if p.study.kind == "game":
        return _round_page(request, session, p, trial, settings.max_caption_chars, seats=seats)
    return _trial_page(request, p, trial, settings.max_label_chars)


def _live(p: Run) -> dict[str, Any]:
    """What a live page needs: its event stream, after the latest event it reflects (read
    with the run's state, so the page's later reads may show more, never less)."""
    return {"live_url": f"/p/{p.token}/events?after={p.last_seq}"}


def _lobby_page(request: Request, session: Session, p: Run) -> Response:
    study = studies.get_study(session, p.study.id)
    lobby_at = session.get(Participant, p.id).lobby_at  # type: ignore[union-attr]
    left = pairs.seconds_left(study, lobby_at)
    context = {
        "study": p.study,
        "p": p,
        "seconds_left": round(left),
        "people": pairs.people_settings(study.config),
        **_live(p),
    }
    return _page(request, "game_lobby.html", context)


def _done_page(request: Request, session: Session, p: Run, base: dict[str, Any]) -> Response:
    """The completion code and the way back: MTurk's submit form or Prolific's redirect."""
    key = completion.derive_key(request.app.state.secrets.completion_key)
    finish = completion.completion(session, p.id, key)
    score = play.final_score(session, p) if p.study.kind == "game" else None
    return _page(request, "done.html", {**base, "finish": finish, "score": score})


def _after_post(request: Request, session: Session, p: Run, settings: Settings) -> Response:
    """Post/redirect/get for plain forms; the page itself, in one round trip, for study.js."""
    if request.headers.get(INLINE) == "inline":
        return _current_page(request, session, p, settings)
    return RedirectResponse(f"/p/{p.token}", status_code=303)


def _task_context(p: Run, trial: TrialContent, max_chars: int, error: str | None) -> dict[str, Any]:
    """What every trial or round page shows: progress, the pictures by opaque key, the error."""
    done, total = runs.progress(p)
    return {
        "study": p.study,
        "p": p,
        "trial": trial,
        "number": done + 1,
        "total": total,
        "image_urls": [f"/p/{p.token}/img/{k}.png" for k in trial.image_keys],
        "keys": trial.image_keys,
        "error": error,
        "max_chars": max_chars,
    }


def _trial_page(
    request: Request,
    p: Run,
    trial: TrialContent,
    max_chars: int,
    error: str | None = None,
    values: list[str] | None = None,
    status: int = 200,
) -> Response:
    context = _task_context(p, trial, max_chars, error)
    context["values"] = values or ["", "", ""]
    if p.study.kind == "token":
        assert trial.labelled_tokens is not None and trial.token is not None
        context["svg"] = runs.trial_map(trial)
        return _page(request, "trial_token.html", context, status)
    return _page(request, "trial_caption.html", context, status)


def _round_page(
    request: Request,
    session: Session,
    p: Run,
    trial: TrialContent,
    max_chars: int,
    error: str | None = None,
    message: str = "",
    status: int = 200,
    seats: pairs.Seats | None = None,
) -> Response:
    """A game round: the participant describes the marked picture, or picks the one the
    agent's message (a map, and for 3-D tokens its nearest words) refers to (``seats``: the
    pair as this request read it, in a round against a person)."""
    context = _task_context(p, trial, max_chars, error)
    done = context["number"] - 1
    context["new_role"] = done > 0 and p.trials[done - 1].role != trial.role
    # The first round the fallback team plays for a partner who left: say why.
    context["taken_over"] = (
        p.outcome == "takeover"
        and done > 0
        and trial.team_id is not None
        and p.trials[done - 1].team_id is None
    )
    context["message"] = message
    if pairs.plays_a_person(p, trial):
        return _person_round_page(request, session, p, trial, context, status, seats)
    if trial.role == "speaker":
        assert trial.target_image is not None
        context["target"] = trial.image_ids.index(trial.target_image)
        return _page(request, "game_speak.html", context, status)
    context["svg"] = runs.trial_map(trial)
    return _page(request, "game_listen.html", context, status)


def _person_round_page(
    request: Request,
    session: Session,
    p: Run,
    trial: TrialContent,
    context: dict[str, Any],
    status: int,
    seats: pairs.Seats | None,
) -> Response:
    """A round against the partner: the speaker writes, then waits for the pick; the listener
    waits for the message, then picks. Waiting pages follow the event stream (or refresh)."""
    index = context["number"] - 1
    seats = pairs.round_seats(session, p, index, seats)
    sent = seats.round.message
    if trial.role == "listener" and sent is not None and not seats.round.read:
        pairs.mark_read(session, p, index, seats)
    context.update(_live(p), sent=sent, partner_away=seats.partner_away)
    context["read"] = seats.round.read
    # The page is the participant's sign of life; a form (the answer is theirs) for longer.
    # Its first display is recorded in the same commit, after the pair's lock (if the read
    # took it), as a pick takes them: the trial's row is never held waiting for the pair's.
    asks = (trial.role == "speaker") == (sent is None)
    runs.note_shown(session, p, index)
    pairs.touch(session, p, answer=asks, seats=seats)
    if trial.role == "speaker":
        assert trial.target_image is not None
        context["target"] = trial.image_ids.index(trial.target_image)
        context["feedback_url"] = f"/p/{p.token}/feedback/{trial.public_id}"
        return _page(request, "game_speak_person.html", context, status)
    return _page(request, "game_listen_person.html", context, status)


def _feedback_page(request: Request, session: Session, p: Run, trial_id: str) -> Response:
    """What the partner picked or meant, the reward and the score; a round not played yet
    sends the participant to their current page, or, the speaker of a round against a
    person, shows that round's waiting page here (it refreshes back to this address): a
    redirect would let the partner's pick land in between, and the current page would be
    the next round's, the feedback skipped."""
    shown = play.feedback(session, p, trial_id)
    if shown is None:
        index = runs.current_index(p)
        trial = p.trials[index] if index is not None else None
        if (
            trial is not None
            and trial.public_id == trial_id
            and p.state == "task"
            and pairs.plays_a_person(p, trial)
        ):
            max_chars = request.app.state.resources.settings.max_caption_chars
            return _round_page(request, session, p, trial, max_chars)
        return RedirectResponse(f"/p/{p.token}", status_code=303)
    context = {
        "study": p.study,
        "p": p,
        "f": shown,
        "chosen_url": f"/p/{p.token}/img/{shown.chosen_key}.png",
        "target_url": f"/p/{p.token}/img/{shown.target_key}.png",
        "partner": "person" if shown.played.partner_source == "human" else "agent",
        "feedback_url": f"/p/{p.token}/feedback/{trial_id}",  # study.js shows it at its address
    }
    if shown.played.partner_source == "human" and p.state == "task":
        # The partner plays on: the page keeps the participant's presence and tells them
        # if the partner is away (it moves on by its Next button only).
        seats = pairs.seats_of(session.connection(), p)
        context.update(_live(p), partner_away=seats.partner_away)
        pairs.touch(session, p, answer=True, seats=seats)
    return _page(request, "game_feedback.html", context)


@router.get("/p/{token}/feedback/{trial_id}")
def round_feedback(token: str, trial_id: str, request: Request, session: SessionDep) -> Response:
    """The page after a game round (a reload shows it again; nothing changes)."""
    return _feedback_page(request, session, runs.by_token(session, token), trial_id)


@router.post("/p/{token}/consent")
def give_consent(
    token: str,
    request: Request,
    session: SessionDep,
    settings: SettingsDep,
    agree: Annotated[str, Form()] = "no",
) -> Response:
    p = runs.by_token(session, token)
    start.consent(session, p, agree == "yes")
    return _after_post(request, session, p, settings)


@router.post("/p/{token}/start")
def start_task(
    token: str, request: Request, session: SessionDep, res: ResourcesDep, settings: SettingsDep
) -> Response:
    p = runs.by_token(session, token)
    start.start(session, p, res)
    return _after_post(request, session, p, settings)


@router.post("/p/{token}/trial/{trial_id}")
def answer(
    token: str,
    trial_id: str,
    request: Request,
    session: SessionDep,
    res: ResourcesDep,
    settings: SettingsDep,
    choice: Annotated[str | None, Form(max_length=CHOICE_MAX_CHARS)] = None,
    label_1: Annotated[str, Form(max_length=TEXT_MAX_CHARS)] = "",
    label_2: Annotated[str, Form(max_length=TEXT_MAX_CHARS)] = "",
    label_3: Annotated[str, Form(max_length=TEXT_MAX_CHARS)] = "",
    message: Annotated[str | None, Form(max_length=TEXT_MAX_CHARS)] = None,
) -> Response:
    """Record an answer (committed), then show the next page (a game round's feedback).
    Resubmitting changes nothing."""
    p = runs.by_token(session, token)
    if p.study.kind == "game":
        return _play(request, session, res, p, trial_id, settings, choice, message)
    if p.study.kind == "token":
        if choice is None:
            raise Invalid("choose one of the two images")
        runs.submit_choice(session, p, trial_id, choice)
    else:
        labels = [label_1, label_2, label_3]
        try:
            runs.submit_labels(session, p, trial_id, labels, settings.max_label_chars)
        except Invalid as exc:
            trial = runs.current_trial(session, p)
            if trial is None or trial.public_id != trial_id:
                raise
            return _trial_page(request, p, trial, settings.max_label_chars, str(exc), labels, 422)
    return _after_post(request, session, p, settings)


def _play(
    request: Request,
    session: Session,
    res: ResourcesDep,
    p: Run,
    trial_id: str,
    settings: Settings,
    choice: str | None,
    message: str | None,
) -> Response:
    """Play a game round, then show its feedback (a refused message: the round again)."""
    current = runs.current_trial(session, p)
    person = current is not None and pairs.plays_a_person(p, current)
    try:
        if person:
            pairs.play(session, p, trial_id, res, message=message, choice=choice)
        else:
            play.play(session, p, trial_id, res, message=message, choice=choice)
    except Invalid as exc:
        trial = runs.current_trial(session, p)
        if trial is None or trial.public_id != trial_id:
            raise
        max_chars = settings.max_caption_chars
        return _round_page(request, session, p, trial, max_chars, str(exc), message or "", 422)
    if person and current is not None and current.role == "speaker":
        # The page that waits for the pick: ``p`` reflects the message's event (pairs.play
        # keeps it in step), which its stream would otherwise send it as news.
        return _after_post(request, session, p, settings)
    if request.headers.get(INLINE) == "inline":
        if person:  # the round is recorded (committed): its feedback only reads, or notes life
            db.only_reads_from_here(session)
        return _feedback_page(request, session, p, trial_id)
    return RedirectResponse(f"/p/{p.token}/feedback/{trial_id}", status_code=303)


def page_at(
    request: Request, session: Session, token: str, path: str, form: dict[str, str] | None
) -> Response | None:
    """The page at ``path`` (``form``: an answer posted there) of the run ``token``, by the
    route's own function, for a page's live socket (app.routes.live): a run's page, a
    round's feedback, an answer. None: not one of them, or a field the form route would
    refuse (the page asks over HTTP, which answers with its own error page)."""
    settings: Settings = request.app.state.settings
    prefix = f"/p/{token}"
    if path != prefix and not path.startswith(f"{prefix}/"):
        return None
    rest = path[len(prefix) :].split("/")[1:]  # the run's page: []
    if form is None and not rest:
        return participant_page(token, request, session, settings)
    if form is None and len(rest) == 2 and rest[0] == "feedback":
        return round_feedback(token, rest[1], request, session)
    if form is None or len(rest) != 2 or rest[0] != "trial":
        return None
    fields = {name: form[name] for name in ANSWER_FIELDS if name in form}
    if any(len(value) > ANSWER_FIELDS[name] for name, value in fields.items()):
        return None
    res = request.app.state.resources
    return answer(token, rest[1], request, session, res, settings, **fields)


@router.get("/p/{token}/img/{key}.png")
def trial_image(token: str, key: str, session: SessionDep, res: ResourcesDep) -> Response:
    """An image of one of this participant's trials, by its opaque per-trial key."""
    p = runs.by_token(session, token)
    for trial in p.trials:
        if key in trial.image_keys:
            image_id = trial.image_ids[trial.image_keys.index(key)]
            return Response(
                images.keyed_png_bytes(res.image(image_id), key),
                media_type="image/png",
                headers={"Cache-Control": "private, max-age=3600"},
            )
    raise NotFound("no such image")
