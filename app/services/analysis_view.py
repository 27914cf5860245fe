"""The service's analysis: the CLI's analysis (agents.analysis, agents.game_analysis) run on
a study's export, under the study's exclusion rules (study_analysis.rules). The admin page,
the JSON API and ``protocomm analyze`` on the same export all show this one computation."""

from __future__ import annotations

import csv
import io

from sqlalchemy.orm import Session

from agents import analysis, config, game_analysis
from agents.errors import ConfigError
from agents.stats.exclusion import Rules, Screened
from app.models import Study
from app.services import export, plot
from app.services.errors import Invalid

Flow = dict[str, dict[str, int]]
PAPER_RULES = Rules()
"""The paper's exclusion rules (a study's defaults)."""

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


def rule_settings(rules: Rules) -> dict[str, object]:
    """The rules as the analyses' config fields (AnalysisConfig's, RoundsConfig's)."""
    return {
        "sd_filter": rules.time_sds,
        "drop_pilots": rules.pilots,
        "drop_duplicates": rules.duplicates,
    }


def screen_study(
    session: Session, study: Study, rules: Rules, include_partial: bool = False
) -> tuple[Screened[analysis.Response] | Screened[game_analysis.PlayedRound], Flow]:
    """A token or game study's answers as its analysis keeps them under ``rules`` (every
    group), and the flow (per group: with answers, excluded by each rule, analysed)."""
    game = study.kind == "game"
    text = export.export_csv(
        session, study, "rounds" if game else "responses", True, include_partial
    )
    reader = csv.DictReader(io.StringIO(text))
    try:
        if game:
            cfg = config.build(game_analysis.RoundsConfig, **rule_settings(rules))
            return game_analysis.screen_rounds(game_analysis.parse_rows(reader), cfg)
        token_cfg = config.build(
            analysis.AnalysisConfig, drop_failed_checks=rules.failed_checks, **rule_settings(rules)
        )
        return analysis.screen_responses(analysis.parse_rows(reader), token_cfg)
    except (ConfigError, analysis.AnalysisError) as exc:
        raise Invalid(str(exc)) from exc


def analyze_study(
    session: Session,
    study: Study,
    baseline: str | None,
    exclude: tuple[str, ...] = (),
    rules: Rules = PAPER_RULES,
    include_partial: bool = False,
) -> tuple[analysis.Analysis, analysis.AnalysisConfig, str]:
    """Analyze the study's responses exactly as `protocomm analyze` would its CSV export
    (with pilot runs, which ``rules`` screen): completed participants only, unless
    ``include_partial`` adds the unfinished runs.

    Returns: the result, its config, and an SVG bar chart of accuracy per group.
    """
    text = export.export_csv(session, study, "responses", True, include_partial)
    rows = analysis.parse_rows(csv.DictReader(io.StringIO(text)))
    try:
        cfg = config.build(
            analysis.AnalysisConfig,
            baseline=baseline,
            exclude=exclude,
            drop_failed_checks=rules.failed_checks,
            **rule_settings(rules),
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
    rules: Rules = PAPER_RULES,
    block_rounds: int | None = None,
    include_partial: bool = False,
) -> tuple[game_analysis.RoundsAnalysis, game_analysis.RoundsConfig]:
    """Analyze a game study's rounds exactly as `protocomm analyze` would its rounds.csv
    (with pilot runs, which ``rules`` screen); blocks of the study's ``block_rounds`` unless
    given."""
    text = export.export_csv(session, study, "rounds", True, include_partial)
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
            block_rounds=study.config["block_rounds"] if block_rounds is None else block_rounds,
            **rule_settings(rules),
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
