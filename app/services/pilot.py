"""Simulated participants, run through a study before paying anyone (``protocomm pilot``).

Each simulated participant goes through the same service calls as a real one
(entry, consent, start, one answer per trial or round, completion) against the
configured database, flagged ``pilot`` so exports and counts leave them out unless asked.
Token trials, and game rounds where the agent speaks, are answered by a seeded random
guesser or by a registered listener team that reads the token shown and the pictures'
features. In game rounds where the simulated participant speaks, they write a caption of
the target's class drawn from a ``class,text`` file (``DEFAULT_CAPTIONS`` unless given).

Groups with ``partner: human`` are rehearsed in pairs: every simulated participant enters
first, then those in the lobby are paired by the real lobby (``pairs.keep_going``) and
play each other, the speaker writing a caption, the listener picking with the team (which
hears the caption as the team's listener would) or at random. The pilot does not wait in
real time: where the study's policies need time to pass it dates the timestamps back, as
if it had. The odd one out of a group waits out ``max_wait_s`` (its lobby entry dated back
by it) and gets the ``wait_policy``; with ``leave_rate`` a pair's player leaves mid-game
(its last sign of life dated back by ``LIVE_S`` + ``grace_s``: no heartbeat, no page), so
the partner is told and the ``dropout_policy`` applies. The report counts rounds per
``partner_source`` and participants per outcome.
"""

from __future__ import annotations

import logging
import uuid
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from agents import data
from agents.errors import DataError
from agents.evaluation import load_captions
from app.models import GameEvent, Pair, Participant, Round, Study, Trial
from app.services import design, start
from app.services.assets.resources import Resources
from app.services.errors import Invalid, NotFound, ServiceError, Unavailable
from app.services.game import pairs, play
from app.services.participation import entry, runs
from app.services.participation.runs import Run, TrialContent

log = logging.getLogger(__name__)

DEFAULT_CAPTIONS = Path(__file__).resolve().parents[2] / "bench" / "data" / "captions-test.csv"
"""The project's held-out caption set (10 everyday captions per class): what a simulated
participant writes in game rounds where they speak, unless the pilot names another file."""


@dataclass
class PilotReport:
    """What the pilot run did, per group: participants, answered trials, correct."""

    study_id: int
    participants: int = 0
    trials: int = 0
    groups: dict[str, dict[str, int]] = field(default_factory=dict)
    partner_sources: dict[str, dict[str, int]] = field(default_factory=dict)
    """Rounds rows by ``partner_source`` (a paired round has two: one per person)."""
    outcomes: dict[str, int] = field(default_factory=dict)
    """Participants by outcome (paired, released, fallback, takeover, partner_left, left;
    "agent" for agent groups)."""

    def to_json(self) -> dict[str, Any]:
        return {
            "study_id": self.study_id,
            "participants": self.participants,
            "trials": self.trials,
            "groups": {name: _with_accuracy(g) for name, g in self.groups.items()},
            "partner_sources": {k: _with_accuracy(g) for k, g in self.partner_sources.items()},
            "outcomes": self.outcomes,
        }


def _with_accuracy(g: dict[str, int]) -> dict[str, Any]:
    return {**g, "accuracy": (g["correct"] / g["scored"]) if g["scored"] else None}


def find_study(session: Session, ref: str) -> Study:
    """A study by numeric id or by its slug."""
    study = session.get(Study, int(ref)) if ref.isdigit() else None
    study = study or session.scalar(select(Study).where(Study.slug == ref))
    if study is None:
        raise NotFound(f"no study {ref!r}: give its id or slug (see the admin page)")
    return study


@dataclass(frozen=True)
class Answers:
    """How the simulated participants answer."""

    team: Any | None
    """The listener team that picks where a token is shown; None: a random guesser."""
    captions: dict[int, list[str]]
    """Game studies: captions by class index, for the rounds where they speak."""


def _choose(trial: Any, res: Resources, team: Any | None, rng: np.random.Generator) -> str:
    """The opaque image key a simulated participant picks: at random, or the picture a
    listener team reading the trial's token picks (of two, or of k by ``play.pairwise_choice``)."""
    if team is None:
        return str(trial.image_keys[int(rng.integers(len(trial.image_keys)))])
    candidates = res.image_features(list(trial.image_ids))  # (k, 10)
    probabilities = play.pairwise_choice(team, np.asarray(trial.token), candidates)  # (k,)
    return str(trial.image_keys[int(np.argmax(probabilities))])


def _answers(study: Study, res: Resources, team_id: str | None, captions: Path | None) -> Answers:
    """The pilot's answers for ``study``, checked against it.

    Raises: Invalid for a team that cannot read the tokens the study shows, or a caption
        file that cannot be read or lacks a class; Unavailable when the default caption
        file is not installed.
    """
    team = res.team(team_id) if team_id else None
    if team is not None:
        _check_listener(study, res, team)
    speaks = study.kind == "game" and study.config["roles"] != "listener"
    return Answers(team, _captions(captions) if speaks else {})


def can_listen(study: Study, res: Resources, team_id: str) -> bool:
    """Whether a pilot of ``study`` runs with ``team_id`` answering (what the admin page's
    pilot menu offers)."""
    try:
        _check_listener(study, res, res.team(team_id))
    except ServiceError:
        return False
    return True


def _check_listener(study: Study, res: Resources, team: Any) -> None:
    """Refuse a listener team that cannot read the tokens the study shows (Invalid)."""
    if study.kind == "token":
        if team.comm_dim != 2:
            raise Invalid(
                f"team {team.id!r} reads {team.comm_dim}-D tokens; the study shows 2-D ones"
            )
        return
    if study.kind != "game":
        raise Invalid("a listener team can only answer token-interpretation and game studies")
    if study.config["roles"] == "speaker":
        raise Invalid(
            "in a game study with roles 'speaker' the agent picks every picture, so a pilot "
            "team has nothing to answer; leave it out (the simulated participants write captions)"
        )
    for cond in study.conditions:
        if cond.source == "human" and cond.team_id is None:
            continue  # the partner is a pilot too: the team hears their captions
        speaker = design.condition_team(cond, res)  # listener rounds need a team, no baseline
        if speaker.comm_dim != team.comm_dim:
            raise Invalid(
                f"team {team.id!r} reads {team.comm_dim}-D tokens, but the agent of group "
                f"{cond.name!r} speaks {speaker.comm_dim}-D ones; choose a team of its kind"
            )


def _captions(path: Path | None) -> dict[int, list[str]]:
    """Captions by class index from a ``class,text`` file (the default's, if None)."""
    if path is None and not DEFAULT_CAPTIONS.is_file():
        raise Unavailable(
            f"the default caption file {DEFAULT_CAPTIONS} is not installed; give a class,text "
            "file with `protocomm pilot --captions PATH`"
        )
    path = path or DEFAULT_CAPTIONS
    try:
        captions = load_captions(path)
    except DataError as exc:
        raise Invalid(str(exc)) from exc
    missing = [c for i, c in enumerate(data.CLASSES) if i not in captions]
    if missing:
        raise Invalid(
            f"the caption file {path} has no caption of {', '.join(missing)}: a simulated "
            "participant needs some for every class"
        )
    return captions


def run_pilot(
    session: Session,
    study: Study,
    res: Resources,
    n: int = 10,
    team_id: str | None = None,
    seed: int = 0,
    captions: Path | None = None,
    leave_rate: float = 0.0,
) -> PilotReport:
    """Run ``n`` simulated participants through ``study``; returns per-group tallies.

    Args:
        team_id: the listener team that answers token trials and the game rounds where the
            agent or the partner speaks; None: a random guesser.
        captions: game studies, a ``class,text`` file of what simulated participants write
            where they speak; None: ``DEFAULT_CAPTIONS``.
        leave_rate: games between people, the chance that a pair has a player who leaves
            mid-game (at a random round).
    Raises: Invalid for a bad count, rate, team or caption file; any service error of a run
        (a closed study, a missing model) after deleting this pilot's participants, so none
        is left half-run.
    """
    if n < 1:
        raise Invalid("a pilot needs at least one simulated participant")
    if not 0.0 <= leave_rate <= 1.0:
        raise Invalid(f"the leave rate is a chance between 0 and 1, got {leave_rate:g}")
    answers = _answers(study, res, team_id, captions)
    rng = np.random.default_rng(seed)
    report = PilotReport(study.id)
    batch = uuid.uuid4().hex[:8]
    try:
        entered = [_enter(session, study, res, f"pilot-{batch}-{i:03d}") for i in range(n)]
        for run in entered:  # agent groups (and anyone not waiting for a person)
            if run.state != "lobby":
                _finish(session, study, res, answers, rng, run)
        waiting = [run for run in entered if run.state == "lobby"]
        if waiting:
            _play_people(session, study, res, answers, rng, waiting, leave_rate)
    except ServiceError:
        session.rollback()
        _delete_batch(session, study, batch)
        raise
    for run in entered:
        p = session.get(Participant, run.id)
        assert p is not None
        session.refresh(p)  # the answers were written past the ORM
        _tally(report, p, session.scalars(select(Round).where(Round.participant_id == p.id)))
    return report


def _delete_batch(session: Session, study: Study, batch: str) -> None:
    runs = select(Participant.id).where(
        Participant.study_id == study.id, Participant.worker_key.like(f"pilot:pilot-{batch}-%")
    )
    paired = select(Participant.pair_id).where(Participant.id.in_(runs))
    session.execute(delete(GameEvent).where(GameEvent.participant_id.in_(runs)))
    session.execute(delete(GameEvent).where(GameEvent.pair_id.in_(paired)))
    session.execute(delete(Round).where(Round.participant_id.in_(runs)))
    session.execute(delete(Trial).where(Trial.participant_id.in_(runs)))
    pair_ids = list(session.scalars(paired))
    session.execute(delete(Participant).where(Participant.id.in_(runs)))
    session.execute(delete(Pair).where(Pair.id.in_([i for i in pair_ids if i is not None])))
    session.commit()


def _enter(session: Session, study: Study, res: Resources, worker: str) -> Run:
    """Entry, consent and start: the run in its first trial, or in the lobby."""
    ids = entry.PlatformIds("pilot", worker)
    p = entry.enter(session, study, ids, salt=None, pilot=True)
    run = runs.by_token(session, p.token)
    start.consent(session, run, agree=True)
    start.start(session, run, res)
    return runs.by_token(session, p.token)


def _finish(
    session: Session,
    study: Study,
    res: Resources,
    answers: Answers,
    rng: np.random.Generator,
    run: Run,
) -> None:
    """Every remaining trial of one simulated participant who plays no person."""
    while (trial := runs.current_trial(session, run)) is not None:
        if study.kind == "game":
            _play_round(session, run, trial, res, answers, rng)
        elif study.kind == "token":
            choice = _choose(trial, res, answers.team, rng)
            runs.submit_choice(session, run, trial.public_id, choice)
        else:
            labels = _pilot_labels(trial, rng)
            limit = res.settings.max_label_chars
            runs.submit_labels(session, run, trial.public_id, labels, limit)
        run = runs.by_token(session, run.token)


# --- games between people ----------------------------------------------------------------------


def _date_back(session: Session, run: Run, **columns: float) -> None:
    """Move timestamps of ``run`` this many seconds into the past: the pilot's stand-in for
    time passing (it never sleeps)."""
    p = session.get(Participant, run.id)
    assert p is not None
    for column, seconds in columns.items():
        stamp = getattr(p, column)
        if stamp is not None:
            setattr(p, column, stamp - timedelta(seconds=seconds))
    session.commit()


def _play_people(
    session: Session,
    study: Study,
    res: Resources,
    answers: Answers,
    rng: np.random.Generator,
    waiting: list[Run],
    leave_rate: float,
) -> None:
    """Pair everyone waiting through the lobby, let the odd ones out wait out the lobby,
    then play the pairs round by round."""
    settings = pairs.people_settings(study.config)
    for run in waiting:  # each one's page: a sign of life, and the lobby pairs whom it can
        pairs.keep_going(session, run, res)
    fresh = [runs.by_token(session, run.token) for run in waiting]
    for run in fresh:
        if run.state == "lobby":  # nobody left to pair with: the wait runs out
            _date_back(session, run, lobby_at=settings.max_wait_s)
            pairs.keep_going(session, run, res)
            run = runs.by_token(session, run.token)
            if run.state == "task":  # the fallback team
                _finish(session, study, res, answers, rng, run)
    by_pair: dict[int, list[Run]] = {}
    for run in fresh:
        if run.pair_id is not None:
            by_pair.setdefault(run.pair_id, []).append(run)
    games = [_Game(seats, study, rng, leave_rate) for seats in by_pair.values()]
    while any(game.playing for game in games):
        for game in games:
            if game.playing:
                game.step(session, res, answers, rng)


@dataclass
class _Game:
    """One pair's game as the pilot plays it: a round per step; maybe a leaver."""

    seats: list[Run]
    study: Study
    rng: np.random.Generator
    leave_rate: float
    playing: bool = True
    leaver: int | None = None
    """Which seat leaves, at round ``leave_at``."""
    leave_at: int = 0

    def __post_init__(self) -> None:
        if self.rng.random() < self.leave_rate:
            self.leaver = int(self.rng.integers(2))
            self.leave_at = int(self.rng.integers(len(self.seats[0].trials)))

    def step(
        self, session: Session, res: Resources, answers: Answers, rng: np.random.Generator
    ) -> None:
        seats = [runs.by_token(session, run.token) for run in self.seats]
        for run in seats:  # heartbeats, and whatever is due
            if self.leaver is None or run.id != self.seats[self.leaver].id:
                pairs.keep_going(session, run, res)
        seats = [runs.by_token(session, run.token) for run in seats]
        if any(run.state != "task" for run in seats):
            self._after(session, res, answers, rng, seats)
            return
        trials = [runs.current_trial(session, run) for run in seats]
        if any(t is None or not pairs.plays_a_person(run, t) for run, t in zip(seats, trials)):
            self._after(session, res, answers, rng, seats)
            return
        speaker = 0 if trials[0] is not None and trials[0].role == "speaker" else 1
        s_run, s_trial = seats[speaker], trials[speaker]
        l_run, l_trial = seats[1 - speaker], trials[1 - speaker]
        assert s_trial is not None and l_trial is not None
        index = runs.progress(s_run)[0]
        leaving = self.leaver is not None and index >= self.leave_at
        if leaving and self.leaver == speaker:
            self._leave(session, res, seats)
            return
        said = answers.captions[data.CLASSES.index(str(s_trial.target_class))]
        caption = said[int(rng.integers(len(said)))]
        pairs.play(session, s_run, s_trial.public_id, res, message=caption)
        if leaving:  # the listener leaves once the message is sent
            self._leave(session, res, seats)
            return
        choice = _hear(l_trial, res, answers.team, caption, rng)
        pairs.play(
            session, runs.by_token(session, l_run.token), l_trial.public_id, res, choice=choice
        )

    def _leave(self, session: Session, res: Resources, seats: list[Run]) -> None:
        """The leaver stops: no heartbeat, no page; time passes (dated back) until the
        partner's next look applies the dropout policy."""
        assert self.leaver is not None
        settings = pairs.people_settings(self.study.config)
        gone = seats[self.leaver]
        _date_back(session, gone, live_at=pairs.LIVE_S + settings.grace_s + 1)
        stays = seats[1 - self.leaver]
        pairs.keep_going(session, runs.by_token(session, stays.token), res)

    def _after(
        self,
        session: Session,
        res: Resources,
        answers: Answers,
        rng: np.random.Generator,
        seats: list[Run],
    ) -> None:
        """The game between people is over (played out, ended, or taken over): whoever is
        still in the task plays the fallback team's rounds."""
        self.playing = False
        for run in seats:
            if run.state == "task" and (
                self.leaver is None or run.id != self.seats[self.leaver].id
            ):
                _finish(session, self.study, res, answers, rng, run)


def _hear(
    trial: TrialContent, res: Resources, team: Any | None, caption: str, rng: np.random.Generator
) -> str:
    """The listener's pick of a partner's caption: the team's listener hearing it (no
    noise), or at random."""
    if team is None or not play.reads_language(team):
        return str(trial.image_keys[int(rng.integers(len(trial.image_keys)))])
    classes = [res.image_class(i) for i in trial.image_ids]
    noise = np.zeros(team.comm_dim)
    heard = play.listen(res, team, caption, trial, classes, noise)
    return str(trial.image_keys[int(np.argmax(heard.probabilities))])


def _play_round(
    session: Session,
    run: Run,
    trial: TrialContent,
    res: Resources,
    answers: Answers,
    rng: np.random.Generator,
) -> None:
    """A game round as the pages play it: a caption of the target's class where the
    simulated participant speaks, a pick where the agent does."""
    if trial.role == "speaker":
        said = answers.captions[data.CLASSES.index(str(trial.target_class))]
        caption = said[int(rng.integers(len(said)))]
        # The caption file is what the simulated participant says, read or not.
        play.play(session, run, trial.public_id, res, message=caption, ask_unreadable=False)
    else:
        choice = _choose(trial, res, answers.team, rng)
        play.play(session, run, trial.public_id, res, choice=choice)


def _pilot_labels(trial: Any, rng: np.random.Generator) -> list[str]:
    if trial.check_word:
        return [trial.check_word, "pilot", "check"]
    return [str(trial.target_class), "pilot", f"label {int(rng.integers(1000))}"]


def _tally(report: PilotReport, p: Participant, rows: Iterable[Round]) -> None:
    outcome = p.outcome or "agent"
    report.outcomes[outcome] = report.outcomes.get(outcome, 0) + 1
    for row in rows:
        source = row.partner_source or "agent"
        s = report.partner_sources.setdefault(source, {"rounds": 0, "scored": 0, "correct": 0})
        s["rounds"] += 1
        if row.correct is not None:
            s["scored"] += 1
            s["correct"] += int(row.correct)
    group = p.condition.name if p.condition else ""
    g = report.groups.setdefault(group, {"participants": 0, "trials": 0, "scored": 0, "correct": 0})
    g["participants"] += 1
    report.participants += 1
    for trial in p.trials:
        g["trials"] += 1
        report.trials += 1
        if not trial.attention and trial.correct is not None:
            g["scored"] += 1
            g["correct"] += int(trial.correct)


def pilot_from_settings(
    ref: str,
    n: int,
    team_id: str | None,
    seed: int,
    captions: Path | None = None,
    leave_rate: float = 0.0,
) -> PilotReport:
    """Run a pilot against the database and models the ``PROTOCOMM_*`` settings name."""
    from app.services.assets.standalone import service_session

    with service_session() as (session, res):
        study = find_study(session, ref)
        return run_pilot(session, study, res, n, team_id, seed, captions, leave_rate)
