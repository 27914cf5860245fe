"""Accounts on the admin pages and the API: users (admins), one's own account and personal
tokens, study members (the owner's), and the audit trail (admins; a study's, its owner)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import RedirectResponse, Response
from pydantic import BaseModel, ConfigDict, Field

from app.deps import (
    AdminDep,
    AdminPageDep,
    ManageStudy,
    ManageStudyPage,
    ReadStudy,
    SessionDep,
    UserDep,
    UserPageDep,
)
from app.models import AuditEntry, Study, User, UserToken
from app.schemas import UtcDatetime
from app.services.accounts import audit, membership, tokens, users
from app.services.accounts.principal import ROLES, Principal
from app.services.errors import Invalid, NotFound, ServiceError
from app.services.studies import MAX_ID

router = APIRouter(prefix="", tags=["accounts"])
pages = APIRouter(prefix="/admin", include_in_schema=False)


def _page(request: Request, name: str, context: dict[str, Any], status: int = 200) -> Response:
    return request.app.state.templates.TemplateResponse(
        request=request,
        name=name,
        context=context,
        status_code=status,
        headers={"Cache-Control": "no-store"},
    )


async def _form(request: Request) -> dict[str, str]:
    form = await request.form()
    return {k: v for k, v in form.items() if isinstance(v, str)}


FormDep = Annotated[dict[str, str], Depends(_form)]


def _csv(body: str, filename: str) -> Response:
    return Response(
        body,
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )


def _user_of(who: Principal) -> int:
    if who.user_id is None:
        raise Invalid(
            "the admin token has no account of its own: log in with a user name to manage "
            "your tokens and password"
        )
    return who.user_id


# --- users (admins) -------------------------------------------------------------------------


def _users_page(
    request: Request,
    session: Any,
    who: Principal,
    error: str | None = None,
    notice: str | None = None,
    status: int = 200,
) -> Response:
    context = {
        "who": who,
        "users": users.list_users(session),
        "roles": ROLES,
        "error": error,
        "notice": notice,
    }
    return _page(request, "users.html", context, status)


@pages.get("/users")
def users_page(request: Request, session: SessionDep, who: AdminPageDep) -> Response:
    return _users_page(request, session, who)


@pages.post("/users")
def add_user(request: Request, session: SessionDep, who: AdminPageDep, form: FormDep) -> Response:
    try:
        user = users.create_user(
            session, form.get("name", "").strip(), form.get("password", ""), form.get("role", "")
        )
    except ServiceError as exc:
        return _users_page(request, session, who, str(exc), status=exc.status)
    audit.record(session, who, "user_created", user=user.name, role=user.role)
    return _users_page(request, session, who, notice=f"{user.name} can log in now.")


USER_CHANGES = ("role", "disable", "enable", "password")


@pages.post("/users/{user_id}/{change}")
def change_user(
    user_id: int,
    change: str,
    request: Request,
    session: SessionDep,
    who: AdminPageDep,
    form: FormDep,
) -> Response:
    """Change a user's role, disable or enable them, or set a new password."""
    try:
        if change not in USER_CHANGES:
            raise NotFound(f"a user's changes are {', '.join(USER_CHANGES)}, not {change!r}")
        user = users.get_user(session, user_id)
        notice = apply_change(session, who, user, change, form)
    except ServiceError as exc:
        session.rollback()
        return _users_page(request, session, who, str(exc), status=exc.status)
    return _users_page(request, session, who, notice=notice)


def apply_change(
    session: Any, who: Principal, user: User, change: str, form: dict[str, str]
) -> str:
    """Make one of USER_CHANGES, audited; returns what happened, as a sentence."""
    if change == "role":
        old = user.role
        users.set_role(session, user, form.get("role", ""))
        audit.record(session, who, "user_role_changed", user=user.name, old=old, new=user.role)
        return f"{user.name} is now {user.role}."
    if change == "disable":
        users.disable_user(session, user)
        audit.record(session, who, "user_disabled", user=user.name)
        return f"{user.name} is disabled: their sessions and tokens stopped."
    if change == "enable":
        users.enable_user(session, user)
        audit.record(session, who, "user_enabled", user=user.name)
        return f"{user.name} can log in again."
    users.reset_password(session, user, form.get("password", ""))
    audit.record(session, who, "password_changed", user=user.name)
    return f"{user.name} has a new password; their sessions ended."


# --- one's own account: password and personal tokens ---------------------------------------


def _account_page(
    request: Request,
    session: Any,
    who: Principal,
    error: str | None = None,
    new_token: str | None = None,
    status: int = 200,
) -> Response:
    context = {
        "who": who,
        "tokens": tokens.list_tokens(session, who.user_id) if who.user_id is not None else [],
        "is_live": tokens.is_live,
        "default_days": tokens.DEFAULT_DAYS,
        "max_days": tokens.MAX_DAYS,
        "error": error,
        "new_token": new_token,
    }
    return _page(request, "account.html", context, status)


@pages.get("/account")
def account_page(request: Request, session: SessionDep, who: UserPageDep) -> Response:
    return _account_page(request, session, who)


def _days(text: str) -> int:
    try:
        return int(text.strip() or tokens.DEFAULT_DAYS)
    except ValueError as exc:
        raise Invalid(f"a token's expiry is a whole number of days, got {text!r}") from exc


def create_token(session: Any, who: Principal, name: str, days: int) -> tuple[UserToken, str]:
    row, token = tokens.create_token(session, users.get_user(session, _user_of(who)), name, days)
    audit.record(session, who, "token_created", token=row.name, token_id=row.id, days=days)
    return row, token


def revoke_token(session: Any, who: Principal, token_id: int) -> None:
    row = tokens.revoke_token(session, _user_of(who), token_id)
    audit.record(session, who, "token_revoked", token=row.name, token_id=row.id)


@pages.post("/account/tokens")
def add_token(request: Request, session: SessionDep, who: UserPageDep, form: FormDep) -> Response:
    """A new personal token, shown on the page this once."""
    try:
        _, token = create_token(session, who, form.get("name", ""), _days(form.get("days", "")))
    except ServiceError as exc:
        return _account_page(request, session, who, str(exc), status=exc.status)
    return _account_page(request, session, who, new_token=token)


@pages.post("/account/tokens/{token_id}/revoke")
def revoke_token_page(
    token_id: int, request: Request, session: SessionDep, who: UserPageDep
) -> Response:
    try:
        revoke_token(session, who, token_id)
    except ServiceError as exc:
        return _account_page(request, session, who, str(exc), status=exc.status)
    return RedirectResponse("/admin/account#tokens", status_code=303)


@pages.post("/account/password")
def change_password(
    request: Request, session: SessionDep, who: UserPageDep, form: FormDep
) -> Response:
    """A new password, once the current one is given; every session ends (this one too)."""
    try:
        user = users.get_user(session, _user_of(who))
        if users.check_login(session, user.name, form.get("current", "")) is None:
            raise Invalid("the current password is not right")
        users.reset_password(session, user, form.get("password", ""))
    except ServiceError as exc:
        return _account_page(request, session, who, str(exc), status=exc.status)
    audit.record(session, who, "password_changed", user=user.name)
    return RedirectResponse("/admin/login", status_code=303)


# --- study members (the owner's) ------------------------------------------------------------


def add_member_audited(session: Any, who: Principal, study: Study, name: str) -> User:
    user = users.find_user(session, name.strip())
    membership.add_member(session, study, user)
    audit.record(session, who, "member_added", study.id, user=user.name)
    return user


def remove_member_audited(session: Any, who: Principal, study: Study, user_id: int) -> None:
    user = users.get_user(session, user_id)
    membership.remove_member(session, study, user)
    audit.record(session, who, "member_removed", study.id, user=user.name)


def _members_refused(request: Request, study: Any, exc: ServiceError) -> Response:
    return _page(
        request,
        "error.html",
        {"message": f"{exc} (back to the study: /admin/studies/{study.id})", "title": exc.title},
        exc.status,
    )


@pages.post("/studies/{study_id}/members")
def add_member(
    study: ManageStudyPage,
    request: Request,
    session: SessionDep,
    who: UserPageDep,
    form: FormDep,
) -> Response:
    try:
        add_member_audited(session, who, study, form.get("name", ""))
    except ServiceError as exc:
        return _members_refused(request, study, exc)
    return RedirectResponse(f"/admin/studies/{study.id}#members", status_code=303)


@pages.post("/studies/{study_id}/members/{user_id}/remove")
def remove_member(
    study: ManageStudyPage, user_id: int, request: Request, session: SessionDep, who: UserPageDep
) -> Response:
    try:
        remove_member_audited(session, who, study, user_id)
    except ServiceError as exc:
        return _members_refused(request, study, exc)
    return RedirectResponse(f"/admin/studies/{study.id}#members", status_code=303)


# --- the audit trail ------------------------------------------------------------------------


@pages.get("/audit")
def audit_page(request: Request, session: SessionDep, who: AdminPageDep) -> Response:
    context = {"who": who, "lines": audit.entries(session), "describe": audit.describe}
    return _page(request, "audit.html", context)


# Reading the trail is not itself written to it: it holds no participant's data, and a
# download that changed what the next one holds would differ from its own HEAD.


@pages.get("/audit.csv")
def audit_csv(session: SessionDep, who: AdminPageDep) -> Response:
    return _csv(audit.audit_csv(session), "audit.csv")


@pages.get("/studies/{study_id}/audit.csv")
def study_audit_csv(study: ManageStudyPage, session: SessionDep) -> Response:
    return _csv(audit.audit_csv(session, study.id), f"study-{study.id}-audit.csv")


# --- the same for scripts: /api/v1 ----------------------------------------------------------


class TokenCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=tokens.MAX_NAME)
    """What uses the token (a script, a notebook)."""
    days: int = Field(default=tokens.DEFAULT_DAYS, ge=1, le=tokens.MAX_DAYS)


class TokenPublic(BaseModel):
    id: int
    name: str
    created_at: UtcDatetime
    expires_at: UtcDatetime
    revoked: bool


class TokenCreated(TokenPublic):
    token: str
    """Send as ``Authorization: Bearer TOKEN``; shown only in this answer."""


def _public(row: UserToken) -> dict[str, Any]:
    return {
        "id": row.id,
        "name": row.name,
        "created_at": row.created_at,
        "expires_at": row.expires_at,
        "revoked": row.revoked_at is not None,
    }


@router.post("/api/v1/tokens", status_code=201)
def api_create_token(body: TokenCreate, session: SessionDep, who: UserDep) -> TokenCreated:
    """A new personal API token of the caller's account: it acts with their role and
    memberships until it expires or is revoked; the answer is the only time it is shown."""
    row, token = create_token(session, who, body.name, body.days)
    return TokenCreated(**_public(row), token=token)


@router.get("/api/v1/tokens")
def api_list_tokens(session: SessionDep, who: UserDep) -> list[TokenPublic]:
    """The caller's tokens (without the tokens)."""
    return [TokenPublic(**_public(r)) for r in tokens.list_tokens(session, _user_of(who))]


@router.delete("/api/v1/tokens/{token_id}", status_code=204, response_class=Response)
def api_revoke_token(token_id: int, session: SessionDep, who: UserDep) -> Response:
    """Revoke one of the caller's tokens: it opens nothing from the next request on."""
    revoke_token(session, who, token_id)
    return Response(status_code=204)


class Member(BaseModel):
    id: int
    name: str
    role: str


class MemberAdd(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=64)


@router.get("/api/v1/studies/{study_id}/members")
def api_members(study: ReadStudy, session: SessionDep) -> list[Member]:
    """The study's members (its owner aside: ``GET /api/v1/studies/ID`` has ``owner``)."""
    return [Member(id=u.id, name=u.name, role=u.role) for u in membership.members(session, study)]


@router.post("/api/v1/studies/{study_id}/members", status_code=201)
def api_add_member(
    study: ManageStudy, body: MemberAdd, session: SessionDep, who: UserDep
) -> Member:
    """Let a user into the study (its owner or an admin): they do what their role allows."""
    user = add_member_audited(session, who, study, body.name)
    return Member(id=user.id, name=user.name, role=user.role)


@router.delete(
    "/api/v1/studies/{study_id}/members/{user_id}", status_code=204, response_class=Response
)
def api_remove_member(
    study: ManageStudy, user_id: int, session: SessionDep, who: UserDep
) -> Response:
    remove_member_audited(session, who, study, user_id)
    return Response(status_code=204)


class AuditLine(BaseModel):
    id: int
    at: UtcDatetime
    actor: str
    user_id: int | None
    action: str
    study_id: int | None
    detail: dict[str, Any] | None
    address: str | None


def _line(e: AuditEntry) -> AuditLine:
    return AuditLine(
        id=e.id,
        at=e.at,
        actor=e.actor,
        user_id=e.user_id,
        action=e.action,
        study_id=e.study_id,
        detail=e.detail,
        address=e.address,
    )


@router.get("/api/v1/audit")
def api_audit(
    session: SessionDep,
    who: AdminDep,
    study_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
) -> list[AuditLine]:
    """The newest lines of the audit trail (admins), or those about one study."""
    return [_line(e) for e in audit.entries(session, study_id)]


router.include_router(pages)
