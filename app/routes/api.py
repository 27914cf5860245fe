"""The experimenters' JSON API: studies, status, live counts, CSV exports, analysis."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Query, Request
from fastapi.responses import Response

from agents import analysis, game_analysis
from app.deps import (
    EditStudy,
    ExportStudy,
    ManageStudy,
    ReadStudy,
    ResourcesDep,
    SessionDep,
    UserDep,
    WriterDep,
)
from app.models import Study
from app.schemas import (
    CaptionEvaluation,
    ConditionPublic,
    EvaluateRequest,
    StatusChange,
    StudyCounts,
    StudyCreate,
    StudyPublic,
)
from app.services import export, loop, studies
from app.services.accounts import audit, audited, membership
from app.services.analysis_view import analyze_game_study, analyze_study
from app.services.errors import Invalid
from app.services.game import pairs, watch
from app.services.study_analysis import flow, power
from app.services.study_analysis.rules import study_rules

router = APIRouter(prefix="/api/v1/studies", tags=["studies"])


def study_public(study: Study, request: Request) -> StudyPublic:
    return StudyPublic(
        id=study.id,
        slug=study.slug,
        name=study.name,
        kind=study.kind,
        status=study.status,
        trials_per_participant=study.trials_per_participant,
        attention_checks=study.attention_checks,
        completion_code=study.completion_code,
        redirect_url=study.redirect_url,
        config=dict(study.config),
        created_at=study.created_at,
        archived_at=study.archived_at,
        owner=study.owner.name if study.owner else None,
        conditions=[
            ConditionPublic(
                name=c.name,
                source=c.source,
                team_id=c.team_id,
                team_sha256=c.team_sha256,
                adapt=c.adapt,
                partner="human" if c.source == "human" else "agent",
                fallback=c.fallback,
            )
            for c in study.conditions
        ],
        entry_url=str(request.url_for("entry", slug=study.slug)),
    )


@router.post("", status_code=201)
def create(
    who: WriterDep, spec: StudyCreate, request: Request, session: SessionDep, res: ResourcesDep
) -> StudyPublic:
    """Create a study with its conditions (groups), owned by the caller (viewers may not)."""
    study = audited.create_study(session, spec, res, who)
    request.app.state.open_studies.forget()
    return study_public(study, request)


@router.get("")
def list_all(
    request: Request, session: SessionDep, who: UserDep, archived: bool = False
) -> list[StudyPublic]:
    """The studies the caller may see, newest first; ``archived``: the archived ones."""
    return [study_public(s, request) for s in membership.list_studies(session, who, archived)]


@router.get("/{study_id}")
def get_one(study: ReadStudy, request: Request) -> StudyPublic:
    return study_public(study, request)


@router.patch("/{study_id}")
def edit(
    changes: Annotated[
        dict[str, Any],
        Body(
            description="StudyCreate fields to change; the others keep their values",
            examples=[{"trials_per_participant": 12, "completion_codes": "fixed"}],
        ),
    ],
    request: Request,
    session: SessionDep,
    res: ResourcesDep,
    study: EditStudy,
    who: UserDep,
) -> StudyPublic:
    """Change a study's settings, validated as for a new study; 409 once a participant
    started (pilot runs aside: an edit deletes them, they followed the old design)."""
    study = audited.update_study(session, study, changes, res, who)
    request.app.state.open_studies.forget()
    return study_public(study, request)


@router.post("/{study_id}/duplicate", status_code=201)
def duplicate(
    study: EditStudy, request: Request, session: SessionDep, res: ResourcesDep, who: UserDep
) -> StudyPublic:
    """A copy of the study's settings and groups as a new study ("NAME (copy)", a new
    slug, no participants, the caller its owner), editable with PATCH until its first
    participant starts."""
    copy = audited.duplicate_study(session, study, res, who)
    request.app.state.open_studies.forget()
    return study_public(copy, request)


@router.post("/{study_id}/archive")
def archive(
    study: EditStudy,
    request: Request,
    session: SessionDep,
    who: UserDep,
    archived: Annotated[bool, Body(embed=True)] = True,
) -> StudyPublic:
    """Take the study off the list (``{"archived": false}``: put it back); its data stay,
    its links work as its status says."""
    return study_public(audited.archive_study(session, study, archived, who), request)


@router.delete("/{study_id}", status_code=204)
def delete(
    study: ManageStudy, request: Request, session: SessionDep, who: UserDep, confirm: str = ""
) -> Response:
    """Delete the study with all its participants and data; ``confirm`` must be its name
    (the study's owner or an admin)."""
    audited.delete_study(session, study, confirm, who)
    request.app.state.open_studies.forget()
    return Response(status_code=204)


@router.delete("/{study_id}/pilots")
def clear_pilots(study: EditStudy, session: SessionDep, who: UserDep) -> dict[str, int]:
    """Delete the study's pilot runs, its settings unchanged; how many were deleted."""
    return {"deleted": audited.clear_pilots(session, study, who)}


@router.post("/{study_id}/status")
def change_status(
    study: EditStudy, change: StatusChange, request: Request, session: SessionDep, who: UserDep
) -> StudyPublic:
    """Open, pause (no new participants) or close (no more responses) a study."""
    audited.set_status(session, study, change.status, who)
    request.app.state.open_studies.forget()
    return study_public(study, request)


@router.get("/{study_id}/counts")
def live_counts(study: ReadStudy, session: SessionDep, include_pilot: bool = False) -> StudyCounts:
    return studies.counts(session, study, include_pilot)


@router.get("/{study_id}/live")
def live_games(
    study: ReadStudy, session: SessionDep, include_pilot: bool = False
) -> watch.LiveGames:
    """Games between people now: who waits in the lobby and for how long, the pairs playing
    and their round, the latest dropouts, takeovers and releases."""
    return watch.live_games(session, study, include_pilot)


@router.post("/{study_id}/release")
def release_everyone(study: EditStudy, session: SessionDep) -> dict[str, int]:
    """Release everyone waiting in the study's lobby (each finishes with a code and the
    study's waiting pay); how many were released."""
    return {"released": pairs.release_everyone(session, study)}


@router.get(
    "/{study_id}/export/{what}.csv",
    response_class=Response,
    responses={200: {"content": {"text/csv": {}}, "description": "The CSV file"}},
)
def export_csv(
    study: ExportStudy,
    what: str,
    session: SessionDep,
    who: UserDep,
    include_pilot: bool = False,
    include_failed_checks: bool = False,
    include_partial: bool = False,
    excel: bool = False,
) -> Response:
    """CSV of ``responses`` (token studies: one row per answered trial), ``captions``
    (caption studies: one row per image), ``caption-texts`` (``class,text``, one row per
    label, as typed: the training file ``protocomm train --captions`` reads; workers who
    failed an attention check are left out unless ``include_failed_checks``), or for game
    studies ``rounds`` (one row per played round) and ``bonuses`` (one row per worker:
    points and bonus, waiting and pro-rata pay, for payment) and, where a group pairs
    people, ``events`` (the log of games between people, to replay them); token and game
    studies' ``flow`` is the participant flow (per group: entered to analysed, excluded by
    each of the study's exclusion rules; pilot runs are its own rule). Another name
    answers 404 naming the study's exports. All hold completed participants only (with
    their completion codes) unless ``include_partial``. ``excel`` starts the file with a
    byte-order mark, so that Excel reads its UTF-8 (non-Latin captions) correctly. Viewers
    get only the exports that name no workers (``events``, ``caption-texts``). Each
    download is written to the audit trail with its row count."""
    if what == "caption-texts" and study.kind == "caption":
        body = loop.caption_texts_csv(
            session, study, include_pilot, include_failed_checks, include_partial
        )
    elif what == "flow" and what in export.exports_of(study):
        body = flow.flow_csv(session, study, study_rules(study, include_pilot), include_partial)
    else:
        body = export.export_csv(session, study, what, include_pilot, include_partial)
    filename = f"study-{study.id}-{what}{'-excel' if excel else ''}.csv"
    audit.record(session, who, "export", study.id, file=filename, rows=export.row_count(body))
    return Response(
        (export.EXCEL_BOM if excel else "") + body,
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )


@router.get("/{study_id}/analysis")
def analysis_json(
    study: ReadStudy,
    session: SessionDep,
    baseline: str | None = None,
    exclude: Annotated[list[str], Query()] = [],  # noqa: B006 - FastAPI query list default
    time_filter: bool | None = None,
    include_pilot: bool = False,
    drop_failed_checks: bool | None = None,
    include_partial: bool = False,
    block_rounds: int | None = None,
) -> dict[str, object]:
    """The same analysis as `protocomm analyze --json` on this study's responses (completed
    participants, or every run with ``include_partial``) under the study's exclusion rules
    (``time_filter``, ``drop_failed_checks`` and ``include_pilot`` override them); without
    ``baseline``, each group is only tested against chance (binomial). A game study's is
    that of its rounds.csv (blocks of ``block_rounds``, by default the study's).
    ``participant_flow`` adds the flow's counts before the export (flow.csv's rows)."""
    if study.kind == "game" and drop_failed_checks:
        raise Invalid("drop_failed_checks: game studies have no attention checks")
    if study.kind == "caption":
        raise Invalid("caption studies have no analysis; export captions.csv for their labels")
    rules = study_rules(study, include_pilot, time_filter, drop_failed_checks)
    result: analysis.Analysis | game_analysis.RoundsAnalysis
    if study.kind == "game":
        result, _rounds_cfg = analyze_game_study(
            session, study, baseline, tuple(exclude), rules, block_rounds, include_partial
        )
    else:
        if block_rounds is not None:
            raise Invalid("block_rounds applies to game studies only")
        result, _cfg, _chart = analyze_study(
            session, study, baseline, tuple(exclude), rules, include_partial
        )
    flow_of_study = flow.study_flow(session, study, rules, include_partial)
    return {**result.to_json(), "participant_flow": flow_of_study}


@router.get("/{study_id}/power")
def power_json(
    study: ReadStudy,
    session: SessionDep,
    effect: float | None = None,
    baseline: str | None = None,
    other: str | None = None,
    role: Literal["speaker", "listener"] | None = None,
    reps: int = power.REPS,
    seed: int = 0,
) -> dict[str, object]:
    """The power of ``baseline`` vs ``other`` (default: the first two groups) under the
    clustered test, simulated from the study's participants (or its pilot runs while it has
    too few), for its observed difference or ``effect`` (a difference in accuracy), with
    the participants per group recommended for 80% and 90% power (``protocomm power``)."""
    rules = study_rules(study)
    return power.power_of(
        session, study, rules, effect, baseline, other, role, reps, seed
    ).to_json()


@router.post("/{study_id}/evaluate")
def evaluate(
    study: ReadStudy, body: EvaluateRequest, session: SessionDep, res: ResourcesDep
) -> CaptionEvaluation:
    """Evaluate a listener team with this caption study's labels (Caption In / Out), and
    compare Caption Out with Caption In by the participant-clustered test."""
    args = (body.team, body.trials, body.seed, body.include_pilot, body.include_failed_checks)
    evaluated = loop.evaluate_captions(session, study, res, *args)
    return CaptionEvaluation(
        team=body.team,
        study_id=study.id,
        scores=evaluated.scores,
        caption_in_vs_out=evaluated.caption_in_vs_out.to_json(),
    )
