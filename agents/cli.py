"""The ``protocomm`` command: parses flags, calls the library, prints results.

Each subcommand is a small ``_cmd_*`` function and each command group an ``_add_*``
function; where a config exists, its fields make the flags (``config.add_flags``). A
:class:`~agents.errors.ProtocommError` is the user's to fix: it prints one sentence and
exits with status 2 (``-v`` adds its traceback). Any other exception is a bug and shows
its traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import traceback
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from tqdm import tqdm

from agents import config, data, registry
from agents.errors import ConfigError, ProtocommError, UsageError

DESCRIPTION = (
    "Agents that talk through prototype tokens (Tucker et al., NeurIPS 2021): data, features, "
    "language, decision theory, training and sweeps, and the user study's analysis."
)
Commands = argparse._SubParsersAction
"""Where a package adds its own subcommands (app.cli adds the service's)."""
Run = Callable[[argparse.Namespace], None]


def _group(commands: Commands, name: str, help_text: str) -> Commands:
    """A command with subcommands, e.g. ``protocomm data {fetch,import}``."""
    parser = commands.add_parser(name, help=help_text, description=help_text)
    return parser.add_subparsers(dest="action", required=True, metavar="ACTION")


def _command(commands: Commands, name: str, help_text: str, run: Run) -> argparse.ArgumentParser:
    parser: argparse.ArgumentParser = commands.add_parser(
        name, help=help_text, description=help_text
    )
    parser.set_defaults(run=run)
    return parser


# --- data ------------------------------------------------------------------------------------


def _byte_progress(desc: str) -> Callable[[int, int], None]:
    """A download's progress bar, drawn from the first byte (a refused URL draws none)."""
    bars: list[tqdm] = []

    def update(done: int, total: int) -> None:
        if not bars:
            bars.append(tqdm(desc=desc, unit="B", unit_scale=True))
        bar = bars[0]
        if total and bar.total != total:
            bar.total = total
        bar.update(done - bar.n)

    return update


def _print_imported(counts: dict[str, int]) -> None:
    print(
        f"imported {counts['train']} train and {counts['test']} test images into {data.cache_dir()}"
    )


def _cmd_data_fetch(args: argparse.Namespace) -> None:
    _print_imported(data.fetch(url=args.url, md5=args.md5, progress=_byte_progress("CIFAR-10")))


def _cmd_data_import(args: argparse.Namespace) -> None:
    _print_imported(data.import_path(Path(args.path)))


def _add_data(commands: Commands) -> None:
    group = _group(commands, "data", "CIFAR-10: fetch or import")
    fetch = _command(group, "fetch", "download the official CIFAR-10 archive", _cmd_data_fetch)
    fetch.add_argument("--url", default=data.OFFICIAL_URL, help="where to download it from")
    fetch.add_argument("--md5", default=data.OFFICIAL_MD5, help="the archive's expected MD5")
    imp = _command(group, "import", "import an official archive or image tree", _cmd_data_import)
    imp.add_argument("path", help="cifar-10-python.tar.gz, an image-folder tarball, or a folder")


# --- features, models, embed, language -------------------------------------------------------


def _cmd_features_build(args: argparse.Namespace) -> None:
    from agents import features  # torch-heavy; imported only when needed

    cfg = config.from_args(features.FeatureConfig, args)
    bars: dict[str, Any] = {}

    def progress(desc: str, done: int, total: int) -> None:
        bar = bars.get("bar")
        if bar is None or done == 1:
            if bar is not None:
                bar.close()
            bar = bars["bar"] = tqdm(total=total, unit="batch", leave=False)
        bar.set_description(desc)
        bar.update(1)

    metrics = features.build(cfg, progress=progress)
    if bars.get("bar"):
        bars["bar"].close()
    print(json.dumps(metrics, indent=2))


def _add_features(commands: Commands) -> None:
    from agents import features

    group = _group(commands, "features", "image features")
    build = _command(
        group, "build", "train the CNN, extract features, fit the PCA", _cmd_features_build
    )
    config.add_flags(build, features.FeatureConfig)


def _cmd_models_list(args: argparse.Namespace) -> None:
    artifacts = registry.list_artifacts()
    if args.kind is not None:
        kinds = sorted({a.kind for a in artifacts})
        if args.kind not in kinds:
            raise UsageError(
                f"no artifacts of kind {args.kind!r} in {registry.models_dir()}; "
                f"kinds: {', '.join(kinds) or 'none'}"
            )
        artifacts = [a for a in artifacts if a.kind == args.kind]
    if args.json:
        rows = [{"id": a.id, "created": a.created, "metrics": a.metrics} for a in artifacts]
        print(json.dumps(rows, indent=2))
        return
    if not artifacts:
        print(f"no models in {registry.models_dir()}")
        return
    for artifact in artifacts:
        shown = ", ".join(
            f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
            for k, v in artifact.metrics.items()
            if isinstance(v, int | float)
        )
        print(f"{artifact.id:40s} {artifact.created}  {shown}")


def _add_models(commands: Commands) -> None:
    group = _group(commands, "models", "trained artifacts")
    listing = _command(group, "list", "list installed artifacts", _cmd_models_list)
    listing.add_argument("--kind", help="only this kind (features, language, teams, ...)")
    listing.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _cmd_embed(args: argparse.Namespace) -> None:
    from agents import language

    embedder = language.load_embedder(args.embedder)
    for text, token in zip(args.texts, embedder.embed(args.texts)):
        print(json.dumps({"text": text, "token": [round(float(v), 4) for v in token]}))


def _cmd_language_build(args: argparse.Namespace) -> None:
    from agents import language

    figure = Path(args.figure) if args.figure else None
    if figure is not None and figure.suffix.lower() != ".png":
        raise UsageError(f"--figure takes a .png path, got {args.figure!r}")
    artifact = language.build_pca()
    print(f"saved {artifact.id} (explained variance {artifact.metrics['explained_variance']:.3f})")
    if figure is not None:
        language.render_figure(figure)
        print(f"wrote {figure}")


def _add_language(commands: Commands) -> None:
    embed = _command(commands, "embed", "embed text as a 3-D token", _cmd_embed)
    embed.add_argument("texts", nargs="+", metavar="TEXT", help="a text to embed")
    embed.add_argument(
        "--embedder",
        default="bert",
        choices=("bert", "hand"),
        help="Sentence-BERT with the fixed PCA, or the paper's hand-crafted table (default: bert)",
    )
    group = _group(commands, "language", "language embedder")
    build = _command(
        group, "build", "fit the 3-D PCA on the paper's 68 sentences", _cmd_language_build
    )
    build.add_argument("--figure", help="also render the 2-D PCA figure to this PNG")


# --- theory ----------------------------------------------------------------------------------


def _load_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except OSError as exc:
        raise UsageError(f"cannot read {path}: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise UsageError(f"{path} is not a UTF-8 text file ({exc.reason})") from exc
    except json.JSONDecodeError as exc:
        raise UsageError(f"{path} is not valid JSON: {exc.msg} at line {exc.lineno}") from exc


def _json_arg(text: str | None, flag: str) -> Any:
    if text is None:
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise UsageError(f"{flag} must be JSON, e.g. [[1, 0], [0, 1]]; got {text!r}") from exc


def _cmd_theory_appendix(args: argparse.Namespace) -> None:
    from agents import theory

    print(json.dumps(theory.appendix_report(config.from_args(theory.MonteCarloConfig, args))))


def _cmd_theory_simulate(args: argparse.Namespace) -> None:
    from agents import theory

    spec = theory.parse_spec(_load_json(Path(args.spec)))
    print(json.dumps(theory.evaluate(spec.game(), spec.trials, spec.seed)))


def _cmd_theory_optimize(args: argparse.Namespace) -> None:
    from agents import theory

    runs = config.from_args(theory.MonteCarloConfig, args)
    ascent = config.from_args(theory.OptimizeConfig, args)
    init = args.init if args.init in ("one-hot", "random") else _json_arg(args.init, "--init")
    start = theory.initial_tokens(init, args.z, args.c, runs.seed)
    spec = config.build(
        theory.GameSpec,
        tokens=start.tolist(),
        prior=_json_arg(args.prior, "--prior"),
        reward=_json_arg(args.reward, "--reward"),
        **asdict(runs),
    )
    print(json.dumps(theory.optimize_report(spec.game(), ascent, runs.seed, runs.trials)))


def _add_theory(commands: Commands) -> None:
    from agents import theory

    group = _group(commands, "theory", "noisy-channel decision theory")
    appendix = _command(
        group, "appendix", "one-hot vs the appendix's alternative tokens", _cmd_theory_appendix
    )
    config.add_flags(appendix, theory.MonteCarloConfig)
    simulate = _command(
        group, "simulate", "expected reward of the tokens in SPEC.json", _cmd_theory_simulate
    )
    simulate.add_argument(
        "spec",
        metavar="SPEC.json",
        help='{"tokens": [[...]], and optionally "prior", "reward", "sigma", "trials", "seed"}',
    )
    optimize = _command(group, "optimize", "gradient ascent on the tokens T", _cmd_theory_optimize)
    optimize.add_argument("--z", type=int, default=3, help="number of tokens (default: 3)")
    optimize.add_argument("--c", type=int, default=3, help="channel dimensions (default: 3)")
    optimize.add_argument("--prior", help="JSON list of z probabilities (default: uniform)")
    optimize.add_argument("--reward", help="JSON z-by-z matrix (default: identity)")
    optimize.add_argument(
        "--init", default="random", help='"one-hot", "random" or a JSON matrix (default: random)'
    )
    config.add_flags(optimize, theory.MonteCarloConfig)
    config.add_flags(optimize, theory.OptimizeConfig)


# --- analyze ---------------------------------------------------------------------------------


def _cmd_analyze(args: argparse.Namespace) -> None:
    """A rounds.csv (its columns hold ``round`` and ``role``) gets the game analysis."""
    from agents import analysis, game_analysis

    unfiltered = {"sd_filter": None} if args.no_time_filter else {}
    columns, rows = analysis.read_csv(Path(args.export))
    if game_analysis.is_rounds_export(columns):
        _refuse_flags(
            args,
            ("chance", "drop_failed_checks"),
            "a rounds.csv export: chance is 1/k with k pictures per round, and game studies "
            "have no attention checks",
        )
        rounds_cfg = config.from_args(game_analysis.RoundsConfig, args, **unfiltered)
        played = game_analysis.analyze_rounds(game_analysis.parse_rows(rows), rounds_cfg)
        report = game_analysis.format_report
        print(json.dumps(played.to_json(), indent=2) if args.json else report(played, rounds_cfg))
        return
    _refuse_flags(args, ("block_rounds",), "a responses.csv export: it has no rounds")
    cfg = config.from_args(analysis.AnalysisConfig, args, **unfiltered)
    result = analysis.analyze(analysis.parse_rows(rows), cfg)
    print(
        json.dumps(result.to_json(), indent=2) if args.json else analysis.format_report(result, cfg)
    )


def _refuse_flags(args: argparse.Namespace, names: tuple[str, ...], why: str) -> None:
    """A flag of the other kind of export is a mistake, not something to ignore."""
    given = ["--" + name.replace("_", "-") for name in names if getattr(args, name)]
    if given:
        verb = "does" if len(given) == 1 else "do"
        raise UsageError(f"{' and '.join(given)} {verb} not apply to {why}")


def _add_analyze(commands: Commands) -> None:
    from agents import analysis, game_analysis

    analyze = _command(
        commands,
        "analyze",
        "analyze a study's export: responses.csv (token study) or rounds.csv (game study)",
        _cmd_analyze,
    )
    analyze.add_argument("export", help="responses.csv or rounds.csv exported by the study service")
    config.add_flags(
        analyze, analysis.AnalysisConfig, only=("baseline", "chance", "drop_failed_checks")
    )
    config.add_flags(analyze, game_analysis.RoundsConfig, only=("block_rounds",))
    analyze.add_argument(
        "--exclude", action="extend", nargs="+", metavar="GROUP", help="leave out these groups"
    )
    window = analyze.add_mutually_exclusive_group()
    window.add_argument(
        "--sd",
        dest="sd_filter",
        type=float,
        metavar="SDS",
        help=f"time filter width in SDs (default: {analysis.AnalysisConfig().sd_filter})",
    )
    window.add_argument("--no-time-filter", action="store_true", help="keep every trial")
    analyze.add_argument("--json", action="store_true", help="print JSON instead of the report")


# --- train and sweeps ------------------------------------------------------------------------


def _torch_threads(threads: int) -> None:
    """Tiny networks train fastest on one torch thread."""
    import torch

    torch.set_num_threads(max(1, threads))


def _count(text: str) -> int:
    """An argparse type: a whole number >= 1."""
    if not text.strip().isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text!r}")
    return int(text)


def _captions(args: argparse.Namespace) -> Path | None:
    return Path(args.captions).resolve() if args.captions else None


def _direct_settings(args: argparse.Namespace) -> Any:
    """The DirectConfig of ``--direct KEY=VALUE`` flags (None: none given)."""
    from agents import direct

    if not args.direct:
        return None
    if args.trainer != "direct":
        raise ConfigError("--direct settings need --trainer direct")
    return direct.DirectConfig.from_options(args.direct)


def _add_trainer_flags(parser: argparse.ArgumentParser) -> None:
    from agents import direct

    parser.add_argument(
        "--trainer",
        default="maddpg",
        choices=direct.TRAINERS,
        help="MADDPG (the paper's) or the direct end-to-end trainer (default: maddpg)",
    )
    parser.add_argument(
        "--direct",
        action="append",
        metavar="KEY=VALUE",
        help="a direct-trainer setting (DirectConfig field), e.g. steps=600; repeatable",
    )
    parser.add_argument("--captions", help="class,text CSV for the Caption conditions")


def _cmd_train(args: argparse.Namespace) -> None:
    from agents import direct, sweep, team

    _torch_threads(args.threads)
    if args.trainer == "direct" and args.episodes is not None:
        raise ConfigError(
            "--episodes sets MADDPG's length; the direct trainer's is --direct steps=N "
            f"(each step plays {direct.DirectConfig().batch_size} episodes)"
        )
    base = team.human_study_config(0) if args.human_study else None
    cfg = config.from_args(team.TeamConfig, args, base=base)
    settings = _direct_settings(args)
    context = sweep.load_context(registry.models_dir(), _captions(args))
    metrics, trained = sweep.run_team(
        cfg, context, args.trials, not args.no_save, args.trainer, settings
    )
    print(json.dumps({"team": trained.id, **metrics}, indent=2))
    if not args.no_save:
        print(f"saved {trained.id} ({trained.sha256[:12]})")


def _add_train(commands: Commands) -> None:
    from agents import evaluation, team

    train = _command(
        commands, "train", "train, evaluate and save one reference-game team", _cmd_train
    )
    config.add_flags(
        train,
        team.TeamConfig,
        only=("method", "seed", "episodes", "sigma", "reward", "listener_grounding"),
    )
    train.add_argument(
        "--holdout",
        nargs=2,
        metavar=("ANIMAL", "VEHICLE"),
        help="the (animal, vehicle) pair never seen in training (default: none, all classes)",
    )
    train.add_argument(
        "--examples",
        dest="grounding_examples",
        type=int,
        metavar="N",
        help="supervised grounding pairs (default: 100, the paper's)",
    )
    train.add_argument(
        "--human-study",
        action="store_true",
        help="start from the human-study recipe (proto-free, c=2, all classes, sigma 0.2)",
    )
    train.add_argument(
        "--trials",
        type=_count,
        default=evaluation.TRIALS,
        help=f"evaluation trials per condition (default: {evaluation.TRIALS})",
    )
    train.add_argument("--threads", type=int, default=1, help="torch threads (default: 1)")
    train.add_argument("--no-save", action="store_true", help="evaluate only; save nothing")
    _add_trainer_flags(train)


def _cmd_sweep_reference(args: argparse.Namespace) -> None:
    from agents import runner, sweep

    cfg = config.from_args(sweep.SweepConfig, args, kind=args.action, direct=_direct_settings(args))
    executor = config.from_args(runner.ExecutorConfig, args)
    out = Path(args.out or f"runs/{args.action}.csv")
    rows = sweep.run(cfg, out, None, _captions(args), executor, describe=sweep.describe_row)
    print(sweep.table(args.action, rows))
    print(f"teams recorded in {out}")


def _cmd_sweep_selfplay(args: argparse.Namespace) -> None:
    from agents import runner
    from agents.selfplay import oracle, rows, sweep, tables, training

    cfg = config.from_args(
        sweep.SweepConfig, args, training=config.from_args(training.TrainingConfig, args)
    )
    executor = config.from_args(runner.ExecutorConfig, args)
    scores = sweep.run_sweep(cfg, Path(args.out), executor, describe=sweep.describe_team)
    floors = {key: oracle.oracle_score(rows.ROWS_BY_KEY[key]) for key in cfg.rows}
    print(tables.format_tables(tables.summarize(scores, floors), cfg.rows))
    print(tables.CHANNEL_USE_LEGEND)
    print(f"teams recorded in {args.out}")


def _cmd_sweep_figures(args: argparse.Namespace) -> None:
    from agents.selfplay import figures, training

    scale = config.from_args(training.TrainingConfig, args).episode_scale
    teams = figures.figure_teams(scale, args.seed, retrain=args.retrain)
    for name, (_, score) in teams.items():
        print(f"{name} team ({score.row}, {score.episodes} episodes): reward {score.reward:.1f}")
    for path in figures.render_figures(teams, Path(args.out), args.seed):
        print(f"wrote {path}")


def _add_sweeps(commands: Commands) -> None:
    """``protocomm sweep <kind>``: the reference-game tables, the self-play tables, figures."""
    from agents import runner, sweep
    from agents.selfplay import sweep as selfplay
    from agents.selfplay import training

    group = _group(commands, "sweep", "experiment sweeps (resumable)")
    for kind in sweep.KINDS:
        cmd = _command(
            group, kind, f"the {kind} reference-game table (resumable)", _cmd_sweep_reference
        )
        config.add_flags(cmd, sweep.SweepConfig, skip=("kind", "trainer", "direct"))
        _add_trainer_flags(cmd)
        config.add_flags(cmd, runner.ExecutorConfig)
        cmd.add_argument("--out", help=f"CSV of teams (default: runs/{kind}.csv)")
    cmd = _command(
        group, "selfplay", "the robustness and uniform tables (resumable)", _cmd_sweep_selfplay
    )
    config.add_flags(cmd, selfplay.SweepConfig, skip=("training",))
    config.add_flags(cmd, training.TrainingConfig)
    config.add_flags(cmd, runner.ExecutorConfig)
    cmd.add_argument(
        "--out", default="runs/selfplay.csv", help="CSV of teams (default: runs/selfplay.csv)"
    )
    figures = _command(
        group, "selfplay-figures", "the prototype, path and interpolation PNGs", _cmd_sweep_figures
    )
    config.add_flags(figures, training.TrainingConfig, only=("episode_scale",))
    figures.add_argument("--seed", type=int, default=0, help="the teams' seed (default: 0)")
    figures.add_argument("--retrain", action="store_true", help="ignore saved figure teams")
    figures.add_argument("--out", default="docs", help="folder for the PNGs (default: docs)")


def build_parser(
    more_commands: Callable[[Commands], None] | None = None,
) -> argparse.ArgumentParser:
    """The science commands, plus those ``more_commands`` adds to the subcommand set."""
    parser = argparse.ArgumentParser(prog="protocomm", description=DESCRIPTION)
    parser.add_argument(
        "-v", "--verbose", action="store_true", help="log progress details; show errors' tracebacks"
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (_add_data, _add_features, _add_models, _add_language, _add_theory):
        add(commands)
    for add in (_add_sweeps, _add_train, _add_analyze):
        add(commands)
    if more_commands is not None:
        more_commands(commands)
    return parser


def main(
    argv: Sequence[str] | None = None, more_commands: Callable[[Commands], None] | None = None
) -> int:
    """Run one command: 0, or 2 with one sentence for a user's mistake (a ProtocommError).

    Any other exception propagates with its traceback; Ctrl-C gives 130.
    """
    args = build_parser(more_commands).parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s: %(message)s",
    )
    try:
        args.run(args)
    except ProtocommError as exc:
        if args.verbose:
            traceback.print_exception(exc)
        print(f"protocomm: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("protocomm: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `protocomm models list | head`: the reader left; say nothing more
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
