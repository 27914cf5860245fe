"""Sweeps and the `protocomm train` / `protocomm sweep` commands, on synthetic features."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from agents import direct, registry, sweep
from agents import team as teams
from agents.cli import main
from agents.envs.reference import all_holdouts

REPO_MODELS = Path(__file__).resolve().parents[2] / "models"


@pytest.fixture
def models(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A models directory with synthetic class-clustered features and the language PCA."""
    rng = np.random.default_rng(0)
    centroids = rng.normal(size=(10, 10)) * 6
    arrays = {}
    for split, n in (("train", 2000), ("test", 1000)):
        labels = np.arange(n) % 10
        arrays[split] = torch.from_numpy(
            (centroids[labels] + rng.normal(size=(n, 10)) * 3).astype(np.float32)
        )
        arrays[f"{split}_labels"] = torch.from_numpy(labels.astype(np.uint8))
    root = tmp_path / "models"
    registry.save("features", "cifar10", arrays, {}, {}, root, pca_sha256="synthetic")
    shutil.copytree(REPO_MODELS / "language", root / "language")
    monkeypatch.setenv("PROTOCOMM_MODELS_DIR", str(root))
    return root


def test_sweeps_have_the_papers_team_counts() -> None:
    counts = {kind: len(sweep.jobs(sweep.SweepConfig(kind=kind))) for kind in sweep.KINDS}
    assert counts == {
        "zero-shot": 480,
        "ablation": 480,
        "grounding1000": 360,
        "binary": 240,
        "human-study": 5,
    }
    keys = [job.key for job in sweep.jobs(sweep.SweepConfig(kind="ablation"))]
    assert len(set(keys)) == len(keys)


def test_bad_sweeps_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown sweep"):
        sweep.SweepConfig(kind="everything")
    with pytest.raises(ValueError, match="holdouts must be 1..24"):
        sweep.SweepConfig(holdouts=25)


def test_summary_is_mean_and_standard_error_in_percent() -> None:
    mean, se = sweep.summarize([0.5, 0.7]) or (0.0, 0.0)
    assert mean == pytest.approx(60.0) and se == pytest.approx(10.0)
    assert sweep.summarize([]) is None


def test_a_sweep_writes_rows_resumes_and_prints_the_papers_table(
    models: Path, tmp_path: Path
) -> None:
    cfg = sweep.SweepConfig(holdouts=1, seeds=1, episodes=100, trials=20, workers=1)
    out = tmp_path / "zero-shot.csv"
    captions = Path(__file__).resolve().parent.parent / "data" / "captions.csv"
    rows = sweep.run(cfg, out, models, captions)
    assert [r["method"] for r in rows] == ["cont-bert", "proto-bert", "proto-hand", "onehot"]
    assert rows[1]["caption_in"] != "" and rows[3]["caption_in"] == ""
    assert (rows[0]["animal"], rows[0]["vehicle"]) == all_holdouts()[0]
    seen: list[int] = []
    again = sweep.run(cfg, out, models, captions, lambda i, n, r: seen.append(i))
    assert len(again) == 4 and seen == []  # nothing left to train
    text = sweep.table("zero-shot", again)
    assert "| Proto (BERT) (paper) | 120 | 93% (0.7) | 58% (1.0)" in text
    assert "| Proto (BERT) (ours) | 1 |" in text


def test_cli_train_saves_a_team(models: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["train", "--method", "onehot", "--holdout", "cat", "truck", "--episodes", "100"]
    assert main([*argv, "--trials", "20"]) == 0
    printed = capsys.readouterr().out
    assert "saved teams/onehot-cat-truck-s0" in printed and '"label_out"' in printed
    team = teams.load_team("teams/onehot-cat-truck-s0", models)
    assert "label_out" in team.metrics
    assert team.config["team"]["episodes"] == 100


def test_cli_refuses_bad_configs_in_one_sentence(
    models: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["train", "--holdout", "cat", "dog", "--episodes", "10"]) == 2
    err = capsys.readouterr().err
    assert "one animal" in err and err.count("\n") == 1
    assert main(["train", "--listener-grounding", "-1", "--episodes", "10"]) == 2
    assert "listener_grounding must be >= 0" in capsys.readouterr().err


def test_cli_sweep_prints_the_table(
    models: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "human.csv"
    argv = ["sweep", "human-study", "--seeds", "1", "--episodes", "100", "--trials", "20"]
    assert main([*argv, "--workers", "1", "--out", str(out), "--save-teams"]) == 0
    printed = capsys.readouterr().out
    assert "Proto (free, human study) (ours) | 1 |" in printed
    assert f"teams recorded in {out}" in printed
    saved = teams.load_team("teams/proto-free-all-s0", models)
    assert saved.class_tokens is not None and len(saved.class_tokens) == 10


def test_a_direct_sweep_records_its_trainer_and_settings(models: Path, tmp_path: Path) -> None:
    quick = direct.DirectConfig(steps=5, batch_size=64, listener_batch=64)
    cfg = sweep.SweepConfig(
        holdouts=1, seeds=1, trials=20, workers=1, methods=("proto-bert",), trainer="direct"
    )
    out = tmp_path / "direct.csv"
    rows = sweep.run(replace(cfg, direct=quick), out, models)
    assert [(r["trainer"], r["method"]) for r in rows] == [("direct", "proto-bert")]
    assert rows[0]["key"].startswith("proto-bert-direct-bird-airplane-s0-")
    written = json.loads(out.with_suffix(".config.json").read_text())
    assert written["trainer"] == "direct" and written["direct"]["steps"] == 5
    # Other direct settings are other teams; the same settings resume.
    assert len(sweep.run(replace(cfg, direct=replace(quick, steps=6)), out, models)) == 2
    assert len(sweep.run(replace(cfg, direct=quick), out, models)) == 2


def test_a_sweep_refuses_a_csv_with_other_columns(models: Path, tmp_path: Path) -> None:
    out = tmp_path / "old.csv"
    out.write_text("key,group,label_in\nx,y,0.5\n")
    with pytest.raises(ValueError, match="other columns"):
        sweep.run(sweep.SweepConfig(holdouts=1, seeds=1), out, models)
    assert out.read_text() == "key,group,label_in\nx,y,0.5\n"


def test_a_sweep_records_its_features_and_refuses_to_mix_them(models: Path, tmp_path: Path) -> None:
    cfg = sweep.SweepConfig(kind="human-study", seeds=1, episodes=50, trials=20, workers=1)
    out = tmp_path / "human.csv"
    sweep.run(cfg, out, models)
    config = out.with_suffix(".config.json")
    written = json.loads(config.read_text())
    assert written["features_sha256"] == registry.find("features/cifar10", models).sha256
    before = out.read_text()
    config.write_text(json.dumps({**written, "features_sha256": "0" * 64}))
    with pytest.raises(ValueError, match="other image features"):
        sweep.run(replace(cfg, seeds=2), out, models)
    assert out.read_text() == before


def test_direct_settings_come_from_key_value_flags() -> None:
    cfg = direct.DirectConfig.from_options(["steps=600", "objective=reward", "pretrain=false"])
    assert (cfg.steps, cfg.objective, cfg.pretrain) == (600, "reward", False)
    assert direct.DirectConfig.from_options(["sigma-start=0.3"]).sigma_start == 0.3
    assert direct.DirectConfig.from_options(None) == direct.DirectConfig()
    for bad, message in (
        (["speed=1"], "KEY one of steps"),
        (["steps"], "KEY=VALUE"),
        (["steps=many"], "needs an integer"),
        (["pretrain=maybe"], "true or false"),
        (["objective=hinge"], "objective must be"),
    ):
        with pytest.raises(ValueError, match=message):
            direct.DirectConfig.from_options(bad)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--trainer", "direct", "--episodes", "100"], "--direct steps=N"),
        (["--trainer", "direct", "--direct", "steps=x"], "needs an integer"),
        (["--direct", "steps=5"], "need --trainer direct"),
    ],
)
def test_cli_refuses_mismatched_trainer_flags(
    models: Path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    assert main(["train", "--holdout", "cat", "truck", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_cli_trains_a_direct_team_with_its_settings(
    models: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["train", "--trainer", "direct", "--holdout", "cat", "truck", "--trials", "20"]
    flags = ["--direct", "steps=4", "--direct", "batch_size=64", "--direct", "listener_batch=64"]
    assert main([*argv, *flags]) == 0
    assert "saved teams/proto-bert-direct-cat-truck-s0" in capsys.readouterr().out
    saved = teams.load_team("teams/proto-bert-direct-cat-truck-s0", models)
    assert saved.config["direct"]["steps"] == 4
