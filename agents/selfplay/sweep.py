"""A self-play sweep: every (row, method, seed) team of some table rows, run by agents.runner.

Each team is one CSV row keyed ``row|method|s<seed>|e<episodes>`` (e.g.
``tri-unif|proto|s0|e10000``), appended as it finishes, so an interrupted sweep resumes
where it stopped; a CSV whose teams trained with other settings is refused.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any, cast

from pydantic import Field, field_validator

from agents import runner
from agents.config import as_json, settings
from agents.errors import DataError
from agents.selfplay.rows import ROWS_BY_KEY, Method
from agents.selfplay.training import TeamScore, TrainingConfig, train_team

CSV_FIELDS = ("key", "row", "method", "seed", "episodes", "reward", "wall_s")
SPEED_ONLY = frozenset({"threads"})
"""Training settings that change how fast a team trains, not the team (not recorded)."""


@settings
class SweepConfig:
    """A sweep over table rows, methods and seeds; defaults are the paper's protocol."""

    rows: Annotated[tuple[str, ...], Field(min_length=1)] = tuple(ROWS_BY_KEY)
    """Row keys to run (see agents.selfplay.rows.ROWS)."""
    seeds: Annotated[int, Field(ge=1)] = 5
    """Teams per cell; team i uses seed i."""
    training: TrainingConfig = TrainingConfig()
    """How every team trains and is scored."""

    @field_validator("rows")
    @classmethod
    def _known_rows(cls, rows: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [key for key in rows if key not in ROWS_BY_KEY]
        if unknown:
            raise ValueError(
                f"unknown row(s) {', '.join(unknown)}; expected some of {', '.join(ROWS_BY_KEY)}"
            )
        if len(set(rows)) < len(rows):
            raise ValueError(f"rows must not repeat, got {', '.join(rows)}")
        return rows


@dataclass(frozen=True)
class Job:
    """One team to train and score."""

    row: str
    method: Method
    seed: int
    training: TrainingConfig

    @property
    def episodes(self) -> int:
        """The team's training episodes (the row's, scaled)."""
        return self.training.episodes(ROWS_BY_KEY[self.row])

    @property
    def key(self) -> str:
        """What the CSV records the team under, e.g. "tri-unif|proto|s0|e10000"."""
        return f"{self.row}|{self.method}|s{self.seed}|e{self.episodes}"


def jobs_for(sweep: SweepConfig) -> list[Job]:
    """Every (row, method, seed) of the sweep, seed-major so every cell fills evenly."""
    return [
        Job(key, method, seed, sweep.training)
        for seed in range(sweep.seeds)
        for key in sweep.rows
        for method in ROWS_BY_KEY[key].paper
    ]


def train_job(job: Job) -> runner.Outcome:
    """The runner's work: train one team, its score as the CSV row."""
    _, score = train_team(ROWS_BY_KEY[job.row], job.method, job.seed, job.training)
    return runner.Outcome(row={"key": job.key, **asdict(score)})


def recorded_settings(sweep: SweepConfig) -> dict[str, Any]:
    """The training settings every team of one CSV must share."""
    training = as_json(sweep.training)
    return {name: value for name, value in training.items() if name not in SPEED_ONLY}


def describe_team(row: Mapping[str, Any]) -> str:
    """A finished team as one line, e.g. "9p-c9 proto seed 0: -65.3 (48 s)"."""
    return (
        f"{row['row']} {row['method']} seed {row['seed']}: "
        f"{float(row['reward']):.1f} ({float(row['wall_s']):.0f} s)"
    )


def run_sweep(
    sweep: SweepConfig,
    path: Path,
    executor: runner.ExecutorConfig | None = None,
    describe: Callable[[Mapping[str, Any]], str] | None = None,
) -> list[TeamScore]:
    """Train every team of the sweep not yet in ``path`` (resumable), appending each.

    Args:
        executor: where teams train (None: two local worker processes).
        describe: a line to print per finished team (e.g. :func:`describe_team`).

    Returns: every recorded team of the sweep's jobs (old and new), in job order.
    """
    rows = runner.run(
        jobs_for(sweep),
        train_job,
        path,
        CSV_FIELDS,
        recorded_settings(sweep),
        executor or runner.ExecutorConfig(),
        describe=describe,
    )
    return [team_score(row) for row in rows]


def team_score(row: Mapping[str, str]) -> TeamScore:
    """A CSV row read back as the team's score."""
    return TeamScore(
        row["row"],
        cast(Method, row["method"]),
        int(row["seed"]),
        int(row["episodes"]),
        float(row["reward"]),
        float(row["wall_s"]),
    )


def read_scores(path: Path) -> list[TeamScore]:
    """Every team in a self-play CSV (also one written before the key column)."""
    rows = runner.read_rows(path)
    needed = set(CSV_FIELDS) - {"key"}
    if rows and not needed <= rows[0].keys():
        raise DataError(
            f"{path} is not a self-play sweep CSV (expected columns {', '.join(CSV_FIELDS)})"
        )
    return [team_score(row) for row in rows]
