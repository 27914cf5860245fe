"""The admin page's analysis: the CLI's analysis (agents.analysis) run on a study's export."""

from __future__ import annotations

import csv
import io

from sqlalchemy.orm import Session

from agents import analysis, config
from agents.errors import ConfigError
from app.models import Study
from app.services import export, plot
from app.services.errors import Invalid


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
