"""Experimenters' pages behind the admin login: studies, live counts, exports, analysis."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Form, Query, Request
from fastapi.responses import RedirectResponse, Response
from pydantic import ValidationError

from app.deps import ResourcesDep, SecretsDep, SessionDep, is_admin
from app.schemas import ConditionCreate, StudyCreate
from app.services import loop, studies
from app.services.analysis_view import analyse_study
from app.services.auth import COOKIE, COOKIE_MAX_AGE
from app.services.errors import Invalid, ServiceError

router = APIRouter(prefix="", tags=["admin"], include_in_schema=False)


def _page(request: Request, name: str, context: dict[str, Any], status: int = 200) -> Response:
    context = {"missing": list(request.app.state.resources.missing.values()), **context}
    return request.app.state.templates.TemplateResponse(
        request=request,
        name=name,
        context=context,
        status_code=status,
        headers={"Cache-Control": "no-store"},
    )


def _login_redirect() -> Response:
    return RedirectResponse("/admin/login", status_code=303)


@router.get("/")
def home(request: Request) -> Response:
    """The service's front page: what is installed, what is missing and how to fix it."""
    return _page(request, "home.html", {"health": request.app.state.resources.health()})


@router.get("/admin/login")
def login_page(request: Request) -> Response:
    return _page(request, "login.html", {})


@router.post("/admin/login")
def login(request: Request, secrets: SecretsDep, token: Annotated[str, Form()] = "") -> Response:
    throttle = request.app.state.login_throttle
    client = request.client.host if request.client else "unknown"
    if wait := throttle.retry_after(client):
        error = f"too many failed logins; try again in {wait} s"
        response = _page(request, "login.html", {"error": error}, 429)
        response.headers["Retry-After"] = str(wait)
        return response
    if not secrets.check_token(token.strip()):
        throttle.fail(client)
        return _page(request, "login.html", {"error": "that token is not the admin token"}, 401)
    throttle.succeed(client)
    response = RedirectResponse("/admin", status_code=303)
    response.set_cookie(
        COOKIE,
        secrets.admin_cookie(),
        max_age=COOKIE_MAX_AGE,
        httponly=True,
        samesite="strict",
        secure=request.url.scheme == "https",
    )
    return response


@router.post("/admin/logout")
def logout() -> Response:
    response = RedirectResponse("/admin/login", status_code=303)
    response.delete_cookie(COOKIE)
    return response


@router.get("/admin")
def dashboard(
    request: Request, session: SessionDep, secrets: SecretsDep, res: ResourcesDep
) -> Response:
    if not is_admin(request, secrets):
        return _login_redirect()
    rows = [(s, studies.counts(session, s)) for s in studies.list_studies(session)]
    return _page(
        request, "admin_index.html", {"rows": rows, "teams": sorted(res.teams), "form": {}}
    )


def _parse_conditions(text: str) -> list[ConditionCreate]:
    """Lines ``NAME = baseline`` or ``NAME = TEAM_ID``."""
    conditions = []
    for line in text.splitlines():
        if not line.strip():
            continue
        name, sep, source = line.partition("=")
        if not sep:
            raise Invalid(
                f"condition line {line.strip()!r} must look like NAME = baseline or NAME = TEAM_ID"
            )
        source = source.strip()
        if source == "baseline":
            conditions.append(ConditionCreate(name=name.strip(), baseline=True))
        else:
            conditions.append(ConditionCreate(name=name.strip(), team=source))
    return conditions


def _parse_pairs(text: str) -> list[tuple[str, str]]:
    """``cat-truck, dog-automobile`` -> [("cat", "truck"), ("dog", "automobile")]."""
    pairs = []
    for item in text.replace("\n", ",").split(","):
        if item.strip():
            animal, _, vehicle = item.strip().partition("-")
            pairs.append((animal.strip(), vehicle.strip()))
    return pairs


@router.post("/admin/studies")
def create_from_form(
    request: Request,
    session: SessionDep,
    secrets: SecretsDep,
    res: ResourcesDep,
    name: Annotated[str, Form()] = "",
    kind: Annotated[str, Form()] = "token",
    trials: Annotated[int, Form()] = 10,
    attention_checks: Annotated[int, Form()] = 0,
    completion_code: Annotated[str, Form()] = "",
    redirect_url: Annotated[str, Form()] = "",
    conditions: Annotated[str, Form()] = "",
    pairs: Annotated[str, Form()] = "",
    classes: Annotated[str, Form()] = "",
    split: Annotated[str, Form()] = "",
    seed: Annotated[int, Form()] = 0,
) -> Response:
    if not is_admin(request, secrets):
        return _login_redirect()
    form = _form_values(locals())
    try:
        spec_args: dict[str, Any] = {
            "name": name,
            "kind": kind,
            "trials_per_participant": trials,
            "attention_checks": attention_checks,
            "completion_code": completion_code.strip() or None,
            "redirect_url": redirect_url.strip() or None,
            "conditions": _parse_conditions(conditions),
            "seed": seed,
        }
        if pairs.strip():
            spec_args["pairs"] = _parse_pairs(pairs)
        if classes.strip():
            spec_args["classes"] = [c.strip() for c in classes.split(",") if c.strip()]
        if split.strip():
            spec_args["split"] = split.strip()
        study = studies.create_study(session, StudyCreate(**spec_args), res)
    except ValidationError as exc:
        error = "; ".join(str(e["msg"]).removeprefix("Value error, ") for e in exc.errors())
        return _form_error(request, session, res, error, form)
    except ServiceError as exc:
        return _form_error(request, session, res, str(exc), form)
    return RedirectResponse(f"/admin/studies/{study.id}", status_code=303)


def _form_values(values: dict[str, Any]) -> dict[str, Any]:
    """The submitted form fields, to refill the form after an error."""
    skip = {"request", "session", "secrets", "res"}
    return {k: v for k, v in values.items() if k not in skip}


def _form_error(
    request: Request, session: Any, res: Any, error: str, form: dict[str, Any]
) -> Response:
    rows = [(s, studies.counts(session, s)) for s in studies.list_studies(session)]
    return _page(
        request,
        "admin_index.html",
        {"rows": rows, "teams": sorted(res.teams), "error": error, "form": form},
        422,
    )


def _study_context(request: Request, session: Any, res: Any, study: Any) -> dict[str, Any]:
    return {
        "study": study,
        "counts": studies.counts(session, study),
        "entry": str(request.url_for("entry", slug=study.slug)),
        "caption_teams": [t.id for t in res.teams.values() if t.embedder == "bert" and t.lexicon],
    }


@router.get("/admin/studies/{study_id}")
def study_page(
    study_id: int,
    request: Request,
    session: SessionDep,
    secrets: SecretsDep,
    res: ResourcesDep,
    baseline: str | None = None,
    exclude: Annotated[list[str], Query()] = [],  # noqa: B006 - FastAPI query list default
    time_filter: str = "on",
    drop_failed_checks: bool = False,
) -> Response:
    if not is_admin(request, secrets):
        return _login_redirect()
    study = studies.get_study(session, study_id)
    context = _study_context(request, session, res, study)
    context.update(
        baseline=baseline,
        exclude=exclude,
        time_filter=time_filter,
        drop_failed_checks=drop_failed_checks,
    )
    if study.kind == "token" and baseline:
        try:
            result, cfg, chart = analyse_study(
                session,
                study,
                baseline,
                tuple(exclude),
                3.0 if time_filter == "on" else None,
                drop_failed_checks=drop_failed_checks,
            )
            context.update(result=result, chart=chart, cfg=cfg)
        except ServiceError as exc:
            context["analysis_error"] = str(exc)
    return _page(request, "admin_study.html", context)


@router.post("/admin/studies/{study_id}/status")
def study_status(
    study_id: int,
    request: Request,
    session: SessionDep,
    secrets: SecretsDep,
    status: Annotated[str, Form()] = "",  # optional so a missing login redirects, not 422
) -> Response:
    if not is_admin(request, secrets):
        return _login_redirect()
    studies.set_status(session, studies.get_study(session, study_id), status)
    return RedirectResponse(f"/admin/studies/{study_id}", status_code=303)


@router.post("/admin/studies/{study_id}/evaluate")
def evaluate_team(
    study_id: int,
    request: Request,
    session: SessionDep,
    secrets: SecretsDep,
    res: ResourcesDep,
    team: Annotated[str, Form()] = "",  # optional so a missing login redirects, not 422
) -> Response:
    """Evaluate a listener team with this caption study's labels; shows the scores."""
    if not is_admin(request, secrets):
        return _login_redirect()
    study = studies.get_study(session, study_id)
    context = _study_context(request, session, res, study)
    context["eval_team"] = team
    try:
        context["scores"] = loop.evaluate_team(session, study, res, team)
    except ServiceError as exc:
        context["eval_error"] = str(exc)
    return _page(request, "admin_study.html", context)
