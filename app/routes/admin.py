"""Experimenters' pages behind the admin login: studies, settings, pilots, counts, analysis.

The study forms (new study, edit settings) are generated from ``StudyCreate``'s fields,
so a setting added there is offered, shown and editable here without another change.
"""

from __future__ import annotations

import types
import typing
from dataclasses import dataclass
from typing import Annotated, Any, Literal
from urllib.parse import urlencode

from fastapi import APIRouter, Depends, Form, Query, Request
from fastapi.responses import RedirectResponse, Response
from pydantic import ValidationError
from pydantic.fields import FieldInfo
from sqlalchemy.orm import Session

from agents import analysis, game_analysis
from agents.stats import clustered, exclusion
from agents.stats.exclusion import Rules
from app.deps import (
    EditStudyPage,
    ManageStudyPage,
    ReadStudyPage,
    ResourcesDep,
    SecretsDep,
    SessionDep,
    UserPageDep,
    WriterPageDep,
    authenticate,
    client_address,
    login_redirect,
    remember_device,
    set_private_cookie,
    throttle_key,
)
from app.models import Study
from app.schemas import ConditionCreate, StudyCreate
from app.services import auth, design, loop, pilot, studies
from app.services.accounts import audit, audited, membership, users
from app.services.accounts.membership import Need
from app.services.accounts.principal import BREAK_GLASS, Principal
from app.services.agent_api import api_keys
from app.services.analysis_view import (
    PARTNER_NAMES,
    analyze_game_study,
    analyze_study,
    learning_curves,
)
from app.services.auth import COOKIE, COOKIE_MAX_AGE
from app.services.errors import Invalid, ServiceError
from app.services.game import pairs, watch
from app.services.participation import assignment
from app.services.study_analysis import flow, power
from app.services.study_analysis.rules import study_rules

router = APIRouter(prefix="", tags=["admin"], include_in_schema=False)

DESIGN_SLOTS = 12
"""Design rows shown per group on the study page (the design repeats after its cycle)."""
PILOT_MAX = 200
"""Most simulated participants one press of the page's pilot button runs."""
AUDIT_ON_STUDY_PAGE = 20
"""Newest audit lines the study page shows (the audit page and audit.csv have them all)."""


def _page(request: Request, name: str, context: dict[str, Any], status: int = 200) -> Response:
    context = {"missing": list(request.app.state.resources.missing.values()), **context}
    return request.app.state.templates.TemplateResponse(
        request=request,
        name=name,
        context=context,
        status_code=status,
        headers={"Cache-Control": "no-store"},
    )


# --- the study form, generated from StudyCreate ---------------------------------------------


@dataclass(frozen=True)
class FormField:
    """One StudyCreate field as a form control."""

    name: str
    label: str
    widget: str  # text, textarea, number, decimal, select, list, pairs, conditions
    hint: str
    options: tuple[str, ...] = ()
    minimum: int | None = None
    maximum: int | None = None
    kinds: tuple[str, ...] = ()
    """The study kinds the setting applies to (the form hides it for the others); () all."""

    @property
    def input_id(self) -> str:
        return INPUT_IDS.get(self.name, self.name)


LABELS = {
    "trials_per_participant": "Trials per participant",
    "completion_code": "Completion code (fixed scheme)",
    "redirect_url": "Redirect URL (Prolific)",
    "conditions": "Groups: one a line, NAME = baseline or NAME = TEAM_ID (game studies: end a "
    "line with “, adapt” for an agent that learns each participant's words; NAME = people "
    "pairs the group's participants to play each other, “NAME = people, fallback TEAM_ID” "
    "with the team that plays whoever has no partner)",
    "split": "Image split",
    "classes": "Classes (caption studies)",
    "pairs": "Held-out pairs (token studies)",
    "roles": "Roles (game studies)",
    "block_rounds": "Rounds per block (game studies, alternating roles)",
    "candidates": "Pictures per round (game studies)",
    "sigma": "Channel noise σ (game studies)",
    "bonus_per_point": "Bonus per point (game studies)",
    "abandon_after": "Abandoned after (minutes; empty: never give a slot back)",
    "time_filter_sds": "Time filter: SDs around the mean completion time (0: off)",
}
"""Labels where the field name alone says too little; other fields get their name."""
GAME_ONLY = (
    "roles",
    "block_rounds",
    "candidates",
    "sigma",
    "bonus_per_point",
    "max_wait_s",
    "wait_policy",
    "waiting_pay",
    "grace_s",
    "dropout_policy",
)
ANALYSED = ("exclude_pilots", "exclude_duplicates", "time_filter_sds")
"""Exclusion rules of the studies that have an analysis (token and game)."""
KINDS = {
    "attention_checks": ("token", "caption"),
    "exclude_failed_checks": ("token",),
    **dict.fromkeys(ANALYSED, ("token", "game")),
    "classes": ("caption",),
    "pairs": ("token",),
    **dict.fromkeys(GAME_ONLY, ("game",)),
}
"""The settings that apply to some study kinds only; the others apply to every kind."""
INPUT_IDS = {"trials_per_participant": "trials"}
"""Element ids kept from earlier versions of the form (scripts and tests use them)."""
FORMATS = {
    "list": "Comma-separated.",
    "pairs": "Comma-separated ANIMAL-VEHICLE pairs, e.g. cat-truck, dog-automobile.",
}
"""How a list is typed into its text box, by widget."""
LONG_TEXT = 1000
"""Optional text fields allowing more characters than this are text areas."""


def _widget(name: str, field: FieldInfo) -> tuple[str, tuple[str, ...]]:
    annotation = field.annotation
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    optional = isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is (
        typing.Union
    )
    inner = args[0] if optional and len(args) == 1 else annotation
    if name == "conditions":
        return "conditions", ()
    if typing.get_origin(inner) is Literal:
        options = tuple(str(a) for a in typing.get_args(inner))
        # "" leaves the choice to StudyCreate's default (which may depend on other fields).
        return "select", options if field.is_required() else ("", *options)
    if inner is int:
        return "number", ()
    if inner is float:
        return "decimal", ()
    if typing.get_origin(inner) is list:
        (item,) = typing.get_args(inner)
        return ("pairs" if typing.get_origin(item) is tuple else "list"), ()
    longest = max((getattr(m, "max_length", 0) or 0 for m in field.metadata), default=0)
    return ("textarea" if longest > LONG_TEXT else "text"), ()


def _bound(field: FieldInfo, attr: str) -> int | None:
    return next((int(getattr(m, attr)) for m in field.metadata if hasattr(m, attr)), None)


def _form_fields() -> tuple[FormField, ...]:
    fields = []
    for name, field in StudyCreate.model_fields.items():
        widget, options = _widget(name, field)
        fields.append(
            FormField(
                name=name,
                label=LABELS.get(name, name.replace("_", " ").capitalize()),
                widget=widget,
                hint=" ".join(
                    [*(field.description or "").replace("`", "").split(), FORMATS.get(widget, "")]
                ).strip(),
                options=options,
                minimum=_bound(field, "ge"),
                maximum=_bound(field, "le"),
                kinds=KINDS.get(name, ()),
            )
        )
    return tuple(fields)


FORM_FIELDS = _form_fields()
ERROR_LABELS = {f.name: f.label.partition(":")[0] for f in FORM_FIELDS}
"""How an error names a field: the form's label (its first clause)."""


ADAPT = "adapt"
"""What follows a group line's comma to make its agent adapt (game studies)."""
PEOPLE = "people"
"""A group line's source for a group whose participants play each other (game studies)."""
FALLBACK = "fallback"
"""What follows a ``people`` line's comma, before the fallback team's id."""
LINE_FORMS = "NAME = baseline, NAME = TEAM_ID, NAME = people or NAME = people, fallback TEAM_ID"


def _parse_conditions(text: str) -> list[ConditionCreate]:
    """Lines ``NAME = baseline`` or ``NAME = TEAM_ID``, either followed by ``, adapt``, or
    ``NAME = people`` followed by ``, fallback TEAM_ID`` or nothing."""
    conditions = []
    for line in text.splitlines():
        if line.strip():
            try:
                conditions.append(_parse_condition(line.strip()))
            except ValidationError as exc:
                raise Invalid(f"group line {line.strip()!r}: {studies.describe(exc)}") from exc
    return conditions


def _parse_condition(line: str) -> ConditionCreate:
    name, sep, rest = line.partition("=")
    if not sep:
        raise Invalid(f"group line {line!r} must look like {LINE_FORMS}")
    source, comma, flag = (part.strip() for part in rest.partition(","))
    name = name.strip()
    if source == PEOPLE:
        word, _, team = flag.partition(" ")
        if comma and (word != FALLBACK or not team.strip()):
            raise Invalid(
                f"group line {line!r}: after “people,” only “fallback TEAM_ID” may follow"
            )
        return ConditionCreate(name=name, partner="human", fallback=team.strip() or None)
    if comma and flag != ADAPT:
        raise Invalid(f"group line {line!r}: after the comma only {ADAPT!r} may follow")
    adapt = bool(comma)
    if source == "baseline":
        return ConditionCreate(name=name, baseline=True, adapt=adapt)
    return ConditionCreate(name=name, team=source, adapt=adapt)


def condition_line(c: ConditionCreate) -> str:
    """A group as the form's line (the inverse of ``_parse_condition``)."""
    if c.partner == "human":
        return f"{c.name} = {PEOPLE}" + (f", {FALLBACK} {c.fallback}" if c.fallback else "")
    return f"{c.name} = {'baseline' if c.baseline else c.team}{', adapt' if c.adapt else ''}"


def _parse_pairs(text: str) -> list[tuple[str, str]]:
    """``cat-truck, dog-automobile`` -> [("cat", "truck"), ("dog", "automobile")]."""
    pairs = []
    for item in text.replace("\n", ",").split(","):
        if item.strip():
            animal, _, vehicle = item.strip().partition("-")
            pairs.append((animal.strip(), vehicle.strip()))
    return pairs


def spec_args(form: dict[str, str]) -> dict[str, Any]:
    """The StudyCreate arguments a submitted study form gives; empty fields take defaults.

    Raises: Invalid for a number or a group line that cannot be read.
    """
    args: dict[str, Any] = {}
    for f in FORM_FIELDS:
        if f.name not in form:
            continue
        raw = form[f.name]
        value = raw.strip()
        if f.widget == "conditions":
            args[f.name] = _parse_conditions(raw)
        elif not value:
            if f.widget in ("text", "textarea"):  # cleared: no value (or "", refused if required)
                args[f.name] = None if not StudyCreate.model_fields[f.name].is_required() else ""
        elif f.widget == "number":
            try:
                args[f.name] = int(value)
            except ValueError as exc:
                raise Invalid(f"{f.label.lower()} must be a whole number, got {value!r}") from exc
        elif f.widget == "decimal":
            try:
                args[f.name] = float(value)
            except ValueError as exc:
                raise Invalid(f"{f.label.lower()} must be a number, got {value!r}") from exc
        elif f.widget == "list":
            args[f.name] = [v.strip() for v in value.split(",") if v.strip()]
        elif f.widget == "pairs":
            args[f.name] = _parse_pairs(value)
        else:  # browsers send a text area's line breaks as CRLF
            args[f.name] = value.replace("\r\n", "\n")
    return args


def form_values(spec: StudyCreate) -> dict[str, str]:
    """A study's settings as the form shows them (the inverse of ``spec_args``)."""
    values: dict[str, str] = {}
    for f in FORM_FIELDS:
        value = getattr(spec, f.name, None)
        if f.widget == "conditions":
            values[f.name] = "\n".join(condition_line(c) for c in value or [])
        elif f.widget == "pairs":
            values[f.name] = ", ".join(f"{a}-{v}" for a, v in value or [])
        elif f.widget == "list":
            values[f.name] = ", ".join(value or [])
        else:
            values[f.name] = "" if value is None else str(value)
    return values


def _defaults() -> dict[str, str]:
    """The new-study form: StudyCreate's defaults; choices left to StudyCreate stay blank."""
    values = form_values(StudyCreate.model_construct(name="", kind="token"))
    blank = {f.name: "" for f in FORM_FIELDS if f.widget == "select" and "" in f.options}
    return {**values, **blank}


def setting_rows(spec: StudyCreate) -> list[tuple[FormField, str]]:
    """Every setting but the groups (a table of their own) with its value as text."""
    shown = form_values(spec)
    return [(f, shown[f.name]) for f in FORM_FIELDS if f.widget != "conditions"]


async def _form(request: Request) -> dict[str, str]:
    """The submitted form's text fields."""
    form = await request.form()
    return {k: v for k, v in form.items() if isinstance(v, str)}


FormDep = Annotated[dict[str, str], Depends(_form)]


# --- login ---------------------------------------------------------------------------------


@router.get("/")
def home(request: Request) -> Response:
    """The service's front page: what is installed, what is missing and how to fix it."""
    return _page(request, "home.html", {"health": request.app.state.resources.health()})


@router.get("/admin/login")
def login_page(request: Request) -> Response:
    return _page(request, "login.html", {})


@router.post("/admin/login")
def login(
    request: Request,
    session: SessionDep,
    secrets: SecretsDep,
    name: Annotated[str, Form()] = "",
    password: Annotated[str, Form()] = "",
    token: Annotated[str, Form()] = "",
) -> Response:
    """A user name and password, or (break-glass) the admin token. Failures count against
    the client and, for a name, against that user: a guesser spreading over addresses
    still waits, and the answer is the same for a wrong password and an unknown name."""
    throttle = request.app.state.login_throttle
    name = name.strip()[:64]
    counted = [throttle_key(request, secrets)] + ([f"user:{name.lower()}"] if name else [])
    if wait := max(throttle.retry_after(c) for c in counted):
        error = f"too many failed logins; try again in {wait} s"
        response = _page(request, "login.html", {"error": error, "name": name}, 429)
        response.headers["Retry-After"] = str(wait)
        return response
    address = client_address(request)
    who: Principal | None
    if token.strip():
        who = BREAK_GLASS if secrets.check_token(token.strip()) else None
        claimed, error = BREAK_GLASS.name, "that token is not the admin token"
    else:
        user = users.check_login(session, name, password)
        who = users.principal(user) if user is not None else None
        claimed, error = name or "(no name)", "wrong user name or password"
    if who is None:
        for c in counted:
            throttle.fail(c)
        audit.record(session, Principal(None, claimed, "", address), "login_failed")
        return _page(request, "login.html", {"error": error, "name": name}, 401)
    for c in counted:
        throttle.succeed(c)
    audit.record(session, who.at(address), "login")
    response = RedirectResponse("/admin", status_code=303)
    cookie = auth.open_session(session, secrets, who.user_id)
    set_private_cookie(request, response, COOKIE, cookie, COOKIE_MAX_AGE)
    remember_device(request, response, secrets)
    return response


@router.post("/admin/logout")
def logout(request: Request, session: SessionDep, secrets: SecretsDep) -> Response:
    if cookie := request.cookies.get(COOKIE):
        if who := authenticate(request, secrets).who:
            audit.record(session, who, "logout")
        auth.close_session(session, cookie)
    return login_redirect()


# --- the studies list and the new-study form ------------------------------------------------


def _dashboard(
    request: Request,
    session: Any,
    res: Any,
    form: dict[str, str],
    who: Principal,
    error: str | None = None,
    status: int = 200,
    key_message: str | None = None,
    new_key: str | None = None,
) -> Response:
    archived = _flag(request.query_params.get("archived"))
    listed = membership.list_studies(session, who, archived)
    rows = [(s, studies.counts(session, s)) for s in listed]
    context = {
        "who": who,
        "rows": rows,
        "archived": archived,
        "deleted": request.query_params.get("deleted"),
        "fields": FORM_FIELDS,
        "form": form,
        "token_teams": studies.token_teams(res),
        "game_teams": studies.game_teams(res),
        "game_metrics": studies.GAME_METRICS,
        "token_metrics": studies.TOKEN_METRICS,
        "error": error,
        "api_access": request.app.state.settings.api_access,
        "api_keys": api_keys.list_keys(session) if who.writes else [],
        "key_message": key_message,
        "new_key": new_key,
    }
    return _page(request, "admin_index.html", context, status)


@router.get("/admin")
def dashboard(
    request: Request, session: SessionDep, who: UserPageDep, res: ResourcesDep
) -> Response:
    return _dashboard(request, session, res, _defaults(), who)


@router.post("/admin/studies")
def create_from_form(
    request: Request, session: SessionDep, who: WriterPageDep, res: ResourcesDep, form: FormDep
) -> Response:
    try:
        study = audited.create_study(session, StudyCreate(**spec_args(form)), res, who)
    except ValidationError as exc:
        error = studies.describe(exc, ERROR_LABELS)
        return _dashboard(request, session, res, form, who, error, 422)
    except ServiceError as exc:
        return _dashboard(request, session, res, form, who, str(exc), exc.status)
    request.app.state.open_studies.forget()
    return RedirectResponse(f"/admin/studies/{study.id}", status_code=303)


@router.post("/admin/api-keys")
def create_api_key(
    request: Request, session: SessionDep, who: WriterPageDep, res: ResourcesDep, form: FormDep
) -> Response:
    """A new API key, shown on the page this once."""
    try:
        _, key = api_keys.create_key(session, form.get("label", ""))
    except ServiceError as exc:
        return _dashboard(
            request, session, res, _defaults(), who, key_message=str(exc), status=exc.status
        )
    return _dashboard(request, session, res, _defaults(), who, new_key=key)


@router.post("/admin/api-keys/{key_id}/revoke")
def revoke_api_key(
    key_id: str, request: Request, session: SessionDep, who: WriterPageDep, res: ResourcesDep
) -> Response:
    try:
        api_keys.revoke_key(session, key_id)
    except ServiceError as exc:
        return _dashboard(
            request, session, res, _defaults(), who, key_message=str(exc), status=exc.status
        )
    request.app.state.api_keys.forget(key_id)
    return RedirectResponse("/admin#api-keys", status_code=303)


# --- one study ------------------------------------------------------------------------------


def _study_context(
    request: Request,
    session: Any,
    res: Any,
    study: Any,
    who: Principal,
    include_pilot: bool = False,
) -> dict[str, Any]:
    spec = studies.spec_of(study)
    most = membership.allowed(session, who, study)
    context: dict[str, Any] = {
        "study": study,
        "who": who,
        "can_edit": most is not None and most >= Need.EDIT,
        "can_manage": most == Need.MANAGE,
        "owner": study.owner.name if study.owner else None,
        "members": membership.members(session, study),
        "audit_lines": audit.entries(session, study.id, AUDIT_ON_STUDY_PAGE),
        "describe": audit.describe,
        "settings": setting_rows(spec),
        "fields": FORM_FIELDS,
        "form": form_values(spec),
        "editable": not studies.started_participants(session, study),
        "include_pilot": include_pilot,
        "counts": studies.counts(session, study, include_pilot),
        "entry": str(request.url_for("entry", slug=study.slug)),
        "token_teams": studies.token_teams(res),
        "game_teams": studies.game_teams(res),
        "game_metrics": studies.GAME_METRICS,
        "token_metrics": studies.TOKEN_METRICS,
        "caption_teams": studies.caption_teams(res),
        "pilot_teams": _pilot_teams(study, res),
        "pilot_max": PILOT_MAX,
    }
    if study.has_people:
        context["live_games"] = watch.live_games(session, study, include_pilot)
    context["slot_history"] = history = assignment.slot_history(session, study)
    try:
        slots = max(DESIGN_SLOTS, assignment.slots_in_use(history))
        context["plan"] = design.plan(study, res, slots)
    except ServiceError as exc:
        context["plan_error"] = str(exc)
    return context


def _pilot_teams(study: Any, res: Any) -> list[studies.TeamChoice]:
    """The teams the pilot menu offers: those a pilot of this study runs with."""
    if study.kind not in ("token", "game"):
        return []
    choices = studies.token_teams(res) if study.kind == "token" else studies.game_teams(res)
    return [t for t in choices if pilot.can_listen(study, res, t.id)]


def _flag(value: str | None) -> bool:
    return (value or "").lower() in ("1", "true", "on", "yes")


@router.get("/admin/studies/{study_id}")
def study_page(
    study: ReadStudyPage,
    request: Request,
    session: SessionDep,
    who: UserPageDep,
    res: ResourcesDep,
    baseline: str | None = None,
    exclude: Annotated[list[str], Query()] = [],  # noqa: B006 - FastAPI query list default
    time_filter: str | None = None,
    drop_failed_checks: bool | None = None,
    include_pilot: str | None = None,
    include_partial: bool = False,
    recommend_n: bool = False,
    block_rounds: int | None = None,
    piloted: int | None = None,
    edited: bool = False,
    released: int | None = None,
    copied: int | None = None,
    cleared: int | None = None,
) -> Response:
    pilots = _flag(include_pilot)
    context = _study_context(request, session, res, study, who, pilots)
    # The study's exclusion rules, unless the analysis form chose otherwise.
    chosen_filter = None if time_filter is None else time_filter != "off"
    rules = study_rules(study, pilots, chosen_filter, drop_failed_checks)
    context.update(
        baseline=baseline,
        exclude=exclude,
        time_filter="on" if rules.time_sds else "off",
        drop_failed_checks=rules.failed_checks,
        include_partial=include_partial,
        piloted=piloted,
        edited=edited,
        released=released,
        copied=copied,
        cleared=cleared,
        primary_text=clustered.text,
        chi_text=analysis.chi_text,
        slope_text=game_analysis.clustered_slope_text,
        paper_test=clustered.PAPER,
        primary_test=clustered.PRIMARY,
        rule_titles=exclusion.RULE_TITLES,
    )
    # Like a game study's, a token study's analysis shows by itself once there are answers
    # (the first group the baseline where there are several); an empty baseline means "no
    # comparison".
    answered = any(g.responses for g in context["counts"].groups.values())
    if study.kind == "token" and baseline is None and answered:
        baseline = study.conditions[0].name if len(study.conditions) > 1 else ""
        context["baseline"] = baseline
    if study.kind == "token" and baseline is not None:
        try:
            result, cfg, chart = analyze_study(
                session, study, baseline or None, tuple(exclude), rules, include_partial
            )
            context.update(result=result, chart=chart, cfg=cfg)
        except ServiceError as exc:
            context["analysis_error"] = str(exc)
    # A game study's analysis needs no choice to run: it shows once rounds are played.
    if study.kind == "game" and any(g.responses for g in context["counts"].groups.values()):
        try:
            rounds, rounds_cfg = analyze_game_study(
                session, study, baseline or None, tuple(exclude), rules, block_rounds,
                include_partial,
            )  # fmt: skip
            context.update(
                rounds=rounds,
                rounds_cfg=rounds_cfg,
                curves=learning_curves(rounds),
                partner_names=PARTNER_NAMES,
            )
        except ServiceError as exc:
            context["analysis_error"] = str(exc)
    if study.kind in ("token", "game"):
        context.update(
            _flow_and_power(session, study, rules, baseline, include_partial, recommend_n)
        )
        recommend = request.url.include_query_params(recommend_n="true")
        context["recommend_url"] = f"{recommend}#power-heading"
    return _page(request, "admin_study.html", context)


def _flow_and_power(
    session: Session,
    study: Study,
    rules: Rules,
    baseline: str | None,
    include_partial: bool,
    recommend_n: bool,
) -> dict[str, Any]:
    """The page's participant flow and the power of its first comparison at the current N
    (or why not); ``recommend_n``: also the N for 80% and 90% power, seconds of simulation,
    so only when asked."""
    context: dict[str, Any] = {"flow": flow.study_flow(session, study, rules, include_partial)}
    try:
        context["power"] = power.power_of(
            session,
            study,
            rules,
            baseline=baseline or None,
            reps=power.PAGE_REPS,
            recommend=recommend_n,
        )
    except ServiceError as exc:
        context["power_error"] = str(exc)
    return context


@router.get("/admin/studies/{study_id}/live")
def live_games_fragment(
    study: ReadStudyPage,
    request: Request,
    session: SessionDep,
    include_pilot: str | None = None,
) -> Response:
    """The study page's lobby-and-pairs section alone (static/admin.js refreshes it)."""
    games = watch.live_games(session, study, _flag(include_pilot))
    context = {"study": study, "live_games": games, "include_pilot": _flag(include_pilot)}
    return _page(request, "_live_games.html", context)


@router.post("/admin/studies/{study_id}/release")
def release_everyone(study: EditStudyPage, request: Request, session: SessionDep) -> Response:
    """Release everyone waiting in the lobby (the page's button)."""
    released = pairs.release_everyone(session, study)
    return RedirectResponse(f"/admin/studies/{study.id}?released={released}#live", status_code=303)


@router.post("/admin/studies/{study_id}/settings")
def edit_settings(
    study: EditStudyPage,
    request: Request,
    session: SessionDep,
    who: UserPageDep,
    res: ResourcesDep,
    form: FormDep,
) -> Response:
    """Change the settings of a study nobody has started (the page's settings form)."""
    try:
        audited.update_study(session, study, spec_args(form), res, who, ERROR_LABELS)
    except ServiceError as exc:
        session.rollback()
        context = _study_context(request, session, res, study, who)
        context.update(form=form, edit_error=str(exc))
        return _page(request, "admin_study.html", context, exc.status)
    request.app.state.open_studies.forget()
    return RedirectResponse(f"/admin/studies/{study.id}?edited=true", status_code=303)


@router.post("/admin/studies/{study_id}/pilot")
def run_pilot(
    study: EditStudyPage,
    request: Request,
    session: SessionDep,
    who: UserPageDep,
    res: ResourcesDep,
    form: FormDep,
) -> Response:
    """Run simulated participants through the study (``protocomm pilot`` from the page)."""
    try:
        n = int(form.get("participants", "").strip() or 0)
        seed = int(form.get("seed", "").strip() or 0)
    except ValueError:
        n = seed = -1
    try:
        if not 1 <= n <= PILOT_MAX or seed < 0:
            raise Invalid(
                f"a pilot from this page runs 1 to {PILOT_MAX} participants with a seed of 0 "
                "or more; use `protocomm pilot` for more"
            )
        report = audited.run_pilot(session, study, res, n, form.get("team") or None, seed, who)
    except ServiceError as exc:
        session.rollback()
        context = _study_context(request, session, res, study, who, include_pilot=True)
        context["pilot_error"] = str(exc)
        return _page(request, "admin_study.html", context, exc.status)
    url = f"/admin/studies/{study.id}?include_pilot=true&piloted={report.participants}#counts"
    return RedirectResponse(url, status_code=303)


@router.post("/admin/studies/{study_id}/status")
def study_status(
    study: EditStudyPage,
    request: Request,
    session: SessionDep,
    who: UserPageDep,
    status: Annotated[str, Form()] = "",  # optional so a missing login redirects, not 422
) -> Response:
    audited.set_status(session, study, status, who)
    request.app.state.open_studies.forget()
    return RedirectResponse(f"/admin/studies/{study.id}", status_code=303)


def _life_refused(
    request: Request, session: Any, res: Any, study: Any, who: Principal, exc: ServiceError
) -> Response:
    """The study page again, saying why a duplicate or a delete was refused."""
    context = _study_context(request, session, res, study, who)
    context["life_error"] = str(exc)
    return _page(request, "admin_study.html", context, exc.status)


@router.post("/admin/studies/{study_id}/duplicate")
def duplicate_study(
    study: EditStudyPage,
    request: Request,
    session: SessionDep,
    who: UserPageDep,
    res: ResourcesDep,
) -> Response:
    """A copy of the study (a new slug, no participants), opened at its settings form."""
    try:
        copy = audited.duplicate_study(session, study, res, who)
    except ServiceError as exc:
        return _life_refused(request, session, res, study, who, exc)
    request.app.state.open_studies.forget()
    return RedirectResponse(f"/admin/studies/{copy.id}?copied={study.id}#edit", status_code=303)


@router.post("/admin/studies/{study_id}/archive")
def archive_study(
    study: EditStudyPage, session: SessionDep, who: UserPageDep, form: FormDep
) -> Response:
    """Archive the study (off the list, data kept) or, with ``archived=false``, restore it."""
    archived = _flag(form.get("archived", "true"))
    audited.archive_study(session, study, archived, who)
    return RedirectResponse(f"/admin/studies/{study.id}", status_code=303)


@router.post("/admin/studies/{study_id}/delete")
def delete_study(
    study: ManageStudyPage,
    request: Request,
    session: SessionDep,
    who: UserPageDep,
    res: ResourcesDep,
    form: FormDep,
) -> Response:
    """Delete the study and all its data, once its name was typed to confirm."""
    name = study.name
    try:
        audited.delete_study(session, study, form.get("confirm", ""), who)
    except ServiceError as exc:
        return _life_refused(request, session, res, study, who, exc)
    request.app.state.open_studies.forget()
    return RedirectResponse(f"/admin?{urlencode({'deleted': name})}", status_code=303)


@router.post("/admin/studies/{study_id}/clear-pilots")
def clear_pilots(study: EditStudyPage, session: SessionDep, who: UserPageDep) -> Response:
    """Delete the study's pilot runs, its settings unchanged."""
    cleared = audited.clear_pilots(session, study, who)
    return RedirectResponse(f"/admin/studies/{study.id}?cleared={cleared}#pilot", status_code=303)


@router.post("/admin/studies/{study_id}/evaluate")
def evaluate_team(
    study: ReadStudyPage,
    request: Request,
    session: SessionDep,
    who: UserPageDep,
    res: ResourcesDep,
    form: FormDep,
) -> Response:
    """Evaluate a listener team with this caption study's labels; shows the scores and
    which captions were used."""
    context = _study_context(request, session, res, study, who)
    team = form.get("team", "")
    pilots, failed = _flag(form.get("include_pilot")), _flag(form.get("include_failed_checks"))
    context.update(eval_team=team, eval_pilots=pilots, eval_failed=failed)
    try:
        evaluated = loop.evaluate_captions(session, study, res, team, 500, 0, pilots, failed)
        context["scores"] = evaluated.scores
        context["eval_comparison"] = clustered.text(evaluated.caption_in_vs_out)
        context["eval_used"] = evaluated.used
    except ServiceError as exc:
        context["eval_error"] = str(exc)
    return _page(request, "admin_study.html", context)
