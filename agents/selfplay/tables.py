"""The paper's robustness and uniform tables: each cell's median and standard error.

Given the rows' oracle floors, each cell also counts how many of its teams use the
channel: a team whose return stays near the silent floor (the best a mover that never
hears the target does) learned the prior but not to communicate, and one well below it
drives away from the landmarks (a run that diverged).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace

from agents.selfplay.oracle import OracleScore
from agents.selfplay.rows import ROWS_BY_KEY, Method
from agents.selfplay.training import TeamScore

CHANNEL_USE_MARGIN = 0.1
"""A team talks if it beats the silent floor by this fraction of the way to the channel
oracle, and is below the floor if it trails it by as much (about 17 of the 167 between
-200 and -33 in the target worlds)."""
CHANNEL_USE_LEGEND = (
    "talk: teams that use the channel (beat the silent floor, oracle.silent); "
    "below: teams well below that floor (runs that diverged)"
)

LAYOUT: tuple[tuple[str, tuple[Method, ...]], ...] = (
    ("robustness", ("proto", "one-hot")),
    ("uniform", ("cont", "proto", "one-hot")),
)
"""Each table and its method columns, in the paper's order."""


@dataclass(frozen=True)
class Cell:
    """Median and standard error of one (row, method) over its teams."""

    median: float
    stderr: float
    teams: int
    talking: int | None = None
    """Teams that use the channel (see :func:`channel_use`); None when no floors were given."""
    below_floor: int | None = None
    """Teams below the silent floor: runs that learned to drive away from the landmarks."""


def channel_use(reward: float, floor: OracleScore) -> int:
    """+1: the team talks; 0: it scores about the silent floor; -1: well below the floor."""
    margin = CHANNEL_USE_MARGIN * (floor.channel - floor.silent)
    if reward > floor.silent + margin:
        return 1
    return -1 if reward < floor.silent - margin else 0


def summarize(
    scores: Iterable[TeamScore], floors: Mapping[str, OracleScore] | None = None
) -> dict[tuple[str, str], Cell]:
    """(row, method) -> Cell; the standard error is the sample std / sqrt(n).

    ``floors``: each row's oracle scores, to count the teams that use the channel.
    """
    groups: dict[tuple[str, str], list[float]] = {}
    for score in scores:
        groups.setdefault((score.row, score.method), []).append(score.reward)
    cells = {}
    for key, values in groups.items():
        se = statistics.stdev(values) / math.sqrt(len(values)) if len(values) > 1 else float("nan")
        cell = Cell(statistics.median(values), se, len(values))
        if floors is not None and key[0] in floors:
            uses = [channel_use(value, floors[key[0]]) for value in values]
            cell = replace(cell, talking=uses.count(1), below_floor=uses.count(-1))
        cells[key] = cell
    return cells


def format_tables(cells: dict[tuple[str, str], Cell], rows: Sequence[str]) -> str:
    """Both tables as text, each method's median (standard error) n=teams beside the paper's."""
    lines: list[str] = []
    for table, methods in LAYOUT:
        chosen = [ROWS_BY_KEY[k] for k in rows if ROWS_BY_KEY[k].table == table]
        if not chosen:
            continue
        lines.append(f"{table} table: median (standard error) over n teams, beside the paper's")
        header = "".join(f"{m:<34s}{'paper':<14s}" for m in methods)
        lines.append(f"{'env  dist.  sigma  c':22s}{header}".rstrip())
        for row in chosen:
            parts = []
            for method in methods:
                ours = _format_cell(cells.get((row.key, method)))
                median, se = row.paper[method]
                parts.append(f"{ours:<34s}{f'{median:g} ({se:g})':<14s}")
            lines.append(f"{row.label:22s}" + "".join(parts).rstrip())
        lines.append("")
    return "\n".join(lines).rstrip()


def _format_cell(cell: Cell | None) -> str:
    if cell is None:
        return "-"
    se = f"{cell.stderr:.1f}" if cell.teams > 1 else "-"  # one team has no standard error
    text = f"{cell.median:.1f} ({se}) n={cell.teams}"
    if cell.talking is not None:
        text += f" talk={cell.talking}"
        text += f" below={cell.below_floor}" if cell.below_floor else ""
    return text
