"""The ``protocomm`` command: parses flags, calls the library, prints results.

Each subcommand lives in a small ``_cmd_*`` function; errors that users can fix
(missing data, bad files, bad flags) print one sentence and exit with status 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

from tqdm import tqdm

from agents import data, registry


class UsageError(Exception):
    """A bad command line or input file; printed as one sentence."""


USER_ERRORS: tuple[type[Exception], ...] = (
    UsageError,
    data.DataError,
    registry.ArtifactError,
    ValueError,
    FileNotFoundError,
)


def _progress_bar(desc: str) -> Callable[[int, int], None]:
    bar = tqdm(desc=desc, unit="B", unit_scale=True)

    def update(done: int, total: int) -> None:
        if total and bar.total != total:
            bar.total = total
        bar.update(done - bar.n)

    return update


def _cmd_data_fetch(args: argparse.Namespace) -> None:
    counts = data.fetch(url=args.url, md5=args.md5, progress=_progress_bar("CIFAR-10"))
    print(
        f"imported {counts['train']} train and {counts['test']} test images into {data.cache_dir()}"
    )


def _cmd_data_import(args: argparse.Namespace) -> None:
    counts = data.import_path(Path(args.path))
    print(
        f"imported {counts['train']} train and {counts['test']} test images into {data.cache_dir()}"
    )


def _cmd_features_build(args: argparse.Namespace) -> None:
    from agents import features  # torch-heavy; imported only when needed

    overrides = {f.name: getattr(args, f.name) for f in fields(features.FeatureConfig)}
    cfg = features.FeatureConfig(**{k: v for k, v in overrides.items() if v is not None})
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


def _cmd_models_list(args: argparse.Namespace) -> None:
    artifacts = registry.list_artifacts(args.kind)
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


def _cmd_embed(args: argparse.Namespace) -> None:
    from agents import language

    embedder = language.load_embedder(args.embedder)
    for text, token in zip(args.texts, embedder.embed(args.texts)):
        print(json.dumps({"text": text, "token": [round(float(v), 4) for v in token]}))


def _cmd_language_build(args: argparse.Namespace) -> None:
    from agents import language

    artifact = language.build_pca()
    print(f"saved {artifact.id} (explained variance {artifact.metrics['explained_variance']:.3f})")
    if args.figure:
        language.render_figure(Path(args.figure))
        print(f"wrote {args.figure}")


def _load_json(path: str) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise UsageError(f"{path} is not valid JSON: {exc.msg} at line {exc.lineno}") from exc


def _json_arg(text: str | None, name: str) -> Any:
    if text is None:
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise UsageError(f"{name} must be JSON, e.g. [[1, 0], [0, 1]]; got {text!r}") from exc


def _cmd_theory_appendix(args: argparse.Namespace) -> None:
    from agents import theory

    print(json.dumps(theory.appendix_report(args.sigma, args.trials, args.seed)))


def _cmd_theory_simulate(args: argparse.Namespace) -> None:
    from agents import theory

    game, trials, seed = theory.parse_spec(_load_json(args.spec))
    print(json.dumps(theory.evaluate(game, trials, seed)))


def _cmd_theory_optimize(args: argparse.Namespace) -> None:
    from agents import theory

    init = args.init if args.init in ("one-hot", "random") else _json_arg(args.init, "--init")
    tokens = theory.initial_tokens(init, args.z, args.c, args.seed)
    prior, reward = _json_arg(args.prior, "--prior"), _json_arg(args.reward, "--reward")
    game = theory.Game.create(tokens, prior, reward, args.sigma)
    config = theory.OptimizeConfig(steps=args.steps, lr=args.lr, samples=args.samples)
    print(json.dumps(theory.optimize_report(game, config, args.seed, args.trials)))


def _cmd_analyze(args: argparse.Namespace) -> None:
    from agents import analysis

    cfg = analysis.AnalysisConfig(
        baseline=args.baseline,
        exclude=tuple(args.exclude),
        sd_filter=None if args.no_time_filter else args.sd,
        drop_failed_checks=args.drop_failed_checks,
    )
    result = analysis.analyze(analysis.read_export(Path(args.export)), cfg)
    if args.json:
        print(json.dumps(result.to_json(), indent=2))
    else:
        print(analysis.format_report(result, cfg))


def _sweep_config(args: argparse.Namespace) -> Any:
    from agents import selfplay

    rows = tuple(r for r in args.rows.split(",") if r) if args.rows else selfplay.SweepConfig.rows
    return selfplay.SweepConfig(
        rows=rows,
        seeds=args.seeds,
        eval_episodes=args.eval_episodes,
        episode_scale=args.episode_scale,
        workers=args.workers,
        batch_size=args.batch_size,
    )


def _cmd_sweep_selfplay(args: argparse.Namespace) -> None:
    from agents import selfplay

    sweep = _sweep_config(args)

    def progress(score: Any, count: int, total: int) -> None:
        print(
            f"[{count}/{total}] {score.row} {score.method} seed {score.seed}: "
            f"{score.reward:.1f} ({score.wall_s:.0f} s)",
            flush=True,
        )

    scores = selfplay.run_sweep(sweep, Path(args.out), progress)
    print(selfplay.format_tables(selfplay.summarize(scores), sweep.rows))
    print(f"teams recorded in {args.out}")


def _cmd_sweep_figures(args: argparse.Namespace) -> None:
    from agents import selfplay

    teams = selfplay.figure_teams(args.episode_scale, args.seed, retrain=args.retrain)
    for name, (_, score) in teams.items():
        print(f"{name} team ({score.row}, {score.episodes} episodes): reward {score.reward:.1f}")
    for path in selfplay.render_figures(teams, Path(args.out), args.seed):
        print(f"wrote {path}")


def _cmd_train(args: argparse.Namespace) -> None:
    from agents import sweep, team

    torch_threads(args.threads)
    if args.human_study:
        cfg = team.human_study_config(args.seed)
    else:
        holdout = tuple(args.holdout) if args.holdout else None
        cfg = team.TeamConfig(method=args.method, holdout=holdout, seed=args.seed)
    overrides = {"episodes": args.episodes, "sigma": args.sigma, "reward": args.reward}
    overrides["grounding_examples"] = args.examples
    overrides["listener_grounding"] = args.listener_grounding
    cfg = team.TeamConfig(
        **{**asdict(cfg), **{k: v for k, v in overrides.items() if v is not None}}
    )
    direct_cfg = _direct_config(args)
    captions = Path(args.captions).resolve() if args.captions else None
    context = sweep.load_context(registry.models_dir(), captions)
    metrics, trained = sweep.run_team(
        cfg, context, args.trials, save=not args.no_save, trainer=args.trainer, direct=direct_cfg
    )
    print(json.dumps({"team": trained.id, **metrics}, indent=2))
    if not args.no_save:
        print(f"saved {trained.id} ({trained.sha256[:12]})")


def _direct_config(args: argparse.Namespace) -> Any:
    """The DirectConfig of ``--direct KEY=VALUE`` flags; None for MADDPG runs."""
    from agents import direct

    if args.trainer != "direct":
        if args.direct:
            raise ValueError("--direct settings need --trainer direct")
        return None
    if args.episodes is not None:
        raise ValueError(
            "--episodes sets MADDPG's length; the direct trainer's is --direct steps=N "
            f"(each step plays {direct.DirectConfig().batch_size} episodes)"
        )
    return direct.DirectConfig.from_options(args.direct)


def _cmd_sweep_reference(args: argparse.Namespace) -> None:
    from agents import sweep

    cfg = sweep.SweepConfig(
        trainer=args.trainer,
        direct=_direct_config(args),
        kind=args.action,
        seeds=args.seeds,
        holdouts=args.holdouts,
        episodes=args.episodes,
        trials=args.trials,
        workers=args.workers,
        save_teams=args.save_teams,
        methods=tuple(args.methods.split(",")) if args.methods else None,
    )

    def progress(count: int, total: int, row: dict[str, Any]) -> None:
        print(
            f"[{count}/{total}] {row['key']}: label in {row['label_in']} out {row['label_out']}"
            f" self in {row['self_in']} ({row['train_s']} s)",
            flush=True,
        )

    out = Path(args.out or f"runs/{args.action}.csv")
    captions = Path(args.captions).resolve() if args.captions else None
    rows = sweep.run(cfg, out, registry.models_dir(), captions, progress)
    print(sweep.table(args.action, rows))
    print(f"teams recorded in {out}")


def torch_threads(threads: int) -> None:
    """Tiny networks train fastest on one torch thread."""
    import torch

    torch.set_num_threads(max(1, threads))


def _add_reference_commands(commands: Any, sweep: Any) -> None:
    """`protocomm train` and `protocomm sweep <reference-game kind>` (sweep.KINDS)."""
    from agents import sweep as sweeps
    from agents import team

    train = commands.add_parser("train", help="train, evaluate and save one reference-game team")
    train.add_argument("--method", default="proto-bert", choices=team.METHODS)
    train.add_argument("--holdout", nargs=2, metavar=("ANIMAL", "VEHICLE"))
    train.add_argument(
        "--human-study",
        dest="human_study",
        action="store_true",
        help="the human-study recipe (proto-free, c=2, all classes, sigma 0.2)",
    )
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--episodes", type=int)
    train.add_argument("--sigma", type=float)
    train.add_argument("--reward", choices=("paper", "identity"))
    train.add_argument("--examples", type=int, help="supervised grounding pairs (paper: 100)")
    train.add_argument(
        "--listener-grounding",
        dest="listener_grounding",
        type=float,
        help="MADDPG: weight of the listener's loss on the grounding pairs (default 1; 0: none)",
    )
    train.add_argument("--captions", help="class,text CSV for the Caption rows")
    train.add_argument("--trials", type=int, default=500)
    train.add_argument("--threads", type=int, default=1)
    train.add_argument("--no-save", dest="no_save", action="store_true")
    _add_trainer_flags(train)
    train.set_defaults(run=_cmd_train)
    for kind in sweeps.KINDS:
        cmd = sweep.add_parser(kind, help=f"the {kind} reference-game table (resumable)")
        cmd.add_argument("--seeds", type=int, default=5)
        cmd.add_argument("--holdouts", type=int, default=24, help="first N of the 24 pairs")
        cmd.add_argument("--episodes", type=int, help="override the paper's episodes")
        cmd.add_argument("--trials", type=int, default=500)
        cmd.add_argument("--workers", type=int, default=2)
        cmd.add_argument("--captions", help="class,text CSV for the Caption columns")
        cmd.add_argument(
            "--save-teams",
            dest="save_teams",
            action="store_true",
            help="also save the seed-0 teams to the models directory",
        )
        cmd.add_argument("--methods", help="comma-separated subset of the table's methods")
        cmd.add_argument("--out", help="CSV of teams (default runs/<kind>.csv)")
        _add_trainer_flags(cmd)
        cmd.set_defaults(run=_cmd_sweep_reference)


def _add_trainer_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trainer", default="maddpg", choices=("maddpg", "direct"))
    parser.add_argument(
        "--direct",
        action="append",
        metavar="KEY=VALUE",
        help="a direct-trainer setting (DirectConfig field), e.g. steps=600; repeatable",
    )


Commands = argparse._SubParsersAction
"""Where a package adds its own subcommands (app.cli adds the service's)."""


def build_parser(
    more_commands: Callable[[Commands], None] | None = None,
) -> argparse.ArgumentParser:
    """The science commands, plus those ``more_commands`` adds to the subcommand set."""
    parser = argparse.ArgumentParser(prog="protocomm", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    commands = parser.add_subparsers(dest="command", required=True)

    data_parser = commands.add_parser("data", help="CIFAR-10: fetch or import").add_subparsers(
        dest="action", required=True
    )
    fetch = data_parser.add_parser("fetch", help="download the official CIFAR-10 archive")
    fetch.add_argument("--url", default=data.OFFICIAL_URL)
    fetch.add_argument("--md5", default=data.OFFICIAL_MD5)
    fetch.set_defaults(run=_cmd_data_fetch)
    imp = data_parser.add_parser("import", help="import an official archive or image tree")
    imp.add_argument("path", help="cifar-10-python.tar.gz, an image-folder tarball, or a folder")
    imp.set_defaults(run=_cmd_data_import)

    feats = commands.add_parser("features", help="image features").add_subparsers(
        dest="action", required=True
    )
    build = feats.add_parser("build", help="train the CNN, extract features, fit the PCA")
    build.add_argument("--width", type=int)
    build.add_argument("--epochs", type=int)
    build.add_argument("--batch-size", dest="batch_size", type=int)
    build.add_argument("--lr", type=float)
    build.add_argument("--seed", type=int)
    build.add_argument("--threads", type=int)
    for name in ("warmup_fraction", "weight_decay", "label_smoothing", "pca_dims"):
        build.set_defaults(**{name: None})
    build.set_defaults(run=_cmd_features_build)

    models = commands.add_parser("models", help="trained artifacts").add_subparsers(
        dest="action", required=True
    )
    listing = models.add_parser("list", help="list installed artifacts")
    listing.add_argument("--kind", help="only this kind (features, language, teams, ...)")
    listing.add_argument("--json", action="store_true")
    listing.set_defaults(run=_cmd_models_list)

    embed = commands.add_parser("embed", help="embed text as a 3-D token")
    embed.add_argument("texts", nargs="+")
    embed.add_argument("--embedder", default="bert", choices=("bert", "hand"))
    embed.set_defaults(run=_cmd_embed)

    lang = commands.add_parser("language", help="language embedder").add_subparsers(
        dest="action", required=True
    )
    lang_build = lang.add_parser("build", help="fit the 3-D PCA on the paper's 68 sentences")
    lang_build.add_argument("--figure", help="also render the 2-D PCA figure to this PNG")
    lang_build.set_defaults(run=_cmd_language_build)

    theory = commands.add_parser("theory", help="noisy-channel decision theory").add_subparsers(
        dest="action", required=True
    )
    appendix = theory.add_parser("appendix", help="one-hot vs the appendix's alternative tokens")
    appendix.add_argument("--sigma", type=float, default=0.5, help="noise standard deviation")
    appendix.add_argument("--trials", type=int, default=100_000)
    appendix.add_argument("--seed", type=int, default=0)
    appendix.set_defaults(run=_cmd_theory_appendix)
    simulate = theory.add_parser("simulate", help="expected reward of the tokens in SPEC.json")
    simulate.add_argument("spec", help='{"tokens": [[...]], "prior", "reward", "sigma", ...}')
    simulate.set_defaults(run=_cmd_theory_simulate)
    optimize = theory.add_parser("optimize", help="gradient ascent on the tokens T")
    optimize.add_argument("--z", type=int, default=3, help="number of tokens")
    optimize.add_argument("--c", type=int, default=3, help="channel dimensions")
    optimize.add_argument("--sigma", type=float, default=0.5, help="noise standard deviation")
    optimize.add_argument("--prior", help="JSON list of z probabilities (default uniform)")
    optimize.add_argument("--reward", help="JSON z-by-z matrix (default identity)")
    optimize.add_argument("--init", default="random", help='"one-hot", "random" or JSON matrix')
    optimize.add_argument("--steps", type=int, default=300, help="Adam steps")
    optimize.add_argument("--lr", type=float, default=0.02)
    optimize.add_argument("--samples", type=int, default=1024, help="noise draws per step")
    optimize.add_argument("--trials", type=int, default=100_000, help="Monte Carlo trials")
    optimize.add_argument("--seed", type=int, default=0)
    optimize.set_defaults(run=_cmd_theory_optimize)

    sweep = commands.add_parser("sweep", help="experiment sweeps (resumable)").add_subparsers(
        dest="action", required=True
    )
    selfplay_cmd = sweep.add_parser("selfplay", help="robustness and uniform tables (resumable)")
    selfplay_cmd.add_argument("--rows", help="comma-separated rows (default: all six)")
    selfplay_cmd.add_argument("--seeds", type=int, default=5)
    selfplay_cmd.add_argument("--eval-episodes", dest="eval_episodes", type=int, default=500)
    selfplay_cmd.add_argument(
        "--episode-scale", dest="episode_scale", type=float, default=1.0, help="x paper episodes"
    )
    selfplay_cmd.add_argument("--workers", type=int, default=2)
    selfplay_cmd.add_argument("--batch-size", dest="batch_size", type=int, default=1024)
    selfplay_cmd.add_argument("--out", default="runs/selfplay.csv", help="CSV of teams")
    selfplay_cmd.set_defaults(run=_cmd_sweep_selfplay)
    figures = sweep.add_parser("selfplay-figures", help="prototype, path, interpolation PNGs")
    figures.add_argument("--out", default="docs", help="folder for the PNGs")
    figures.add_argument("--episode-scale", dest="episode_scale", type=float, default=1.0)
    figures.add_argument("--seed", type=int, default=0)
    figures.add_argument("--retrain", action="store_true", help="ignore saved figure teams")
    figures.set_defaults(run=_cmd_sweep_figures)
    _add_reference_commands(commands, sweep)

    analyze = commands.add_parser("analyze", help="analyze a study's responses.csv export")
    analyze.add_argument("export", help="responses CSV exported by the study service")
    analyze.add_argument("--baseline", required=True, help="the group compared with the others")
    analyze.add_argument(
        "--exclude", action="extend", nargs="+", default=[], help="leave out these groups"
    )
    analyze.add_argument("--sd", type=float, default=3.0, help="time filter width in SDs")
    analyze.add_argument("--no-time-filter", action="store_true", help="keep every trial")
    analyze.add_argument(
        "--drop-failed-checks",
        action="store_true",
        help="drop every trial of workers who failed an attention check",
    )
    analyze.add_argument("--json", action="store_true")
    analyze.set_defaults(run=_cmd_analyze)
    if more_commands is not None:
        more_commands(commands)
    return parser


def main(
    argv: Sequence[str] | None = None, more_commands: Callable[[Commands], None] | None = None
) -> int:
    """Run one command; 2 with one sentence for a user's mistake (``USER_ERRORS``)."""
    parser = build_parser(more_commands)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s: %(message)s",
    )
    try:
        args.run(args)
    except USER_ERRORS as exc:
        print(f"protocomm: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("protocomm: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
