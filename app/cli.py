"""The ``protocomm`` command as installed: the science commands of ``agents.cli`` plus the
service's own (``serve``, ``pilot``, ``evaluate-captions``, ``power``).

The entry point lives here, above both packages, so that ``agents`` never imports ``app``.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from agents import cli as science
from agents.errors import UsageError
from app.services.errors import ServiceError


def _service_errors_are_usage_errors(run: science.Run) -> science.Run:
    """The service's one-sentence errors (ServiceError, a setting or a database it cannot
    use) become UsageErrors, which the CLI prints with exit 2."""

    @functools.wraps(run)
    def wrapped(args: argparse.Namespace) -> None:
        from app.config import InvalidSettings
        from app.db import UnusableDatabase  # alembic and SQLAlchemy: only for these commands

        try:
            run(args)
        except (ServiceError, InvalidSettings, UnusableDatabase) as exc:
            raise UsageError(str(exc)) from exc

    return wrapped


def _cmd_serve(args: argparse.Namespace) -> None:
    from app.serve import ServeOptions, serve

    options = ServeOptions(
        args.host, args.port, args.workers, args.log_level, not args.no_access_log
    )
    serve(options)  # its start failures are StartFailure, a UsageError


@_service_errors_are_usage_errors
def _cmd_pilot(args: argparse.Namespace) -> None:
    from app.services.pilot import pilot_from_settings

    captions = Path(args.captions) if args.captions else None
    report = pilot_from_settings(
        args.study, args.participants, args.team, args.seed, captions, args.leave_rate
    )
    print(json.dumps(report.to_json(), indent=2))


@_service_errors_are_usage_errors
def _cmd_evaluate_captions(args: argparse.Namespace) -> None:
    from app.services.loop import evaluate_from_settings

    scores, comparison = evaluate_from_settings(
        args.study, args.team, args.trials, args.seed, args.include_pilot
    )
    # The scores, and the clustered comparison the API's ``caption_in_vs_out`` holds.
    print(json.dumps({**scores, "caption_in_vs_out": comparison.to_json()}, indent=2))


@_service_errors_are_usage_errors
def _cmd_power(args: argparse.Namespace) -> None:
    from app.services.study_analysis.power import format_power, power_from_settings

    result = power_from_settings(
        args.study, args.effect, args.baseline, args.other, args.role, args.reps, args.seed
    )
    print(json.dumps(result.to_json(), indent=2) if args.json else format_power(result))


def _add_power(commands: science.Commands) -> None:
    power = commands.add_parser(
        "power",
        help="the participants per group a study needs (simulated from its pilot)",
        description="Simulate the study at N participants per group from its participants "
        "(or its pilot runs while it has too few) and report the power of the clustered "
        "test, and the N for 80% and 90% power.",
    )
    power.add_argument("study", help="study id or slug")
    power.add_argument(
        "--effect",
        type=float,
        help="the difference in accuracy to detect, e.g. 0.10 (default: the observed one)",
    )
    power.add_argument("--baseline", help="the first group (default: the study's first)")
    power.add_argument("--other", help="the group compared with it (default: the next)")
    power.add_argument(
        "--role", choices=["speaker", "listener"], help="game studies: one role's rounds only"
    )
    power.add_argument("--reps", type=int, default=1000, help="simulated studies per N")
    power.add_argument("--seed", type=int, default=0)
    power.add_argument("--json", action="store_true", help="print JSON instead of the report")
    power.set_defaults(run=_cmd_power)


def add_service_commands(commands: science.Commands) -> None:
    """``serve``, ``pilot``, ``evaluate-captions`` and ``power``."""
    serve = commands.add_parser("serve", help="run the web service")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--workers", type=int, default=1, help="processes, each on its own socket")
    serve.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    serve.add_argument("--no-access-log", action="store_true", help="no line per request")
    serve.set_defaults(run=_cmd_serve)
    pilot = commands.add_parser("pilot", help="run simulated participants through a study")
    pilot.add_argument("study", help="study id or slug")
    pilot.add_argument("--participants", type=int, default=10)
    pilot.add_argument(
        "--team",
        help="answer token trials and game rounds where the agent speaks with this listener "
        "team (default: at random)",
    )
    pilot.add_argument("--seed", type=int, default=0)
    pilot.add_argument(
        "--captions",
        help="game studies: a class,text CSV of what simulated participants write where they "
        "speak (default: bench/data/captions-test.csv)",
    )
    pilot.add_argument(
        "--leave-rate",
        type=float,
        default=0.0,
        help="games between people: the chance that a pair has a player who leaves mid-game "
        "(the study's dropout_policy applies)",
    )
    pilot.set_defaults(run=_cmd_pilot)
    loop = commands.add_parser(
        "evaluate-captions", help="evaluate a listener team with a caption study's labels"
    )
    loop.add_argument("study", help="caption study id or slug")
    loop.add_argument("--team", required=True, help="a proto-bert or cont-bert team id")
    loop.add_argument("--trials", type=int, default=500, help="trials per condition")
    loop.add_argument("--seed", type=int, default=0)
    loop.add_argument(
        "--include-pilot", action="store_true", help="also use `protocomm pilot` captions"
    )
    loop.set_defaults(run=_cmd_evaluate_captions)
    _add_power(commands)


def main(argv: Sequence[str] | None = None) -> int:
    """``protocomm``: every command; exit 2 with one sentence for a user's mistake."""
    return science.main(argv, more_commands=add_service_commands)


if __name__ == "__main__":
    sys.exit(main())
