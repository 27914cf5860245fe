"""What a principal may see and do with a study: the one place every admin page, API route
and export asks (through app.deps' study dependencies).

A study is visible to admins, its owner and its members; to anyone else it does not exist
(404, no hint). Studies made before accounts, or with the admin token, have no owner:
admins alone see them. On a visible study: everyone reads (settings, counts, analysis);
experimenters and admins also edit, run pilots and export (exports with worker ids);
the owner and admins manage it (members, deletion).
"""

from __future__ import annotations

from enum import IntEnum

from sqlalchemy import ColumnElement, delete, exists, select, true
from sqlalchemy.orm import Session

from app.models import Study, StudyMember, User
from app.services import studies
from app.services.accounts.principal import Principal
from app.services.errors import Conflict, Forbidden, NotFound


class Need(IntEnum):
    READ = 1
    """Settings, counts, live games, analysis, exports without worker ids."""
    EDIT = 2
    """Settings, status, pilots, duplicates, archiving; exports with worker ids."""
    MANAGE = 3
    """Members, deletion: the owner's (and admins')."""


WHY = {
    Need.EDIT: "a viewer reads this study's counts and analysis; changing it or exporting "
    "worker ids needs an experimenter",
    Need.MANAGE: "only the study's owner or an admin manages its members or deletes it",
}


def visible(who: Principal) -> ColumnElement[bool]:
    """The studies ``who`` may see, as a WHERE clause."""
    if who.is_admin:
        return true()
    member = exists().where(StudyMember.study_id == Study.id, StudyMember.user_id == who.user_id)
    return (Study.owner_id == who.user_id) | member


def is_member(session: Session, study: Study, user_id: int | None) -> bool:
    return session.get(StudyMember, (study.id, user_id)) is not None


def allowed(session: Session, who: Principal, study: Study) -> Need | None:
    """The most ``who`` may do with ``study``; None when they may not even see it."""
    if who.is_admin:
        return Need.MANAGE
    owner = study.owner_id is not None and study.owner_id == who.user_id
    if not owner and not is_member(session, study, who.user_id):
        return None
    return Need.READ if not who.writes else (Need.MANAGE if owner else Need.EDIT)


def study_for(session: Session, who: Principal, study_id: int, need: Need) -> Study:
    """The study if ``who`` may do ``need`` with it. NotFound (as for a study that does not
    exist) when they cannot see it, Forbidden with a sentence when they can but not that."""
    study = studies.get_study(session, study_id)
    most = allowed(session, who, study)
    if most is None:
        raise NotFound(f"no study with id {study_id}")
    if most < need:
        raise Forbidden(WHY[need])
    return study


def list_studies(session: Session, who: Principal, archived: bool = False) -> list[Study]:
    return studies.list_studies(session, archived, visible(who))


def members(session: Session, study: Study) -> list[User]:
    query = (
        select(User)
        .join(StudyMember, StudyMember.user_id == User.id)
        .where(StudyMember.study_id == study.id)
        .order_by(User.name)
    )
    return list(session.scalars(query))


def add_member(session: Session, study: Study, user: User) -> None:
    if user.id == study.owner_id or is_member(session, study, user.id):
        raise Conflict(f"{user.name} is already in this study")
    session.add(StudyMember(study_id=study.id, user_id=user.id))
    session.commit()


def remove_member(session: Session, study: Study, user: User) -> None:
    if not is_member(session, study, user.id):
        raise NotFound(f"{user.name} is not a member of this study")
    session.execute(
        delete(StudyMember).where(StudyMember.study_id == study.id, StudyMember.user_id == user.id)
    )
    session.commit()
