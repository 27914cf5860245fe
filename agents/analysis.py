"""The user study's analysis: per-group accuracy, binomial tests, Pearson chi-square.

Follows the paper's appendix: trials completed in extremely short or long time
(outside 3 standard deviations of the completion time, over all trials) are dropped;
the baseline group is compared with the pooled other groups and with each group by
a Pearson chi-square test on the 2x2 table (group x correct) without continuity
correction. Every group is also tested against chance (binomial), so a study with a
single group, or no baseline, is analyzed too. For the paper's table (BERT 393/597 vs
pooled Proto 1035/1496) this gives chi2(1, N=2093) = 3.21, p = .073.

That chi-square treats answers as independent; the primary test of each comparison is
agents.stats.clustered's (participants as clusters), reported beside it. Which answers
count is agents.stats.exclusion's (pilot runs, duplicates, failed checks, the time rule).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Protocol, TypeVar

import numpy as np
from pydantic import Field, model_validator
from scipy import stats

from agents.config import settings
from agents.errors import AnalysisError
from agents.stats import clustered, exclusion

REQUIRED_COLUMNS = ("group", "worker_id", "correct", "duration_ms")
TRUE = {"1", "true", "True", "TRUE", "yes"}
FALSE = {"0", "false", "False", "FALSE", "no"}


@settings
class AnalysisConfig:
    """How an export is analyzed; defaults follow the paper."""

    baseline: str | None = None
    """The group compared with the others (the paper's BERT group); none: no comparison,
    only each group against chance."""
    exclude: tuple[str, ...] = ()
    """Groups left out entirely (the paper's second test drops Proto-1)."""
    sd_filter: Annotated[float, Field(gt=0)] | None = 3.0
    """Drop trials whose duration is outside mean +- this many SDs; None keeps all."""
    chance: Annotated[float, Field(gt=0, lt=1)] = 0.5
    """Accuracy under guessing (two images)."""
    drop_failed_checks: bool = False
    """Drop every trial of a worker who failed an attention check (off, as in the paper)."""
    drop_duplicates: bool = True
    """Drop the later runs of a worker id seen in an earlier run."""
    drop_pilots: bool = True
    """Drop pilot runs (rows with pilot=1)."""

    @model_validator(mode="after")
    def _baseline_is_kept(self) -> AnalysisConfig:
        check_baseline_kept(self.baseline, self.exclude)
        return self

    def rules(self) -> exclusion.Rules:
        return exclusion.Rules(
            self.drop_pilots, self.drop_duplicates, self.drop_failed_checks, self.sd_filter
        )


def check_baseline_kept(baseline: str | None, exclude: tuple[str, ...]) -> None:
    """Raises ValueError (a config validator's error) when the baseline is excluded."""
    if baseline is not None and baseline in exclude:
        raise ValueError(f"the baseline group {baseline!r} cannot also be excluded")


def check_known_groups(exclude: tuple[str, ...], present: set[str]) -> None:
    """Raises AnalysisError when ``--exclude`` names a group the export does not have."""
    unknown = [g for g in exclude if g not in present]
    if unknown:
        raise AnalysisError(
            f"--exclude names unknown group(s) {unknown}; groups: {sorted(present)}"
        )


class Scored(Protocol):
    """What the statistics need of a trial (a Response, or a game round)."""

    @property
    def worker(self) -> str: ...
    @property
    def correct(self) -> bool: ...
    @property
    def duration_ms(self) -> float: ...
    @property
    def image(self) -> str: ...


S = TypeVar("S", bound=Scored)


@dataclass(frozen=True)
class Response:
    """One scored trial of an export."""

    group: str
    worker: str
    correct: bool
    duration_ms: float
    attention: bool = False
    """An attention-check trial: never scored, only used to find inattentive workers."""
    participant: str = ""
    """The run's participant id (empty in exports without one: the worker is the run)."""
    pilot: bool = False
    image: str = ""
    """The target image's id (empty in exports without one)."""


@dataclass(frozen=True)
class GroupStats:
    samples: int
    unique_workers: int
    correct: int
    accuracy: float
    ci_low: float
    ci_high: float
    binom_p: float


@dataclass(frozen=True)
class ChiSquare:
    chi2: float
    p: float
    dof: int
    n: int


@dataclass(frozen=True)
class Analysis:
    groups: dict[str, GroupStats]
    pooled: ChiSquare | None
    """The baseline against the pooled other groups; None without a baseline or others."""
    per_group: dict[str, ChiSquare]
    dropped_by_time: int
    kept: int
    failed_checks: int = 0
    """Workers who failed at least one attention check."""
    dropped_by_checks: int = 0
    """Trials dropped because their worker failed a check (drop_failed_checks)."""
    pooled_clustered: clustered.Clustered | None = None
    """The primary test of ``pooled``: participants as clusters."""
    per_group_clustered: dict[str, clustered.Clustered] = field(default_factory=dict)
    flow: dict[str, dict[str, int]] = field(default_factory=dict)
    """Per group: participants with answers, excluded by each rule, analysed."""

    def to_json(self) -> dict[str, object]:
        """The shape ``protocomm analyze --json`` prints."""
        return {
            "primary": clustered.PRIMARY,
            "pooled_clustered": self.pooled_clustered.to_json() if self.pooled_clustered else None,
            "per_group_clustered": {n: c.to_json() for n, c in self.per_group_clustered.items()},
            "paper_test": clustered.PAPER,
            "flow": self.flow,
            "groups": {
                name: {
                    "samples": g.samples,
                    "unique_workers": g.unique_workers,
                    "accuracy": _finite(g.accuracy),
                    "correct": g.correct,
                    "ci95": [_finite(g.ci_low), _finite(g.ci_high)],
                    "binom_p": _finite(g.binom_p),
                }
                for name, g in self.groups.items()
            },
            "pooled": vars_of(self.pooled) if self.pooled else None,
            "per_group": {name: vars_of(c) for name, c in self.per_group.items()},
            "dropped_by_time": self.dropped_by_time,
            "kept": self.kept,
            "workers_failing_checks": self.failed_checks,
            "dropped_by_checks": self.dropped_by_checks,
        }


def vars_of(c: ChiSquare) -> dict[str, float | int | None]:
    return {"chi2": _finite(c.chi2), "p": _finite(c.p), "dof": c.dof, "n": c.n}


def _finite(value: float) -> float | None:
    """NaN (an undefined statistic, e.g. a group with no answers) becomes JSON null."""
    return None if math.isnan(value) else value


def flag_value(value: str, column: str, line: int) -> bool:
    if value in TRUE:
        return True
    if value in FALSE:
        return False
    raise AnalysisError(f"line {line}: {column} must be 1/0 or true/false, got {value!r}")


def read_export(path: Path) -> list[Response]:
    """Read a responses CSV (as the service exports it).

    Attention-check rows are kept, flagged, and never scored; rows without an answer
    (``correct`` empty) are skipped.
    """
    return parse_rows(read_csv(path)[1])


def read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    """An export's column names and rows; a file that cannot be read is an AnalysisError."""
    try:
        with Path(path).open(newline="", encoding="utf-8-sig") as handle:
            reader = csv.DictReader(handle)
            rows = list(reader)
            return list(reader.fieldnames or []), rows
    except FileNotFoundError as exc:
        raise AnalysisError(f"{path} does not exist") from exc
    except IsADirectoryError as exc:
        raise AnalysisError(f"{path} is a folder, not a CSV export") from exc
    except UnicodeDecodeError as exc:
        raise AnalysisError(f"{path} is not a UTF-8 CSV ({exc.reason})") from exc


def parse_rows(rows: Iterable[Mapping[str, str]]) -> list[Response]:
    """Responses from CSV rows (dicts); see read_export."""
    responses: list[Response] = []
    columns_checked = False
    for line, row in enumerate(rows, start=2):
        if not columns_checked:
            missing = [c for c in REQUIRED_COLUMNS if c not in row]
            if missing:
                raise AnalysisError(f"the export lacks the column(s) {', '.join(missing)}")
            columns_checked = True
        if not (row["correct"] or "").strip():
            continue
        try:
            duration = float(row["duration_ms"])
        except ValueError as exc:
            raise AnalysisError(f"line {line}: duration_ms must be a number") from exc
        responses.append(
            Response(
                group=row["group"].lstrip("'"),
                worker=row["worker_id"],
                correct=flag_value(row["correct"].strip(), "correct", line),
                duration_ms=duration,
                attention=(row.get("attention_check") or "").strip() in TRUE,
                participant=(row.get("participant_id") or "").strip(),
                pilot=(row.get("pilot") or "").strip() in TRUE,
                image=(row.get("target_image") or "").strip(),
            )
        )
    return responses


def wilson(correct: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson 95% interval of a proportion."""
    if n == 0:
        return (math.nan, math.nan)
    p = correct / n
    denom = 1 + z * z / n
    center = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, center - half), min(1.0, center + half))


def chi_square(a: tuple[int, int], b: tuple[int, int]) -> ChiSquare:
    """Pearson chi-square (no continuity correction) of two (correct, n) counts."""
    return chi_square_table([a, b])


def chi_square_table(counts: Sequence[tuple[int, int]]) -> ChiSquare:
    """Pearson chi-square of a groups x (correct, wrong) table from (correct, n) counts;
    no continuity correction. NaN when a group or an outcome has no count."""
    table = np.array([[c, n - c] for c, n in counts])  # (groups, correct/wrong)
    if (table.sum(axis=0) == 0).any() or (table.sum(axis=1) == 0).any():
        return ChiSquare(math.nan, math.nan, 1, int(table.sum()))
    result = stats.chi2_contingency(table, correction=False)
    return ChiSquare(
        float(result.statistic), float(result.pvalue), int(result.dof), int(table.sum())
    )


def group_stats(responses: Sequence[Scored], chance: float) -> GroupStats:
    n = len(responses)
    correct = sum(r.correct for r in responses)
    low, high = wilson(correct, n)
    p = float(stats.binomtest(correct, n, chance).pvalue) if n else math.nan
    return GroupStats(
        samples=n,
        unique_workers=len({r.worker for r in responses}),
        correct=correct,
        accuracy=correct / n if n else math.nan,
        ci_low=low,
        ci_high=high,
        binom_p=p,
    )


def analyze(responses: Sequence[Response], cfg: AnalysisConfig) -> Analysis:
    """Per-group statistics (binomial against chance) and the baseline's chi-square tests.

    Raises: AnalysisError when no scored trial is left, or the baseline has none.
    """
    screened, flow = screen_responses(responses, cfg)
    by_group: dict[str, list[Response]] = {}
    for r in screened.kept:
        by_group.setdefault(r.group, []).append(r)
    if not by_group:
        raise AnalysisError("no scored responses are left to analyze")
    if cfg.baseline is not None and cfg.baseline not in by_group:
        raise AnalysisError(
            f"the baseline group {cfg.baseline!r} has no responses; groups: {sorted(by_group)}"
        )
    groups = {name: group_stats(by_group[name], cfg.chance) for name in sorted(by_group)}
    pooled, per_group = compare_with_baseline(groups, cfg.baseline)
    pooled_c, per_group_c = clustered_with_baseline(
        {name: by_group[name] for name in groups}, cfg.baseline, exclusion.key_of
    )
    return Analysis(
        groups,
        pooled,
        per_group,
        screened.dropped_by_time,
        len(screened.kept),
        failed_checks=screened.failed_checks,
        dropped_by_checks=screened.dropped_by_checks,
        pooled_clustered=pooled_c,
        per_group_clustered=per_group_c,
        flow=flow,
    )


def screen_responses(
    responses: Sequence[Response], cfg: AnalysisConfig
) -> tuple[exclusion.Screened[Response], dict[str, dict[str, int]]]:
    """The responses the analysis keeps (cfg's groups, its exclusion rules) and the flow:
    per group, participants with answers, excluded by each rule, analysed."""
    check_known_groups(cfg.exclude, {r.group for r in responses})
    chosen = [r for r in responses if r.group not in cfg.exclude]
    screened = exclusion.screen(chosen, cfg.rules())
    return screened, exclusion.flow_counts(chosen, screened, lambda r: r.group)


def clustered_with_baseline(
    by_group: Mapping[str, Sequence[S]], baseline: str | None, cluster: Callable[[S], str]
) -> tuple[clustered.Clustered | None, dict[str, clustered.Clustered]]:
    """The clustered tests beside compare_with_baseline's chi-squares (same pairs)."""
    others = [name for name in by_group if name != baseline]
    if baseline is None or not others:
        return None, {}
    base = by_group[baseline]
    pooled = clustered.compare_sets(
        {baseline: base, "pooled others": [r for n in others for r in by_group[n]]}, cluster
    )
    per_group = {
        name: clustered.compare_sets({baseline: base, name: by_group[name]}, cluster)
        for name in others
    }
    return pooled, per_group


def compare_with_baseline(
    groups: dict[str, GroupStats], baseline: str | None
) -> tuple[ChiSquare | None, dict[str, ChiSquare]]:
    """The baseline against the pooled others and against each; (None, {}) if no pair."""
    others = [g for name, g in groups.items() if name != baseline]
    if baseline is None or not others:
        return None, {}
    base = groups[baseline]
    pooled = chi_square(
        (base.correct, base.samples),
        (sum(g.correct for g in others), sum(g.samples for g in others)),
    )
    per_group = {
        name: chi_square((base.correct, base.samples), (g.correct, g.samples))
        for name, g in groups.items()
        if name != baseline
    }
    return pooled, per_group


def format_report(result: Analysis, cfg: AnalysisConfig) -> str:
    """A plain-text table and test lines, as ``protocomm analyze`` prints them."""
    header = f"{'group':12s} {'samples':>7s} {'workers':>7s} {'accuracy':>8s}"
    lines = [header + "  95% CI          binomial p"]
    for name, g in result.groups.items():
        lines.append(
            f"{name:12s} {g.samples:7d} {g.unique_workers:7d} {g.accuracy:8.2%}  "
            f"[{g.ci_low:.3f}, {g.ci_high:.3f}]  {g.binom_p:.3g}"
        )
    if result.pooled is not None:
        lines += comparison_lines(
            f"{cfg.baseline} vs pooled others", result.pooled, result.pooled_clustered
        )
    else:
        lines.append("no baseline comparison: each group is tested against chance only")
    for name, c in result.per_group.items():
        lines += comparison_lines(
            f"{cfg.baseline} vs {name}", c, result.per_group_clustered.get(name)
        )
    filt = "off" if cfg.sd_filter is None else f"{cfg.sd_filter:g} SD"
    lines.append(f"time filter {filt}: dropped {result.dropped_by_time}, kept {result.kept}")
    checks = f"{result.failed_checks} worker(s) failed an attention check"
    if cfg.drop_failed_checks:
        checks += f"; their {result.dropped_by_checks} trials were dropped"
    lines.append(checks)
    lines += flow_lines(result.flow)
    return "\n".join(lines)


def chi_text(c: ChiSquare) -> str:
    return f"chi2({c.dof}, N={c.n}) = {c.chi2:.2f}, p = {c.p:.3g}"


def comparison_lines(label: str, chi: ChiSquare, test: clustered.Clustered | None) -> list[str]:
    """A comparison as reports print it: the primary clustered test, the paper's beside."""
    lines = [f"{label}: {chi_text(chi)}  [{clustered.PAPER}]"]
    if test is not None:
        lines.append(f"  primary: {clustered.text(test)}")
    return lines


def flow_lines(flow: Mapping[str, Mapping[str, int]]) -> list[str]:
    """The participants each rule excluded, per group (the export's part of the flow)."""
    lines = ["participants with answers, excluded by each rule, analysed:"]
    for group, counts in flow.items():
        rules = ", ".join(f"{exclusion.RULE_TITLES[r]} {counts[r]}" for r in exclusion.RULES)
        lines.append(
            f"  {group}: {counts['answered']} answered; excluded: {rules}; "
            f"{counts['analysed']} analysed"
        )
    return lines
