"""The exclusion rules of a study's analysis, in one place: every analysis, export flow and
power calculation screens its rows through ``screen``.

Participants are excluded whole, by the first rule that applies, in this order:
pilot runs, duplicates (a worker id already seen in an earlier run of the study: its later
runs), failed attention checks (a wrong answer to any check). Then the paper's time rule
drops single answers whose duration lies outside mean +- ``time_sds`` SDs of the kept
answers (within each pool: the game's roles); a participant with no answer left counts as
excluded by it. Defaults follow the paper: pilots and duplicates out, failed checks kept
(the paper reports none), the 3-SD time rule on.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Generic, Protocol, TypeVar

import numpy as np

RULES = ("pilot", "duplicate", "failed_check", "time")
"""The exclusion rules, in the order they apply."""
RULE_TITLES = {
    "pilot": "pilot runs",
    "duplicate": "duplicates (worker id of an earlier run)",
    "failed_check": "failed an attention check",
    "time": "every answer outside the time rule",
}


@dataclass(frozen=True)
class Rules:
    """Which exclusion rules apply; the defaults are the paper's."""

    pilots: bool = True
    duplicates: bool = True
    failed_checks: bool = False
    time_sds: float | None = 3.0
    """Drop answers outside mean +- this many SDs of duration; None: the rule is off."""


class Screenable(Protocol):
    """What screening needs of an answer (a token trial or a game round)."""

    @property
    def worker(self) -> str: ...
    @property
    def participant(self) -> str: ...
    @property
    def pilot(self) -> bool: ...
    @property
    def attention(self) -> bool: ...
    @property
    def correct(self) -> bool: ...
    @property
    def duration_ms(self) -> float: ...


R = TypeVar("R", bound=Screenable)


@dataclass(frozen=True)
class Screened(Generic[R]):
    kept: list[R]
    """The scored answers (no attention checks) the analysis uses."""
    excluded: dict[str, str] = field(default_factory=dict)
    """Participant -> the rule (one of RULES) that excluded them."""
    dropped_by_time: int = 0
    """Scored answers the time rule dropped (of participants not excluded before it)."""
    dropped_by_checks: int = 0
    """Scored answers of participants excluded for a failed check."""
    failed_checks: int = 0
    """Participants (not pilots or duplicates) who failed at least one check."""


def key_of(row: Screenable) -> str:
    """The participant an answer belongs to (an export without participant ids: the worker)."""
    return row.participant or row.worker


def screen(rows: Sequence[R], rules: Rules, pool: Callable[[R], str] = lambda r: "") -> Screened[R]:
    """Apply the rules to answers in export order (participants in order of entry)."""
    excluded: dict[str, str] = {}
    first_run: dict[str, str] = {}
    for r in rows:
        who = key_of(r)
        if who in excluded:
            continue
        if rules.pilots and r.pilot:
            excluded[who] = "pilot"
        elif rules.duplicates and first_run.setdefault(r.worker, who) != who:
            excluded[who] = "duplicate"
    failed = {key_of(r) for r in rows if r.attention and not r.correct} - set(excluded)
    if rules.failed_checks:
        excluded.update(dict.fromkeys(failed, "failed_check"))
    scored = [r for r in rows if not r.attention]
    by_checks = sum(excluded.get(key_of(r)) == "failed_check" for r in scored)
    remaining = [r for r in scored if key_of(r) not in excluded]
    pools: dict[str, list[R]] = {}
    for r in remaining:
        pools.setdefault(pool(r), []).append(r)
    kept = [r for rows_ in pools.values() for r in time_filter(rows_, rules.time_sds)]
    left = {key_of(r) for r in kept}
    excluded.update({key_of(r): "time" for r in remaining if key_of(r) not in left})
    return Screened(kept, excluded, len(remaining) - len(kept), by_checks, len(failed))


class Timed(Protocol):
    @property
    def duration_ms(self) -> float: ...


T = TypeVar("T", bound=Timed)


def time_filter(rows: Sequence[T], sds: float | None) -> list[T]:
    """Keep answers within mean +- ``sds`` standard deviations of duration (of ``rows``)."""
    if sds is None or len(rows) < 2:
        return list(rows)
    durations = np.array([r.duration_ms for r in rows])  # (n,)
    mean, sd = float(durations.mean()), float(durations.std())
    return [r for r in rows if abs(r.duration_ms - mean) <= sds * sd]


def flow_counts(
    rows: Sequence[R], screened: Screened[R], group_of: Callable[[R], str]
) -> dict[str, dict[str, int]]:
    """Per group (sorted): participants with answers, excluded by each rule, analysed."""
    group_by_person: dict[str, str] = {}
    for r in rows:
        group_by_person.setdefault(key_of(r), group_of(r))
    flow: dict[str, dict[str, int]] = {}
    for group in sorted(set(group_by_person.values())):
        people = [p for p, g in group_by_person.items() if g == group]
        counts = {"answered": len(people)}
        counts.update({rule: 0 for rule in RULES})
        for p in people:
            if p in screened.excluded:
                counts[screened.excluded[p]] += 1
        counts["analysed"] = counts["answered"] - sum(counts[rule] for rule in RULES)
        flow[group] = counts
    return flow
