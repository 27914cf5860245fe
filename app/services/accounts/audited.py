"""The study changes the audit trail records, as the admin pages and the API both make them:
each does the change (app.services.studies, app.services.pilot) and writes its line."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from sqlalchemy.orm import Session

from app.models import Study
from app.schemas import StudyCreate
from app.services import pilot, studies
from app.services.accounts import audit
from app.services.accounts.principal import Principal
from app.services.assets.resources import Resources

STATUS_ACTIONS = {"open": "study_opened", "paused": "study_paused", "closed": "study_closed"}


def create_study(session: Session, spec: StudyCreate, res: Resources, who: Principal) -> Study:
    """A new study owned by ``who`` (the admin token's: by nobody, so admins alone see it);
    the routes let no viewer here (app.deps.WriterDep)."""
    study = studies.create_study(session, spec, res, who.user_id)
    audit.record(session, who, "study_created", study.id, name=study.name)
    return study


def duplicate_study(session: Session, study: Study, res: Resources, who: Principal) -> Study:
    copy = studies.duplicate_study(session, study, res, who.user_id)
    audit.record(session, who, "study_duplicated", copy.id, copy_of=study.id)
    return copy


def update_study(
    session: Session,
    study: Study,
    changes: Mapping[str, Any],
    res: Resources,
    who: Principal,
    labels: Mapping[str, str] | None = None,
) -> Study:
    before = _settings(study)
    studies.update_study(session, study, dict(changes), res, labels)
    after = _settings(study)
    changed = ",".join(sorted(k for k in after if after[k] != before[k]))
    audit.record(session, who, "study_edited", study.id, fields=changed)
    return study


def _settings(study: Study) -> dict[str, Any]:
    spec = studies.spec_of(study)
    return {name: getattr(spec, name) for name in StudyCreate.model_fields}


def set_status(session: Session, study: Study, status: str, who: Principal) -> Study:
    studies.set_status(session, study, status)  # refuses an unknown status first
    audit.record(session, who, STATUS_ACTIONS[status], study.id)
    return study


def archive_study(session: Session, study: Study, archived: bool, who: Principal) -> Study:
    studies.archive_study(session, study, archived)
    audit.record(session, who, "study_archived" if archived else "study_restored", study.id)
    return study


def delete_study(session: Session, study: Study, confirm: str, who: Principal) -> None:
    study_id, name = study.id, study.name
    studies.delete_study(session, study, confirm)
    audit.record(session, who, "study_deleted", study_id, name=name)


def clear_pilots(session: Session, study: Study, who: Principal) -> int:
    deleted = studies.clear_pilots(session, study)
    audit.record(session, who, "pilots_cleared", study.id, participants=deleted)
    return deleted


def run_pilot(
    session: Session,
    study: Study,
    res: Resources,
    n: int,
    team: str | None,
    seed: int,
    who: Principal,
) -> pilot.PilotReport:
    report = pilot.run_pilot(session, study, res, n, team, seed)
    audit.record(session, who, "pilot_run", study.id, participants=report.participants, seed=seed)
    return report
