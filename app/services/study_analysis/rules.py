"""A study's exclusion rules: its settings (StudyCreate's ``exclude_*`` and
``time_filter_sds``, the paper's defaults), which a page's or a request's choices may
override. Every analysis, flow and power calculation of the service takes its rules here
and applies them with agents.stats.exclusion.screen."""

from __future__ import annotations

from agents.stats.exclusion import Rules
from app.models import Study
from app.schemas import StudyCreate

PAPER_SDS = 3.0


def _setting(study: Study, name: str) -> object:
    return study.config.get(name, StudyCreate.model_fields[name].default)


def study_rules(
    study: Study,
    include_pilot: bool = False,
    time_filter: bool | None = None,
    drop_failed_checks: bool | None = None,
) -> Rules:
    """The study's rules; ``include_pilot`` adds pilot runs, ``time_filter`` switches the time
    rule on (at the study's width, or the paper's 3 SD where the study has it off) or off,
    ``drop_failed_checks`` overrides that rule; None keeps the study's setting."""
    sds = float(_setting(study, "time_filter_sds") or 0.0)  # type: ignore[arg-type]
    if time_filter is not None:
        sds = (sds or PAPER_SDS) if time_filter else 0.0
    checks = _setting(study, "exclude_failed_checks") == "yes"
    return Rules(
        pilots=not include_pilot and _setting(study, "exclude_pilots") == "yes",
        duplicates=_setting(study, "exclude_duplicates") == "yes",
        failed_checks=checks if drop_failed_checks is None else drop_failed_checks,
        time_sds=sds or None,
    )
