"""The exclusion rules on hand-made answers: each participant is excluded by the first rule
that applies, the time rule drops answers, and the flow adds up."""

from __future__ import annotations

from agents.analysis import Response
from agents.stats.exclusion import Rules, flow_counts, screen


def answers(group: str, participant: str, worker: str, n: int = 4, **kw: object) -> list:
    duration = float(kw.pop("duration", 1000.0))  # type: ignore[arg-type]
    return [
        Response(group, worker, True, duration + i, participant=participant, **kw)  # type: ignore[arg-type]
        for i in range(n)
    ]


ROWS = [
    *answers("A", "1", "w1"),
    *answers("A", "2", "w2"),
    *answers("A", "3", "w1"),  # w1 again: a duplicate of run 1
    *answers("B", "4", "w4", pilot=True),
    *answers("B", "5", "w5"),
    Response("B", "w6", False, 900.0, attention=True, participant="6"),  # fails a check
    *answers("B", "6", "w6"),
    *answers("B", "7", "w7", n=2, duration=9e9),  # every answer far too slow
    *[r for p in "89" for r in answers("A", p, f"w{p}")],
]


def test_each_rule_excludes_its_participants_in_order() -> None:
    rules = Rules(failed_checks=True, time_sds=2.0)
    screened = screen(ROWS, rules)
    assert screened.excluded == {"3": "duplicate", "4": "pilot", "6": "failed_check", "7": "time"}
    assert screened.dropped_by_time == 2 and screened.dropped_by_checks == 4
    assert screened.failed_checks == 1 and not any(r.attention for r in screened.kept)
    assert {r.participant for r in screened.kept} == {"1", "2", "5", "8", "9"}
    flow = flow_counts(ROWS, screened, lambda r: r.group)
    assert flow == {
        "A": {
            "answered": 5,
            "pilot": 0,
            "duplicate": 1,
            "failed_check": 0,
            "time": 0,
            "analysed": 4,
        },
        "B": {
            "answered": 4,
            "pilot": 1,
            "duplicate": 0,
            "failed_check": 1,
            "time": 1,
            "analysed": 1,
        },
    }


def test_rules_switched_off_keep_everyone() -> None:
    screened = screen(
        ROWS, Rules(pilots=False, duplicates=False, failed_checks=False, time_sds=None)
    )
    assert screened.excluded == {} and len(screened.kept) == len(ROWS) - 1
    # A failed check is still counted where it does not exclude.
    assert screened.failed_checks == 1 and screened.dropped_by_checks == 0


def test_a_pilot_is_excluded_as_a_pilot_first() -> None:
    """A pilot who also repeats a worker id counts once, as a pilot."""
    rows = [*answers("A", "1", "w1"), *answers("A", "2", "w1", pilot=True)]
    assert screen(rows, Rules()).excluded == {"2": "pilot"}
