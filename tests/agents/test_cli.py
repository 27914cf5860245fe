"""The ``protocomm`` command: user errors are one sentence (exit 2), bugs show their traceback,
and the flags generated from the configs reach the configs."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from agents import analysis, cli, data, features, runner, sweep, team, theory
from agents.selfplay import sweep as selfplay
from agents.selfplay import training

REFERENCE_KINDS = list(sweep.KINDS)


@pytest.fixture
def export(tmp_path: Path) -> Path:
    path = tmp_path / "responses.csv"
    rows = [f"{group},w{i},{int(i % 3 > 0)},{4000 + i}" for group in "AB" for i in range(30)]
    path.write_text("group,worker_id,correct,duration_ms\n" + "\n".join(rows) + "\n")
    return path


def user_errors(tmp: Path, export: Path) -> list[tuple[list[str], str]]:
    """(argv, what the sentence says) for one user mistake per kind of command."""
    return [
        (["analyze", str(tmp / "missing.csv")], "missing.csv does not exist"),
        (["analyze", str(export), "--baseline", "A", "--exclude", "A"], "cannot also be excluded"),
        (["analyze", str(export), "--exclude", "C"], "--exclude names unknown group(s) ['C']"),
        (["theory", "simulate", str(tmp / "missing.json")], "cannot read"),
        (["theory", "optimize", "--prior", "[0.5, 0.6, 0.2]"], "prior must sum to 1"),
        (["theory", "optimize", "--reward", "[[1, 0]"], "--reward must be JSON"),
        (["theory", "appendix", "--trials", "1"], "trials: input should be greater than"),
        (["data", "import", str(tmp / "nope.tar.gz")], "nope.tar.gz does not exist"),
        (["data", "fetch", "--url", "nowhere"], "expected an http(s)://"),
        (["models", "list", "--kind", "nothing"], "no artifacts of kind 'nothing'"),
        (["embed", " ", "--embedder", "hand"], "every text must be a non-empty string"),
        (["features", "build", "--width", "1"], "pca_dims (10) cannot exceed"),
        (["language", "build", "--figure", "pca.svg"], "--figure takes a .png path"),
        (["train", "--direct", "steps=5"], "--direct settings need --trainer direct"),
        (["train", "--trainer", "direct", "--episodes", "9"], "--direct steps=N"),
        (["sweep", "zero-shot", "--address", "auto"], "apply to the ray executor"),
        (["sweep", "selfplay", "--rows", "nowhere"], "unknown row(s) nowhere"),
        (["sweep", "selfplay-figures", "--episode-scale", "2"], "episode_scale: input should be"),
    ]


def test_a_user_error_is_one_sentence_with_exit_2(
    tmp_path: Path,
    export: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setenv("PROTOCOMM_DATA_DIR", str(tmp_path / "data"))
    for argv, message in user_errors(tmp_path, export):
        assert cli.main(argv) == 2, argv
        captured = capsys.readouterr()
        assert captured.out == "", argv
        assert captured.err.startswith("protocomm: error: ") and captured.err.count("\n") == 1, argv
        assert message in captured.err, (argv, captured.err)


def test_verbose_adds_the_traceback_of_a_user_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["-v", "analyze", str(tmp_path / "missing.csv")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("Traceback (most recent call last):")
    assert "AnalysisError" in err
    assert err.splitlines()[-1] == f"protocomm: error: {tmp_path / 'missing.csv'} does not exist"


@pytest.mark.parametrize("bug", [ValueError("a bug"), KeyError("row"), TypeError("a bug")])
def test_a_bug_is_not_a_user_error(
    bug: Exception, export: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(*args: object, **kwargs: object) -> None:
        raise bug

    monkeypatch.setattr(analysis, "analyze", broken)
    with pytest.raises(type(bug)):
        cli.main(["analyze", str(export)])


def test_a_bug_in_a_library_call_propagates(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(path: Path, root: Path | None = None) -> dict[str, int]:
        raise FileNotFoundError(path)  # a missing file the code, not the user, got wrong

    monkeypatch.setattr(data, "import_path", broken)
    with pytest.raises(FileNotFoundError):
        cli.main(["data", "import", str(tmp_path)])


def test_the_installed_command_shows_a_bugs_traceback_and_exits_1(export: Path) -> None:
    script = (
        "import sys\n"
        "from agents import analysis\n"
        "from app import cli\n"
        "def broken(*args): raise KeyError('a bug')\n"
        "analysis.analyze = broken\n"
        f"sys.exit(cli.main(['analyze', {str(export)!r}]))\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode == 1
    assert "Traceback (most recent call last):" in done.stderr
    assert done.stderr.strip().splitlines()[-1] == "KeyError: 'a bug'"
    assert "protocomm: error" not in done.stderr


def test_interrupt_exits_130(
    export: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def interrupted(*args: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(analysis, "analyze", interrupted)
    assert cli.main(["analyze", str(export)]) == 130
    assert capsys.readouterr().err == "protocomm: interrupted\n"


@pytest.mark.parametrize(
    "argv",
    [
        ["features", "build", "--epochs", "many"],
        ["theory", "optimize", "--steps", "1.5"],
        ["sweep", "zero-shot", "--executor", "slurm"],
        ["train", "--trials", "0"],
        ["bogus"],
    ],
)
def test_argparse_errors_exit_2(argv: list[str]) -> None:
    with pytest.raises(SystemExit) as caught:
        cli.main(argv)
    assert caught.value.code == 2


def _subcommands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> list[Any]:
    """(argv, parser) of every command, groups included."""
    found = [(path, parser)]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found += _subcommands(sub, (*path, name))
    return found


def test_every_command_has_help(capsys: pytest.CaptureFixture[str]) -> None:
    commands = _subcommands(cli.build_parser())
    assert {path for path, _ in commands} >= {
        ("data", "fetch"),
        ("features", "build"),
        ("models", "list"),
        ("embed",),
        ("language", "build"),
        ("theory", "optimize"),
        ("sweep", "selfplay-figures"),
        *((("sweep", kind)) for kind in REFERENCE_KINDS),
        ("train",),
        ("analyze",),
    }
    for path, _ in commands:
        with pytest.raises(SystemExit) as caught:
            cli.main([*path, "--help"])
        assert caught.value.code == 0
        assert "usage: protocomm" in capsys.readouterr().out
    text = " ".join(cli.build_parser().format_help().split())
    assert "theory noisy-channel decision theory" in text


def test_generated_flags_carry_the_field_docs_and_defaults() -> None:
    parser = dict(_subcommands(cli.build_parser()))
    build = " ".join(parser[("features", "build")].format_help().split())
    assert (
        "--epochs EPOCHS Training epochs (one-cycle schedule over all of them). (default: 24)"
        in build
    )
    optimize = " ".join(parser[("theory", "optimize")].format_help().split())
    assert "--steps STEPS Adam steps. (default: 300)" in optimize
    for path in [("sweep", kind) for kind in [*REFERENCE_KINDS, "selfplay"]]:
        flags = " ".join(parser[path].format_help().split())
        for flag in ("--executor {local,ray}", "--workers WORKERS", "--address", "--storage"):
            assert flag in flags, (path, flag)


def _capture(monkeypatch: pytest.MonkeyPatch, module: Any, name: str, result: Any) -> dict:
    """Replace ``module.name`` by a function that records its arguments."""
    seen: dict[str, Any] = {}

    def record(*args: Any, **kwargs: Any) -> Any:
        seen.update(args=args, kwargs=kwargs)
        return result

    monkeypatch.setattr(module, name, record)
    return seen


def test_features_build_flags_make_the_config(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    seen = _capture(monkeypatch, features, "build", {"test_accuracy": 0.5})
    assert cli.main(["features", "build", "--epochs", "3", "--pca-dims", "8"]) == 0
    assert seen["args"] == (features.FeatureConfig(epochs=3, pca_dims=8),)
    assert json.loads(capsys.readouterr().out) == {"test_accuracy": 0.5}


def test_theory_optimize_flags_make_the_configs(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    seen = _capture(monkeypatch, theory, "optimize_report", {"steps": 7})
    argv = ["theory", "optimize", "--init", "one-hot", "--sigma", "0.3", "--trials", "50"]
    assert cli.main([*argv, "--steps", "7", "--temperature", "0.1", "--seed", "4"]) == 0
    game, ascent, seed, trials = seen["args"]
    assert ascent == theory.OptimizeConfig(steps=7, temperature=0.1)
    assert (game.sigma, seed, trials) == (0.3, 4, 50)
    assert game.tokens.tolist() == [[1, 0, 0], [0, 1, 0], [0, 0, 1]]


def test_analyze_flags_make_the_config(
    export: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    seen = _capture(monkeypatch, analysis, "format_report", "report")
    argv = ["analyze", str(export), "--baseline", "A", "--exclude", "C", "D", "--exclude", "E"]
    monkeypatch.setattr(analysis, "analyze", lambda responses, cfg: cfg)
    assert cli.main([*argv, "--no-time-filter", "--drop-failed-checks", "--chance", "0.25"]) == 0
    assert seen["args"][1] == analysis.AnalysisConfig(
        "A", ("C", "D", "E"), sd_filter=None, chance=0.25, drop_failed_checks=True
    )
    assert capsys.readouterr().out == "report\n"


def test_train_flags_make_the_team_config(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    class Saved:
        id, sha256 = "teams/x", "0" * 64

    monkeypatch.setattr(sweep, "load_context", lambda models, captions: None)
    seen = _capture(monkeypatch, sweep, "run_team", ({"label_in": 0.9}, Saved()))
    argv = ["train", "--method", "onehot", "--holdout", "cat", "truck", "--examples", "20"]
    assert cli.main([*argv, "--seed", "3", "--sigma", "0", "--trials", "9", "--no-save"]) == 0
    cfg, _, trials, save, trainer, direct = seen["args"]
    assert cfg == team.TeamConfig(
        method="onehot", holdout=("cat", "truck"), grounding_examples=20, seed=3, sigma=0.0
    )
    assert (trials, save, trainer, direct) == (9, False, "maddpg", None)
    assert cli.main(["train", "--human-study", "--seed", "2", "--no-save"]) == 0
    assert seen["args"][0] == team.human_study_config(2)
    capsys.readouterr()


@pytest.mark.parametrize("kind", REFERENCE_KINDS)
def test_reference_sweep_flags_make_the_configs(
    kind: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    seen = _capture(monkeypatch, sweep, "run", [])
    monkeypatch.setattr(sweep, "table", lambda kind, rows: f"table of {kind}")
    argv = ["sweep", kind, "--seeds", "2", "--holdouts", "3", "--save-teams"]
    assert cli.main([*argv, "--executor", "ray", "--address", "auto"]) == 0
    cfg, out = seen["args"][:2]
    assert cfg == sweep.SweepConfig(kind=kind, seeds=2, holdouts=3, save_teams=True)
    assert out == Path(f"runs/{kind}.csv")
    assert seen["args"][4] == runner.ExecutorConfig(executor="ray", address="auto")
    assert capsys.readouterr().out == f"table of {kind}\nteams recorded in runs/{kind}.csv\n"


def test_selfplay_sweep_flags_make_the_configs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    seen = _capture(monkeypatch, selfplay, "run_sweep", [])
    argv = ["sweep", "selfplay", "--rows", "tri-unif,uniform", "--seeds", "2"]
    argv += ["--episode-scale", "0.5", "--workers", "1", "--out", str(tmp_path / "s.csv")]
    assert cli.main(argv) == 0
    cfg, out, executor = seen["args"][:3]
    assert cfg == selfplay.SweepConfig(
        rows=("tri-unif", "uniform"), seeds=2, training=training.TrainingConfig(episode_scale=0.5)
    )
    assert (out, executor) == (tmp_path / "s.csv", runner.ExecutorConfig(workers=1))
    capsys.readouterr()
