"""Closing the loop: a caption study's labels evaluate a listener team (Caption In / Out).

The labels participants typed become the caption pool of ``agents.evaluation`` (texts per
class), which embeds them with the team's Sentence-BERT + PCA and plays 500 trials
per condition on test images, as in the paper's AMT columns.

Caption Out against Caption In is also compared by the participant-clustered test
(agents.stats.clustered), each captioner a cluster: trials that send one person's labels
share that person's way of describing, so they are not independent.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass

from sqlalchemy.orm import Session

from agents import data, methods
from agents.stats import clustered
from agents.team import Team
from app.models import Study
from app.services import export
from app.services.assets.resources import Resources
from app.services.errors import Invalid


def caption_texts(
    session: Session,
    study: Study,
    include_pilot: bool = False,
    include_failed_checks: bool = False,
    include_partial: bool = False,
) -> dict[int, list[str]]:
    """Class index -> every label typed for images of that class.

    Attention-check trials are left out, and so is every label of a worker who failed an
    attention check, unless ``include_failed_checks``; unfinished runs are left out unless
    ``include_partial``, as in the exports.
    """
    labels = caption_labels(session, study, include_pilot, include_failed_checks, include_partial)
    return {cls: [text for _, text in pairs] for cls, pairs in labels.items()}


def caption_labels(
    session: Session,
    study: Study,
    include_pilot: bool = False,
    include_failed_checks: bool = False,
    include_partial: bool = False,
) -> dict[int, list[tuple[str, str]]]:
    """``caption_texts`` with each label's author: class index -> (participant id, label),
    in the same order."""
    if study.kind != "caption":
        raise Invalid("only caption-collection studies have captions to evaluate with")
    rows = list(export.caption_rows(session, study, include_pilot, include_partial))
    failed = set() if include_failed_checks else _failed_check_workers(rows)
    labels: dict[int, list[tuple[str, str]]] = {}
    for row in rows:
        if row["attention_check"] or row["participant_id"] in failed:
            continue
        cls = data.CLASSES.index(str(row["class"]))
        author = str(row["participant_id"])
        labels.setdefault(cls, []).extend(
            (author, str(row[c])) for c in ("label_1", "label_2", "label_3") if row[c]
        )
    return labels


def _failed_check_workers(rows: list[dict]) -> set[int]:
    """Participant ids with a wrong answer to any attention check among ``rows``."""
    return {
        row["participant_id"] for row in rows if row["attention_check"] and not row["passed_check"]
    }


def caption_texts_csv(
    session: Session,
    study: Study,
    include_pilot: bool = False,
    include_failed_checks: bool = False,
    include_partial: bool = False,
) -> str:
    """The ``class,text`` CSV that ``protocomm train --captions`` reads, one row per label.

    A data file for training: every label exactly as stored, with no spreadsheet-formula
    neutralizing (``captions.csv`` is the spreadsheet-safe export), so that
    ``agents.evaluation.load_captions`` reads back ``caption_texts``.
    """
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(("class", "text"))
    texts = caption_texts(session, study, include_pilot, include_failed_checks, include_partial)
    for cls, labels in sorted(texts.items()):
        writer.writerows((data.CLASSES[cls], label) for label in labels)
    return out.getvalue()


@dataclass(frozen=True)
class CaptionScores:
    """A team evaluated with a study's captions."""

    scores: dict[str, float]
    """``agents.evaluation.evaluate``'s scores: caption_in, caption_out, label_in, ..."""
    caption_in_vs_out: clustered.Clustered
    """Caption Out against Caption In on the very trials of the scores, by the clustered
    test (each captioner a cluster)."""
    used: str
    """Which captions were used, in words."""


def evaluate_captions(
    session: Session,
    study: Study,
    res: Resources,
    team_id: str,
    trials: int = 500,
    seed: int = 0,
    include_pilot: bool = False,
    include_failed_checks: bool = False,
) -> CaptionScores:
    """Evaluate a team with this study's captions (``agents.evaluation.evaluate``), and
    compare Caption Out with Caption In on the same trials, played once.

    Raises: Invalid when the team reads no Sentence-BERT tokens or a needed class has no
        caption (saying which captions were used); Unavailable when features or the
        embedder are missing.
    """
    from agents import evaluation

    team = _caption_team(res, team_id)
    labels, captions, used = _caption_pool(session, study, include_pilot, include_failed_checks)
    features, classes = res.image_features_table("test")
    try:
        played = evaluation.play_conditions(
            team, features, classes, captions, res.embedder().embed, trials, seed
        )
    except ValueError as exc:
        raise Invalid(f"{exc} (the captions used: {used})") from exc
    correct, split, author, image = [], [], [], []
    for condition in ("caption_in", "caption_out"):
        records = played.get(condition, [])
        correct += [r.correct for r in records]
        split += [condition] * len(records)
        author += [labels[c][i][0] for c, i in evaluation.caption_sent(captions, records, seed)]
        image += [r.candidates[r.target_slot] for r in records]
    comparison = clustered.compare(correct, split, author, sorted(set(split)), image=image)
    return CaptionScores(evaluation.scores(played), comparison, used)


def _caption_pool(
    session: Session, study: Study, include_pilot: bool, include_failed_checks: bool
) -> tuple[dict[int, list[tuple[str, str]]], dict[int, list[str]], str]:
    """The labels with their authors, the texts per class, and which were used in words.
    Raises: Invalid when there is none."""
    labels = caption_labels(session, study, include_pilot, include_failed_checks)
    captions = {cls: [text for _, text in pairs] for cls, pairs in labels.items()}
    used = captions_used(captions, include_pilot, include_failed_checks)
    if not captions:
        raise Invalid(f"this study has no captions to evaluate with yet ({used})")
    return labels, captions, used


def _caption_team(res: Resources, team_id: str) -> Team:
    """The team, if it reads Sentence-BERT captions. Raises: Invalid otherwise."""
    team = res.team(team_id)
    if team.lexicon is None or team.embedder != "bert":
        raise Invalid(
            f"team {team.id!r} ({team.method}) does not read Sentence-BERT captions; use a "
            f"{' or '.join(methods.reading('bert'))} team"
        )
    return team


def captions_used(
    captions: dict[int, list[str]], include_pilot: bool, include_failed_checks: bool
) -> str:
    """Which captions an evaluation used, in words: how many, of which classes, whose."""
    labels = sum(len(texts) for texts in captions.values())
    classes = ", ".join(data.CLASSES[c] for c in sorted(captions)) or "none"
    pilots = "included" if include_pilot else "left out"
    failed = "included" if include_failed_checks else "left out"
    return (
        f"{labels} label(s) of the classes {classes}, from the participants who finished "
        f"(pilot runs {pilots}, workers who failed an attention check {failed})"
    )


def evaluate_from_settings(
    ref: str, team_id: str, trials: int, seed: int, include_pilot: bool = False
) -> CaptionScores:
    """``evaluate_captions`` against the database and models the ``PROTOCOMM_*`` settings
    name."""
    from app.services.assets.standalone import service_session
    from app.services.pilot import find_study

    with service_session() as (session, res):
        study = find_study(session, ref)
        return evaluate_captions(session, study, res, team_id, trials, seed, include_pilot)
