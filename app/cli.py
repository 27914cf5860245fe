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

    evaluated = evaluate_from_settings(
        args.study, args.team, args.trials, args.seed, args.include_pilot
    )
    # The scores, and the clustered comparison the API's ``caption_in_vs_out`` holds.
    comparison = evaluated.caption_in_vs_out.to_json()
    print(json.dumps({**evaluated.scores, "caption_in_vs_out": comparison}, indent=2))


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


def _read_password(args: argparse.Namespace) -> str:
    """From standard input (``--password-stdin``: one line) or a prompt, never an argument,
    which every user of the machine could read in ``ps``."""
    import getpass

    if args.password_stdin:
        return sys.stdin.readline().rstrip("\r\n")
    if not sys.stdin.isatty():
        raise UsageError("no terminal to ask for the password on: pipe it in with --password-stdin")
    first = getpass.getpass(f"password for {args.name}: ")
    if getpass.getpass("again: ") != first:
        raise UsageError("the two passwords differ; nothing was changed")
    return first


@_service_errors_are_usage_errors
def _cmd_users(args: argparse.Namespace) -> None:
    from app.services.accounts import audit, users
    from app.services.accounts.principal import COMMAND_LINE
    from app.services.assets.standalone import database_session

    password = _read_password(args) if args.action in ("add", "reset-password") else ""
    with database_session() as session:
        if args.action == "list":
            for user in users.list_users(session):
                print(users.describe_user(user))
            return
        if args.action == "add":
            user = users.create_user(session, args.name, password, args.role)
            audit.record(session, COMMAND_LINE, "user_created", user=user.name, role=user.role)
            print(f"{user.name} ({user.role}) can log in at /admin/login")
            return
        user = users.find_user(session, args.name)
        if args.action == "disable":
            users.disable_user(session, user)
            audit.record(session, COMMAND_LINE, "user_disabled", user=user.name)
            print(f"{user.name} is disabled: their sessions and tokens stopped")
        elif args.action == "enable":
            users.enable_user(session, user)
            audit.record(session, COMMAND_LINE, "user_enabled", user=user.name)
            print(f"{user.name} can log in again")
        else:
            users.reset_password(session, user, password)
            audit.record(session, COMMAND_LINE, "password_changed", user=user.name)
            print(f"{user.name} has a new password; their sessions ended")


def _add_users(commands: science.Commands) -> None:
    from app.services.accounts.principal import ROLES

    group = commands.add_parser(
        "users", help="experimenter accounts", description="experimenter accounts"
    ).add_subparsers(dest="action", required=True, metavar="ACTION")
    add = group.add_parser("add", help="a new user (asks for the password)")
    add.add_argument("name")
    add.add_argument("--role", choices=ROLES, default="experimenter")
    group.add_parser("list", help="every user, their role and state")
    for action, text in (
        ("disable", "stop a user: their sessions and tokens end at once"),
        ("enable", "let a disabled user log in again"),
        ("reset-password", "a new password (asks for it); the user's sessions end"),
    ):
        group.add_parser(action, help=text).add_argument("name")
    for parser in (add, group.choices["reset-password"]):
        parser.add_argument(
            "--password-stdin",
            action="store_true",
            help="read the password from the first line of standard input (for scripts)",
        )
    for parser in group.choices.values():
        parser.set_defaults(run=_cmd_users)


def add_service_commands(commands: science.Commands) -> None:
    """``serve``, ``pilot``, ``evaluate-captions``, ``power`` and ``users``."""
    _add_users(commands)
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
