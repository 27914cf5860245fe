"""The paper's robustness and uniform tables: each cell's median and standard error."""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from agents.selfplay.rows import ROWS_BY_KEY, Method
from agents.selfplay.training import TeamScore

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


def summarize(scores: Iterable[TeamScore]) -> dict[tuple[str, str], Cell]:
    """(row, method) -> Cell; the standard error is the sample std / sqrt(n)."""
    groups: dict[tuple[str, str], list[float]] = {}
    for score in scores:
        groups.setdefault((score.row, score.method), []).append(score.reward)
    cells = {}
    for key, values in groups.items():
        se = statistics.stdev(values) / math.sqrt(len(values)) if len(values) > 1 else float("nan")
        cells[key] = Cell(statistics.median(values), se, len(values))
    return cells


def format_tables(cells: dict[tuple[str, str], Cell], rows: Sequence[str]) -> str:
    """Both tables as text, each method's median (standard error) n=teams beside the paper's."""
    lines: list[str] = []
    for table, methods in LAYOUT:
        chosen = [ROWS_BY_KEY[k] for k in rows if ROWS_BY_KEY[k].table == table]
        if not chosen:
            continue
        lines.append(f"{table} table: median (standard error) over n teams, beside the paper's")
        header = "".join(f"{m:<20s}{'paper':<14s}" for m in methods)
        lines.append(f"{'env  dist.  sigma  c':22s}{header}".rstrip())
        for row in chosen:
            parts = []
            for method in methods:
                ours = _format_cell(cells.get((row.key, method)))
                median, se = row.paper[method]
                parts.append(f"{ours:<20s}{f'{median:g} ({se:g})':<14s}")
            lines.append(f"{row.label:22s}" + "".join(parts).rstrip())
        lines.append("")
    return "\n".join(lines).rstrip()


def _format_cell(cell: Cell | None) -> str:
    if cell is None:
        return "-"
    se = f"{cell.stderr:.1f}" if cell.teams > 1 else "-"  # one team has no standard error
    return f"{cell.median:.1f} ({se}) n={cell.teams}"
