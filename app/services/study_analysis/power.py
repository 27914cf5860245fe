"""The sample size a study needs: agents.stats.power on the study's own answers.

The pilot is the study's real participants once each of the two compared groups has at
least MIN_PEOPLE of them (after the exclusion rules), otherwise its pilot runs
(``protocomm pilot``). Two groups are compared: ``baseline`` (default: the study's first
group) and ``other`` (default: the next); a game study's rounds of one ``role`` or of both.
Each simulated person answers as many trials as the pilot's median person.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from sqlalchemy.orm import Session

from agents.analysis import Response
from agents.errors import AnalysisError
from agents.game_analysis import PlayedRound
from agents.stats import clustered
from agents.stats import power as simulation
from agents.stats.exclusion import Rules, key_of
from app.models import Study
from app.services.analysis_view import screen_study
from app.services.errors import Invalid

MIN_PEOPLE = 2
"""People per group a pilot needs (the between-person variance needs two)."""
REPS = 1000
PAGE_REPS = 400
"""Simulated studies per N on the study page (the CLI and API default to REPS)."""


@dataclass(frozen=True)
class StudyPower:
    groups: tuple[str, str]
    source: str
    """"participants" (the study's real, analysed ones) or "pilot runs"."""
    people: tuple[int, int]
    """People per group in the pilot the model was fitted to."""
    role: str | None
    report: simulation.PowerReport

    def to_json(self) -> dict[str, object]:
        return {
            "groups": list(self.groups),
            "source": self.source,
            "pilot_people": list(self.people),
            "role": self.role,
            **self.report.to_json(),
        }


def study_power(
    study: Study,
    screened_rows: Sequence[Response | PlayedRound],
    effect: float | None = None,
    baseline: str | None = None,
    other: str | None = None,
    role: str | None = None,
    reps: int = REPS,
    seed: int = 0,
    recommend: bool = True,
) -> StudyPower:
    """Power of ``baseline`` vs ``other`` from the study's answers (screened with pilots);
    ``recommend``: also the N for each target power (seconds of simulation).

    Raises: Invalid for a study or groups with nothing to compare, a pilot too small, or an
        effect the model cannot have.
    """
    names = [c.name for c in study.conditions if c.source != "none"]
    first, second = _groups(names, baseline, other)
    if role is not None and study.kind != "game":
        raise Invalid("role applies to game studies only")
    rows = [r for r in screened_rows if role is None or getattr(r, "role", None) == role]
    real = [r for r in rows if not r.pilot]
    source, chosen = "participants", real
    if min(_people(real, first), _people(real, second)) < MIN_PEOPLE:
        source, chosen = "pilot runs", [r for r in rows if r.pilot]
    people = (_people(chosen, first), _people(chosen, second))
    if min(people) < MIN_PEOPLE:
        raise Invalid(
            f"power needs a pilot of {MIN_PEOPLE} or more participants in each of {first} and "
            f"{second} (it has {_people(real, first)} and {_people(real, second)} analysed, "
            f"{people[0]} and {people[1]} in pilot runs); run `protocomm pilot {study.slug}` "
            "or wait for more participants"
        )
    pair = [r for r in chosen if r.group in (first, second)]
    y = np.array([r.correct for r in pair], dtype=float)
    g = np.array([int(r.group == second) for r in pair])
    codes = np.unique([key_of(r) for r in pair], return_inverse=True)[1]
    person, group, right, total = clustered.person_counts(y, g, codes)
    fit = clustered.random_intercept(person, group, right, total)
    if fit is None:
        raise Invalid(
            f"the random-intercept model did not fit the {source} of {first} and {second}"
        )
    current = min(_people(real, first), _people(real, second))
    try:
        report = simulation.power_report(
            fit, int(np.median(total)), current, effect, reps, seed, recommend=recommend
        )
    except AnalysisError as exc:
        raise Invalid(str(exc)) from exc
    return StudyPower((first, second), source, people, role, report)


def _groups(names: list[str], baseline: str | None, other: str | None) -> tuple[str, str]:
    for name in (baseline, other):
        if name is not None and name not in names:
            raise Invalid(f"{name!r} is not a group of this study; its groups: {', '.join(names)}")
    first = (baseline or names[0]) if names else None
    rest = [n for n in names if n != first]
    second = other or (rest[0] if rest else None)
    if first is None or second is None or first == second:
        raise Invalid(
            "power compares two groups: this study has one (or the two named are the same)"
        )
    return first, second


def _people(rows: Sequence[Response | PlayedRound], group: str) -> int:
    return len({key_of(r) for r in rows if r.group == group})


def power_of(
    session: Session,
    study: Study,
    rules: Rules,
    effect: float | None = None,
    baseline: str | None = None,
    other: str | None = None,
    role: str | None = None,
    reps: int = REPS,
    seed: int = 0,
    recommend: bool = True,
) -> StudyPower:
    """``study_power`` of the study's answers screened under ``rules`` (pilot runs kept:
    they are the pilot where the study has no participants yet)."""
    if study.kind not in ("token", "game"):
        raise Invalid(f"a {study.kind} study has no comparison to have power for")
    if not 10 <= reps <= 100_000:
        raise Invalid("reps (simulated studies per N) must be 10 to 100000")
    screened, _flow = screen_study(session, study, dataclasses.replace(rules, pilots=False))
    return study_power(study, screened.kept, effect, baseline, other, role, reps, seed, recommend)


def power_from_settings(
    ref: str,
    effect: float | None,
    baseline: str | None,
    other: str | None,
    role: str | None,
    reps: int,
    seed: int,
) -> StudyPower:
    """``power_of`` the study ``ref`` (id or slug) in the database the settings name, under
    its own exclusion rules."""
    from app.services.assets.standalone import service_session
    from app.services.pilot import find_study
    from app.services.study_analysis.rules import study_rules

    with service_session() as (session, _res):
        study = find_study(session, ref)
        return power_of(
            session, study, study_rules(study), effect, baseline, other, role, reps, seed
        )


def format_power(result: StudyPower) -> str:
    """The report ``protocomm power`` prints."""
    r = result.report
    kind = "observed" if r.observed else "named"
    role = f" ({result.role} rounds)" if result.role else ""
    lines = [
        f"{result.groups[0]} vs {result.groups[1]}{role}, simulated from the {result.source} "
        f"({result.people[0]} and {result.people[1]} people): accuracy {r.accuracy[0]:.3f} vs "
        f"{r.accuracy[1]:.3f} ({kind} difference {r.effect:+.3f}), per-person intercept SD "
        f"{r.intercept_sd:.2f} (log-odds), {r.trials} answers per person",
        f"{r.reps} simulated studies per N, each tested by a Welch t-test on the people's "
        f"accuracies (alpha {r.alpha:g}); [95% Clopper-Pearson interval of the power]",
    ]
    if r.current is not None:
        c = r.current
        lines.append(f"now, {c.n} per group: power {c.power:.1%} [{c.low:.1%}, {c.high:.1%}]")
    for rec in r.recommendations:
        if rec.n is None or rec.at_n is None:
            lines.append(f"{rec.target:.0%} power: more than {simulation.MAX_N} per group")
            continue
        a = rec.at_n
        high = rec.n_high if rec.n_high is not None else f">{simulation.MAX_N}"
        lines.append(
            f"{rec.target:.0%} power: {rec.n} per group (power {a.power:.1%} "
            f"[{a.low:.1%}, {a.high:.1%}]; within the simulation's uncertainty "
            f"{rec.n_low}-{high})"
        )
    return "\n".join(lines)
