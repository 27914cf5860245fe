"""The admin page's analysis: the CLI's analysis (agents.analysis, agents.game_analysis)
run on a study's export."""

from __future__ import annotations

import csv
import io

from sqlalchemy.orm import Session

from agents import analysis, config, game_analysis
from agents.errors import ConfigError
from app.models import Study
from app.services import export, plot
from app.services.errors import Invalid

ROLE_TITLES = {
    "speaker": "Participant speaks, partner listens",
    "listener": "Partner speaks, participant listens",
}
PARTNER_NAMES = {
    "agent": "agent (human–agent)",
    "human": "another participant (human–human)",
    "fallback": "fallback team after the lobby's wait",
    "takeover": "fallback team after the partner left",
}
"""How the analysis page names each condition's partner (rounds.csv's partner_source)."""


def analyze_study(
    session: Session,
    study: Study,
    baseline: str | None,
    exclude: tuple[str, ...] = (),
    sd_filter: float | None = 3.0,
    include_pilot: bool = False,
    drop_failed_checks: bool = False,
    include_partial: bool = False,
) -> tuple[analysis.Analysis, analysis.AnalysisConfig, str]:
    """Analyze the study's responses exactly as `protocomm analyze` would its CSV export:
    completed participants only, unless ``include_partial`` adds the unfinished runs.

    Returns: the result, its config, and an SVG bar chart of accuracy per group.
    """
    text = export.export_csv(session, study, "responses", include_pilot, include_partial)
    rows = analysis.parse_rows(csv.DictReader(io.StringIO(text)))
    try:
        cfg = config.build(
            analysis.AnalysisConfig,
            baseline=baseline,
            exclude=exclude,
            sd_filter=sd_filter,
            drop_failed_checks=drop_failed_checks,
        )
        result = analysis.analyze(rows, cfg)
    except (ConfigError, analysis.AnalysisError) as exc:
        raise Invalid(str(exc)) from exc
    chart = plot.accuracy_chart(
        {name: (g.accuracy, g.ci_low, g.ci_high) for name, g in result.groups.items()}
    )
    return result, cfg, chart


def analyze_game_study(
    session: Session,
    study: Study,
    baseline: str | None = None,
    exclude: tuple[str, ...] = (),
    sd_filter: float | None = 3.0,
    block_rounds: int | None = None,
    include_pilot: bool = False,
    include_partial: bool = False,
) -> tuple[game_analysis.RoundsAnalysis, game_analysis.RoundsConfig]:
    """Analyze a game study's rounds exactly as `protocomm analyze` would its rounds.csv;
    blocks of the study's ``block_rounds`` unless given."""
    text = export.export_csv(session, study, "rounds", include_pilot, include_partial)
    rows = game_analysis.parse_rows(csv.DictReader(io.StringIO(text)))
    if not rows:
        raise Invalid(
            "no rounds to analyze yet"
            if include_partial
            else "no finished participant's rounds to analyze yet; include unfinished runs "
            "to see the others'"
        )
    try:
        cfg = config.build(
            game_analysis.RoundsConfig,
            baseline=baseline,
            exclude=exclude,
            sd_filter=sd_filter,
            block_rounds=study.config["block_rounds"] if block_rounds is None else block_rounds,
        )
        return game_analysis.analyze_rounds(rows, cfg), cfg
    except (ConfigError, analysis.AnalysisError) as exc:
        raise Invalid(str(exc)) from exc


def learning_curves(result: game_analysis.RoundsAnalysis) -> dict[str, str]:
    """Per role played: an SVG of accuracy per block of rounds, one line per condition."""
    blocks = result.blocks()
    charts = {}
    for role in game_analysis.ROLES:
        series = {
            condition: {
                i: (s.accuracy, s.ci_low, s.ci_high, s.samples)
                for i, block in enumerate(blocks)
                if (s := result.cell(condition, role, "all", block)) is not None
            }
            for condition in result.conditions()
            if role in result.roles(condition)
        }
        if series:
            labels = [result.block_label(block) for block in blocks]
            charts[role] = plot.learning_curve(labels, series, result.chance, ROLE_TITLES[role])
    return charts
