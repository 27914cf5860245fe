"""The analysis of a game study's rounds.csv: accuracy, tests between conditions, learning.

A game round is scored like a token-study trial (right or wrong), so the statistics are
the responses analysis's (agents.analysis): accuracy with its Wilson 95% interval and a
binomial test against chance (1/k with k pictures per round), Pearson chi-square tests
between conditions without continuity correction, and the paper's 3-SD completion-time
filter, applied within each role (writing a message takes longer than picking a picture).
Added here:

- accuracy by condition x role x seen/held-out target x block of rounds (block b holds
  the round numbers (b - 1) B + 1 .. b B; round numbers count from 1, as the participant
  saw them: the CSV's ``round`` + 1);
- per role, a chi-square test over all conditions (for two conditions the paper's 2x2
  test), or, with a baseline, the baseline against the pooled others and against each;
- learning: a logistic regression (statsmodels' maximum likelihood) of correctness on
  round number per condition, and per role too where a condition's participants play
  both; its slope (change in log-odds per round) with a Wald 95% interval and p-value,
  rounds treated as independent. Data that determine no finite slope (one round number,
  all right or all wrong, correctness separated by round number) get a sentence instead.

The chi-squares and that slope treat rounds as independent (the paper's way); beside each
is the primary test, participants as clusters (agents.stats.clustered: GEE, exchangeable,
robust SEs, clustered by the pair where two people played a round together). Which rounds
count is agents.stats.exclusion's: pilot runs, duplicates and the time rule within each role.

Games between people: a group whose participants play each other ("partner: human") is
compared with the agent groups as one more condition (human-human vs human-agent); its
rounds played with the group's fallback team, after the lobby's wait or after a partner
left, are conditions of their own, "GROUP · fallback" and "GROUP · takeover" (rounds.csv's
``partner_source``). A round two people played has two rows, the speaker's and the
listener's: each role counts it once, and the learning fit over both roles counts it once.

Game studies have no attention checks; pilots and unfinished runs are left out by the
export unless it included them.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Annotated

import numpy as np
from pydantic import Field, model_validator
from statsmodels.discrete.discrete_model import Logit

from agents.analysis import (
    TRUE,
    ChiSquare,
    GroupStats,
    check_baseline_kept,
    check_known_groups,
    chi_square_table,
    clustered_with_baseline,
    compare_with_baseline,
    comparison_lines,
    flag_value,
    flow_lines,
    group_stats,
    vars_of,
)
from agents.config import settings
from agents.errors import AnalysisError
from agents.stats import clustered, exclusion

ROLES = ("speaker", "listener")
"""The participant's role in a round, as rounds.csv names it."""
TARGETS = ("all", "seen", "held-out")
REQUIRED_COLUMNS = (
    "group",
    "worker_id",
    "round",
    "role",
    "held_out",
    "candidates",
    "correct",
    "duration_ms",
)
BOTH = "both"
"""A learning fit over a condition's rounds of both roles."""
PARTNERS = ("agent", "human", "fallback", "takeover")
"""Who the participant played with (rounds.csv's ``partner_source``; empty: an agent)."""
OWN_CONDITION = ("fallback", "takeover")
"""Partners whose rounds are a condition of their own within their group."""


def is_rounds_export(columns: Sequence[str]) -> bool:
    """Whether an export's columns are a rounds.csv's (it has ``round`` and ``role``)."""
    return "round" in columns and "role" in columns


@settings
class RoundsConfig:
    """How a rounds.csv is analyzed."""

    baseline: str | None = None
    """The condition compared with the others, per role; none: every condition is compared
    with every other by one chi-square test per role."""
    exclude: tuple[str, ...] = ()
    """Conditions left out entirely."""
    sd_filter: Annotated[float, Field(gt=0)] | None = 3.0
    """Drop rounds whose duration is outside mean +- this many SDs of their role's rounds;
    None keeps all."""
    block_rounds: Annotated[int, Field(ge=1)] = 5
    """Rounds per block of the accuracy table and the learning curve."""
    drop_duplicates: bool = True
    """Drop the later runs of a worker id seen in an earlier run."""
    drop_pilots: bool = True
    """Drop pilot runs (rows with pilot=1)."""

    @model_validator(mode="after")
    def _baseline_is_kept(self) -> RoundsConfig:
        check_baseline_kept(self.baseline, self.exclude)
        return self

    def rules(self) -> exclusion.Rules:
        return exclusion.Rules(self.drop_pilots, self.drop_duplicates, False, self.sd_filter)


@dataclass(frozen=True)
class PlayedRound:
    """One scored round of a rounds.csv."""

    group: str
    worker: str
    role: str
    number: int
    """From 1, as the participant saw it."""
    held_out: bool
    correct: bool
    duration_ms: float
    candidates: int
    partner: str = "agent"
    """One of PARTNERS."""
    pair: str = ""
    """The pair's id where two people played the round (its two rows share it)."""
    participant: str = ""
    pilot: bool = False
    image: str = ""
    """The target image's id (empty in exports without one)."""

    @property
    def attention(self) -> bool:
        """Game rounds are never attention checks."""
        return False

    @property
    def study_group(self) -> str:
        """The study's group (``group`` without a fallback partner's suffix)."""
        return self.group.removesuffix(f" · {self.partner}")

    @property
    def cluster(self) -> str:
        """Whose answers are correlated: the pair where two people played, else the run."""
        return f"pair {self.pair}" if self.pair else exclusion.key_of(self)


def condition_of(group: str, partner: str) -> str:
    """The condition a round is analyzed in: its group, or "GROUP · fallback" and
    "GROUP · takeover" for a people group's rounds with its fallback team."""
    return f"{group} · {partner}" if partner in OWN_CONDITION else group


@dataclass(frozen=True)
class Cell:
    """Accuracy of one condition and role, over one kind of target and one block."""

    condition: str
    role: str
    targets: str
    """One of TARGETS."""
    block: int | None
    """From 1; None: every round."""
    stats: GroupStats


@dataclass(frozen=True)
class RoleTest:
    """The chi-square tests between conditions in one role."""

    conditions: ChiSquare | None
    """Without a baseline (or where it did not play the role): one test of conditions x
    correct; None otherwise, or see ``note``."""
    pooled: ChiSquare | None = None
    """The baseline against the pooled others (with a baseline)."""
    per_group: dict[str, ChiSquare] | None = None
    """The baseline against each other condition (with a baseline)."""
    note: str | None = None
    """Why a test is missing."""
    conditions_clustered: clustered.Clustered | None = None
    """The primary tests beside the chi-squares above (participants as clusters)."""
    pooled_clustered: clustered.Clustered | None = None
    per_group_clustered: dict[str, clustered.Clustered] | None = None


@dataclass(frozen=True)
class LearningFit:
    """The logistic regression of correctness on round number in one condition and role."""

    condition: str
    role: str
    """speaker, listener, or BOTH."""
    samples: int
    first_round: int
    last_round: int
    slope: float | None = None
    """Change in log-odds of a right answer per round; None: see ``note``."""
    ci_low: float | None = None
    ci_high: float | None = None
    p: float | None = None
    """Two-sided Wald test of slope 0."""
    first_accuracy: float | None = None
    """The fitted accuracy at the first round number played."""
    last_accuracy: float | None = None
    note: str | None = None
    """Why no slope was fitted."""
    clustered_slope: clustered.Interval | None = None
    """The primary fit: the GEE slope, participants as clusters, with its 95% interval."""
    clustered_p: float | None = None


@dataclass(frozen=True)
class RoundsAnalysis:
    cells: list[Cell]
    tests: dict[str, RoleTest]
    """Per role played."""
    learning: list[LearningFit]
    pictures: int
    """k, the pictures per round."""
    block_rounds: int
    last_round: int
    """The largest round number played (the last block may end there)."""
    rounds: int
    """Rounds kept (after the time filter)."""
    workers: int
    dropped_by_time: int
    partners: dict[str, str] = dataclasses.field(default_factory=dict)
    """Each condition's partner (one of PARTNERS): human-human, human-agent, fallback..."""
    flow: dict[str, dict[str, int]] = dataclasses.field(default_factory=dict)
    """Per study group: participants with rounds, excluded by each rule, analysed."""

    def cell(
        self, condition: str, role: str, targets: str = "all", block: int | None = None
    ) -> GroupStats | None:
        """One cell's accuracy; None where no round falls in it."""
        return self._cells.get((condition, role, targets, block))

    @cached_property
    def _cells(self) -> dict[tuple[str, str, str, int | None], GroupStats]:
        return {(c.condition, c.role, c.targets, c.block): c.stats for c in self.cells}

    def conditions(self) -> list[str]:
        return sorted({c.condition for c in self.cells})

    def roles(self, condition: str) -> list[str]:
        """The roles a condition's rounds were played in, speaker first."""
        played = {c.role for c in self.cells if c.condition == condition}
        return [role for role in ROLES if role in played]

    def blocks(self) -> list[int]:
        return sorted({c.block for c in self.cells if c.block is not None})

    def block_rounds_span(self, block: int) -> tuple[int, int]:
        """The first and last round number of a block."""
        return (block - 1) * self.block_rounds + 1, min(block * self.block_rounds, self.last_round)

    def block_label(self, block: int | None) -> str:
        """ "1-5" for a block of 5 rounds, "all" for every round."""
        if block is None:
            return "all"
        first, last = self.block_rounds_span(block)
        return str(first) if first == last else f"{first}-{last}"

    @property
    def chance(self) -> float:
        return 1 / self.pictures

    def to_json(self) -> dict[str, object]:
        """The shape ``protocomm analyze --json`` prints for a rounds.csv."""
        return {
            "kind": "rounds",
            "primary": clustered.PRIMARY,
            "paper_test": clustered.PAPER,
            "flow": self.flow,
            "rounds": self.rounds,
            "workers": self.workers,
            "pictures": self.pictures,
            "chance": self.chance,
            "block_rounds": self.block_rounds,
            "dropped_by_time": self.dropped_by_time,
            "partners": self.partners,
            "accuracy": [
                {
                    "condition": c.condition,
                    "role": c.role,
                    "targets": c.targets,
                    "block": c.block,
                    "rounds": None if c.block is None else list(self.block_rounds_span(c.block)),
                    **_stats_json(c.stats),
                }
                for c in self.cells
            ],
            "tests": {role: _test_json(test) for role, test in self.tests.items()},
            "learning": [_fit_json(fit) for fit in self.learning],
        }


def _stats_json(g: GroupStats) -> dict[str, object]:
    return {
        "samples": g.samples,
        "unique_workers": g.unique_workers,
        "correct": g.correct,
        "accuracy": g.accuracy,
        "ci95": [g.ci_low, g.ci_high],
        "binom_p": g.binom_p,
    }


def _test_json(test: RoleTest) -> dict[str, object]:
    def primary(c: clustered.Clustered | None) -> dict[str, object] | None:
        return None if c is None else c.to_json()

    return {
        "conditions": vars_of(test.conditions) if test.conditions else None,
        "pooled": vars_of(test.pooled) if test.pooled else None,
        "per_group": {n: vars_of(c) for n, c in (test.per_group or {}).items()},
        "note": test.note,
        "conditions_clustered": primary(test.conditions_clustered),
        "pooled_clustered": primary(test.pooled_clustered),
        "per_group_clustered": {
            n: c.to_json() for n, c in (test.per_group_clustered or {}).items()
        },
    }


def _fit_json(fit: LearningFit) -> dict[str, object]:
    values = {k: v for k, v in vars(fit).items() if k != "clustered_slope"}
    s = fit.clustered_slope
    values["clustered_slope"] = None if s is None else [s.estimate, s.low, s.high]
    return values


# --- reading ---------------------------------------------------------------------------------


def parse_rows(rows: Iterable[Mapping[str, str]]) -> list[PlayedRound]:
    """Rounds from rounds.csv rows (dicts), as the service exports them."""
    played: list[PlayedRound] = []
    for line, row in enumerate(rows, start=2):
        if not played:
            missing = [c for c in REQUIRED_COLUMNS if c not in row]
            if missing:
                raise AnalysisError(f"the rounds export lacks the column(s) {', '.join(missing)}")
        played.append(_played_round(row, line))
    return played


def _played_round(row: Mapping[str, str], line: int) -> PlayedRound:
    role = (row["role"] or "").strip()
    if role not in ROLES:
        raise AnalysisError(f"line {line}: role must be speaker or listener, got {role!r}")
    try:
        index = int(row["round"])
        duration = float(row["duration_ms"])
        candidates = len(json.loads(row["candidates"]))
    except (ValueError, TypeError) as exc:
        raise AnalysisError(
            f"line {line}: round must be a whole number, duration_ms a number and candidates "
            "a JSON list"
        ) from exc
    if index < 0 or candidates < 2:
        raise AnalysisError(f"line {line}: round must be >= 0 and a round shows 2 pictures or more")
    partner = (row.get("partner_source") or "").strip() or "agent"
    if partner not in PARTNERS:
        raise AnalysisError(
            f"line {line}: partner_source must be one of {', '.join(PARTNERS)}, got {partner!r}"
        )
    return PlayedRound(
        group=condition_of((row["group"] or "").lstrip("'"), partner),
        worker=row["worker_id"] or "",
        role=role,
        number=index + 1,
        held_out=flag_value((row["held_out"] or "").strip(), "held_out", line),
        correct=flag_value((row["correct"] or "").strip(), "correct", line),
        duration_ms=duration,
        candidates=candidates,
        partner=partner,
        pair=(row.get("pair_id") or "").strip() if partner == "human" else "",
        participant=(row.get("participant_id") or "").strip(),
        pilot=(row.get("pilot") or "").strip() in TRUE,
        image=(row.get("target_image") or "").strip(),
    )


# --- analyzing -------------------------------------------------------------------------------


def analyze_rounds(played: Sequence[PlayedRound], cfg: RoundsConfig) -> RoundsAnalysis:
    """Accuracy tables, chi-square tests per role and learning fits of a game study.

    Raises: AnalysisError when no round is left, the baseline has none, or the rounds
    mix numbers of pictures (two studies' exports in one file).
    """
    screened, flow = screen_rounds(played, cfg)
    kept = [r for role in ROLES for r in _in_role(screened.kept, role)]
    if not kept:
        raise AnalysisError("no rounds are left to analyze")
    if cfg.baseline is not None and cfg.baseline not in {r.group for r in kept}:
        groups = sorted({r.group for r in kept})
        raise AnalysisError(f"the baseline group {cfg.baseline!r} has no rounds; groups: {groups}")
    sizes = sorted({r.candidates for r in kept})
    if len(sizes) > 1:
        raise AnalysisError(
            f"the rounds show {' or '.join(map(str, sizes))} pictures: analyze one study's "
            "rounds.csv at a time"
        )
    chance = 1 / sizes[0]
    by_role = {role: _in_role(kept, role) for role in ROLES}
    return RoundsAnalysis(
        cells=_cells(kept, cfg.block_rounds, chance),
        tests={
            role: _role_test(rounds, cfg.baseline, chance)
            for role, rounds in by_role.items()
            if rounds
        },
        learning=[fit for group in sorted({r.group for r in kept}) for fit in _fits(kept, group)],
        pictures=sizes[0],
        block_rounds=cfg.block_rounds,
        last_round=max(r.number for r in kept),
        rounds=len(kept),
        workers=len({r.worker for r in kept}),
        dropped_by_time=screened.dropped_by_time,
        partners={r.group: r.partner for r in kept},
        flow=flow,
    )


def screen_rounds(
    played: Sequence[PlayedRound], cfg: RoundsConfig
) -> tuple[exclusion.Screened[PlayedRound], dict[str, dict[str, int]]]:
    """The rounds the analysis keeps (cfg's conditions, its exclusion rules, the time rule
    within each role) and the flow per study group (as analysis.screen_responses)."""
    check_known_groups(cfg.exclude, {r.group for r in played})
    chosen = [r for r in played if r.group not in cfg.exclude]
    screened = exclusion.screen(chosen, cfg.rules(), lambda r: r.role)
    return screened, exclusion.flow_counts(chosen, screened, lambda r: r.study_group)


def _in_role(played: Sequence[PlayedRound], role: str) -> list[PlayedRound]:
    return [r for r in played if r.role == role]


def _cells(played: Sequence[PlayedRound], block_rounds: int, chance: float) -> list[Cell]:
    """Every non-empty cell of condition x role x targets x block (None: all blocks)."""
    blocks = sorted({(r.number - 1) // block_rounds + 1 for r in played})
    cells = []
    for group in sorted({r.group for r in played}):
        for role in ROLES:
            for targets in TARGETS:
                for block in [None, *blocks]:
                    chosen = [
                        r
                        for r in played
                        if (r.group, r.role) == (group, role)
                        and (targets == "all" or r.held_out == (targets == "held-out"))
                        and (block is None or (r.number - 1) // block_rounds + 1 == block)
                    ]
                    if chosen:
                        cells.append(Cell(group, role, targets, block, group_stats(chosen, chance)))
    return cells


def _role_test(played: Sequence[PlayedRound], baseline: str | None, chance: float) -> RoleTest:
    """Chi-square tests between the conditions that played this role."""
    groups = sorted({r.group for r in played})
    stats = {g: group_stats([r for r in played if r.group == g], chance) for g in groups}
    if len(groups) < 2:
        return RoleTest(None, note=f"only {groups[0]} played this role: nothing to compare")
    test = chi_square_table([(s.correct, s.samples) for s in stats.values()])
    if math.isnan(test.chi2):
        everyone = "right" if all(r.correct for r in played) else "wrong"
        return RoleTest(None, note=f"every round of this role was {everyone}: no test")
    by_group = {g: [r for r in played if r.group == g] for g in groups}
    if baseline is None or baseline not in stats:
        note = None if baseline is None else f"{baseline} did not play this role: "
        note = note and note + "all conditions compared"
        every = clustered.compare_sets(by_group, lambda r: r.cluster)
        return RoleTest(test, note=note, conditions_clustered=every)
    pooled, per_group = compare_with_baseline(stats, baseline)
    pooled_c, per_group_c = clustered_with_baseline(by_group, baseline, lambda r: r.cluster)
    return RoleTest(
        None, pooled, per_group, pooled_clustered=pooled_c, per_group_clustered=per_group_c
    )


def _fits(played: Sequence[PlayedRound], group: str) -> list[LearningFit]:
    """The condition's learning fits: over both roles and each, or its one role."""
    mine = [r for r in played if r.group == group]
    roles = [role for role in ROLES if _in_role(mine, role)]
    subsets = [(BOTH, _once_per_round(mine))] if len(roles) > 1 else []
    subsets += [(role, _in_role(mine, role)) for role in roles]
    return [learning_fit(group, role, rounds) for role, rounds in subsets]


def _once_per_round(played: Sequence[PlayedRound]) -> list[PlayedRound]:
    """Each round once: of a round two people played, the first of its two rows."""
    seen: set[tuple[str, int]] = set()
    once = []
    for r in played:
        if not r.pair or (r.pair, r.number) not in seen:
            seen.add((r.pair, r.number))
            once.append(r)
    return once


def learning_fit(condition: str, role: str, played: Sequence[PlayedRound]) -> LearningFit:
    """Logistic regression of correctness on round number, or why it has no finite slope."""
    x = np.array([r.number for r in played], dtype=float)  # (n,)
    y = np.array([r.correct for r in played], dtype=float)  # (n,)
    base = LearningFit(condition, role, len(played), int(x.min()), int(x.max()))
    if note := _no_slope(x, y):
        return dataclasses.replace(base, note=note)
    fit = Logit(y, np.column_stack([np.ones_like(x), x])).fit(disp=0)
    if not fit.mle_retvals["converged"]:
        return dataclasses.replace(base, note="the logistic regression did not converge")
    (low, high), slope, p = fit.conf_int(0.05)[1], fit.params[1], fit.pvalues[1]
    first, last = fit.predict(np.array([[1.0, x.min()], [1.0, x.max()]]))
    gee = clustered.slope(y, x, [r.cluster for r in played])
    return dataclasses.replace(
        base,
        clustered_slope=None if gee is None else gee[0],
        clustered_p=None if gee is None else gee[1],
        slope=float(slope),
        ci_low=float(low),
        ci_high=float(high),
        p=float(p),
        first_accuracy=float(first),
        last_accuracy=float(last),
    )


def _no_slope(x: np.ndarray, y: np.ndarray) -> str | None:
    """Why the maximum-likelihood slope is not finite (None: it is)."""
    n = len(x)
    if len(set(x)) < 2:
        return f"all {n} round(s) are round {int(x[0])}: a slope needs two round numbers"
    if y.all() or not y.any():
        outcome = "right" if y.all() else "wrong"
        return f"all {n} rounds were {outcome}: the slope is not defined"
    right, wrong = x[y == 1], x[y == 0]
    for early, late, before, after in (
        (wrong, right, "wrong", "right"),
        (right, wrong, "right", "wrong"),
    ):
        if early.max() <= late.min():
            return (
                f"no {before} answer came after round {int(early.max())} and no {after} one "
                f"before round {int(late.min())}: round number separates them, so the slope "
                "is infinite"
            )
    return None


# --- the report --------------------------------------------------------------------------


def format_report(result: RoundsAnalysis, cfg: RoundsConfig) -> str:
    """Plain-text tables and test lines, as ``protocomm analyze rounds.csv`` prints them."""
    filt = "off" if cfg.sd_filter is None else f"{cfg.sd_filter:g} SD within each role"
    lines = [
        f"{result.rounds} rounds of {result.workers} participant(s); "
        f"{result.pictures} pictures per round, chance {result.chance:.0%}",
        f"time filter {filt}: dropped {result.dropped_by_time}",
        *_partner_lines(result),
        "",
        f"accuracy [95% CI] (rounds) by condition, role and block of {result.block_rounds} rounds",
        f"{'condition':12s} {'role':8s} {'rounds':>7s}  "
        + "  ".join(f"{t + ' targets' if t == 'all' else t:26s}" for t in TARGETS).rstrip(),
    ]
    lines += _accuracy_rows(result)
    lines += [
        "",
        f"tests between conditions, per role: primary {clustered.PRIMARY}; beside it the "
        "chi-square (Pearson, no continuity correction)",
    ]
    lines += _test_lines(result, cfg.baseline)
    lines += [
        "",
        "learning: logistic regression of correctness on round number "
        "(slope: change in log-odds per round)",
    ]
    lines += [_fit_line(fit) for fit in result.learning]
    lines += flow_lines(result.flow)
    return "\n".join(lines)


def _partner_lines(result: RoundsAnalysis) -> list[str]:
    """Who each condition's participants played with, where anyone played a person."""
    if "human" not in result.partners.values():
        return []
    pairs = ", ".join(f"{c}: {p}" for c, p in sorted(result.partners.items()))
    return [f"partners (human: another participant): {pairs}"]


def _accuracy_rows(result: RoundsAnalysis) -> list[str]:
    rows = []
    for condition in result.conditions():
        for role in result.roles(condition):
            for block in [None, *result.blocks()]:
                if result.cell(condition, role, "all", block) is None:
                    continue
                span = result.block_label(block)
                cells = [_cell_text(result.cell(condition, role, t, block)) for t in TARGETS]
                rows.append(
                    f"{condition:12s} {role:8s} {span:>7s}  "
                    + "  ".join(f"{c:26s}" for c in cells).rstrip()
                )
    return rows


def _cell_text(stats: GroupStats | None) -> str:
    if stats is None:
        return "-"
    return f"{stats.accuracy:6.1%} [{stats.ci_low:.2f}, {stats.ci_high:.2f}] ({stats.samples})"


def _test_lines(result: RoundsAnalysis, baseline: str | None) -> list[str]:
    lines = []
    for role, test in result.tests.items():
        if test.conditions is not None:
            lines += comparison_lines(
                f"{role}: all conditions", test.conditions, test.conditions_clustered
            )
        if test.pooled is not None:
            lines += comparison_lines(
                f"{role}: {baseline} vs pooled others", test.pooled, test.pooled_clustered
            )
        for name, c in (test.per_group or {}).items():
            lines += comparison_lines(
                f"{role}: {baseline} vs {name}", c, (test.per_group_clustered or {}).get(name)
            )
        if test.note:
            lines.append(f"{role}: {test.note}")
    return lines


def _fit_line(fit: LearningFit) -> str:
    head = f"{fit.condition:12s} {fit.role:8s} n={fit.samples:<5d}"
    if fit.note is not None:
        return f"{head} {fit.note}"
    return (
        f"{head} {clustered_slope_text(fit)}; rounds as independent: "
        f"slope {fit.slope:+.3f} [{fit.ci_low:+.3f}, {fit.ci_high:+.3f}], p = {fit.p:.3g}; "
        f"fitted accuracy {fit.first_accuracy:.0%} at round {fit.first_round}, "
        f"{fit.last_accuracy:.0%} at round {fit.last_round}"
    )


def clustered_slope_text(fit: LearningFit) -> str:
    """The primary learning slope in words (the report's and the admin page's)."""
    s = fit.clustered_slope
    if s is None or fit.clustered_p is None:
        return f"clustered slope: {clustered.NO_GEE}"
    return (
        f"clustered slope (GEE) {s.estimate:+.3f} [{s.low:+.3f}, {s.high:+.3f}], "
        f"p = {fit.clustered_p:.3g}"
    )
