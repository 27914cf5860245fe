"""Sweeps and the `protocomm train` / `protocomm sweep` commands, on synthetic features."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import typing
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import pytest
import torch

from agents import config, direct, registry, runner, sweep
from agents import team as teams
from agents.cli import main
from agents.envs.reference import all_holdouts
from agents.errors import ConfigError

REPO_MODELS = Path(__file__).resolve().parents[2] / "models"
IN_PROCESS = runner.ExecutorConfig(workers=1)


def make_models(root: Path) -> Path:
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
    registry.save("features", "cifar10", arrays, {}, {}, root, pca_sha256="synthetic")
    shutil.copytree(REPO_MODELS / "language", root / "language")
    return root


@pytest.fixture
def models(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A fresh models directory, the default one for the test."""
    root = make_models(tmp_path / "models")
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
    assert set(typing.get_args(sweep.KindName)) == set(sweep.KINDS)
    keys = [job.key for job in sweep.jobs(sweep.SweepConfig(kind="ablation"))]
    assert len(set(keys)) == len(keys)
    groups = {job.group for job in sweep.jobs(sweep.SweepConfig(kind="ablation"))}
    assert groups == set(sweep.PAPER["ablation"])


def test_sweep_keys_are_the_committed_results_keys() -> None:
    """Keys never change: the committed CSVs resume."""
    results = REPO_MODELS.parent / "results"
    for name, cfg in (
        ("zero-shot", sweep.SweepConfig()),
        ("human-study-direct", sweep.SweepConfig(kind="human-study", trainer="direct")),
    ):
        keys = {job.key: job.group for job in sweep.jobs(cfg)}
        rows = runner.read_rows(results / f"{name}.csv")
        assert rows and {row["key"]: row["group"] for row in rows}.items() <= keys.items()


def test_bad_sweeps_are_refused() -> None:
    for values, message in (
        ({"kind": "everything"}, "kind: input should be 'zero-shot'"),
        ({"holdouts": 25}, "holdouts: input should be less than or equal to 24"),
        ({"methods": ("proto-nope",)}, "methods.0: input should be"),
        ({"trainer": "direct", "episodes": 10}, "episodes apply to MADDPG"),
        ({"direct": direct.DirectConfig()}, "direct settings need the direct trainer"),
    ):
        with pytest.raises(ConfigError, match=message):
            config.build(sweep.SweepConfig, **values)


def test_summary_is_mean_and_standard_error_in_percent() -> None:
    mean, se = sweep.summarize([0.5, 0.7]) or (0.0, 0.0)
    assert mean == pytest.approx(60.0) and se == pytest.approx(10.0)
    assert sweep.summarize([]) is None


def test_a_sweep_writes_rows_resumes_and_prints_the_papers_table(
    models: Path, tmp_path: Path
) -> None:
    cfg = sweep.SweepConfig(holdouts=1, seeds=1, episodes=100, trials=20)
    out = tmp_path / "zero-shot.csv"
    captions = Path(__file__).resolve().parent.parent / "data" / "captions.csv"
    rows = sweep.run(cfg, out, models, captions, IN_PROCESS)
    assert [r["method"] for r in rows] == ["cont-bert", "proto-bert", "proto-hand", "onehot"]
    assert rows[1]["caption_in"] != "" and rows[3]["caption_in"] == ""
    assert (rows[0]["animal"], rows[0]["vehicle"]) == all_holdouts()[0]

    def trained_again(row: Mapping[str, Any]) -> str:
        raise AssertionError(f"{row['key']} trained again")

    again = sweep.run(cfg, out, models, captions, IN_PROCESS, describe=trained_again)
    assert len(again) == 4  # nothing left to train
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
    assert (
        "listener_grounding: input should be greater than or equal to 0" in capsys.readouterr().err
    )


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
        holdouts=1, seeds=1, trials=20, methods=("proto-bert",), trainer="direct", direct=quick
    )
    out = tmp_path / "direct.csv"
    rows = sweep.run(cfg, out, models, executor=IN_PROCESS)
    assert [(r["trainer"], r["method"]) for r in rows] == [("direct", "proto-bert")]
    assert rows[0]["key"].startswith("proto-bert-direct-bird-airplane-s0-")
    written = json.loads(out.with_suffix(".config.json").read_text())["settings"]
    assert written["trainer"] == "direct" and written["direct"]["steps"] == 5
    # Other direct settings would mix two kinds of team; a wider scope extends the CSV.
    with pytest.raises(ConfigError, match="other direct "):
        sweep.run(replace(cfg, direct=replace(quick, steps=6)), out, models, executor=IN_PROCESS)
    wider = replace(cfg, methods=("proto-bert", "onehot"))
    assert len(sweep.run(wider, out, models, executor=IN_PROCESS)) == 2


def test_a_sweep_refuses_a_csv_with_other_columns(models: Path, tmp_path: Path) -> None:
    out = tmp_path / "old.csv"
    out.write_text("key,group,label_in\nx,y,0.5\n")
    with pytest.raises(ConfigError, match="other columns"):
        sweep.run(sweep.SweepConfig(holdouts=1, seeds=1), out, models)
    assert out.read_text() == "key,group,label_in\nx,y,0.5\n"


def test_a_sweep_records_its_features_and_refuses_to_mix_them(models: Path, tmp_path: Path) -> None:
    cfg = sweep.SweepConfig(kind="human-study", seeds=1, episodes=50, trials=20)
    out = tmp_path / "human.csv"
    sweep.run(cfg, out, models, executor=IN_PROCESS)
    config_file = out.with_suffix(".config.json")
    written = json.loads(config_file.read_text())["settings"]
    assert written["features_sha256"] == registry.find("features/cifar10", models).sha256
    before = out.read_text()
    config_file.write_text(json.dumps({"settings": {**written, "features_sha256": "0" * 64}}))
    with pytest.raises(ConfigError, match="other features_sha256 "):
        sweep.run(replace(cfg, seeds=2), out, models, executor=IN_PROCESS)
    assert out.read_text() == before


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--trainer", "direct", "--episodes", "100"], "--direct steps=N"),
        (["--trainer", "direct", "--direct", "steps=x"], "steps: input should be a valid integer"),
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


# --- the same rows on Ray ------------------------------------------------------------------

TIMING = ("train_s", "eval_s")
SMALL = sweep.SweepConfig(
    holdouts=1, seeds=1, episodes=200, trials=50, methods=("proto-bert", "onehot"), save_teams=True
)
"""Two cheap zero-shot teams, both saved (seed 0)."""


def without_timing(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    """The rows by key, less their timing columns (rows land in the order teams finish)."""
    ordered = sorted(rows, key=lambda row: row["key"])
    return [{k: v for k, v in row.items() if k not in TIMING} for row in ordered]


@pytest.fixture(scope="module")
def local_rows(tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, str]]:
    """SMALL on the default kind of executor (in this process)."""
    root = tmp_path_factory.mktemp("local")
    models = make_models(root / "models")
    return sweep.run(SMALL, root / "zero-shot.csv", models, executor=IN_PROCESS)


@contextmanager
def deadline(seconds: int) -> Iterator[None]:
    """Fail the test (rather than hang the suite) when its block runs past ``seconds``."""

    def expire(signum: int, frame: FrameType | None) -> None:
        raise TimeoutError(f"still running after {seconds} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def test_ray_gives_the_same_rows_and_the_driver_saves_the_teams(
    models: Path, tmp_path: Path, local_rows: list[dict[str, str]]
) -> None:
    ray = pytest.importorskip("ray")
    with deadline(180):
        ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
        try:
            ray_executor = runner.ExecutorConfig(executor="ray")
            rows = sweep.run(SMALL, tmp_path / "zero-shot.csv", models, executor=ray_executor)
        finally:
            ray.shutdown()
    assert len(rows) == 2 and without_timing(rows) == without_timing(local_rows)
    saved = teams.load_team("teams/onehot-bird-airplane-s0", models)  # written by the driver
    assert saved.metrics["label_in"] == float(rows[1]["label_in"])


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
        return port


@contextmanager
def ray_head() -> Iterator[str]:
    """`ray start --head --num-cpus 2` as a subprocess; yields its address.

    ``--block`` ties the head's processes to this one, so stopping it stops this cluster
    alone (``ray stop`` would stop every Ray cluster of the machine's user), and its own
    ``--temp-dir`` keeps other sessions' ``address="auto"`` from finding it.
    """
    port = free_port()
    temp = Path(tempfile.mkdtemp(prefix="ray-"))  # short: Ray's socket paths must fit 107 bytes
    log = temp / "head.log"
    ray_cli = Path(sys.executable).with_name("ray")
    command = [
        str(ray_cli), "start", "--head", "--block", "--num-cpus", "2", "--port", str(port),
        "--dashboard-agent-listen-port", str(free_port()), "--include-dashboard", "false",
        "--temp-dir", str(temp),
    ]  # fmt: skip
    environment = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
    with log.open("w") as output:
        head = subprocess.Popen(command, stdout=output, stderr=subprocess.STDOUT, env=environment)
    try:
        while "block forever" not in log.read_text():
            assert head.poll() is None, f"ray start failed: {log.read_text()}"
            time.sleep(0.5)
        yield f"127.0.0.1:{port}"
    finally:
        head.terminate()
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            head.kill()
            head.wait()
        shutil.rmtree(temp, ignore_errors=True)


def test_cli_sweeps_on_a_ray_cluster_it_joins(
    models: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    local_rows: list[dict[str, str]],
) -> None:
    """`protocomm sweep zero-shot --executor ray --address auto`, as on a real cluster."""
    pytest.importorskip("ray")
    from app.cli import main as protocomm

    out = tmp_path / "zero-shot.csv"
    argv = ["sweep", "zero-shot", "--holdouts", "1", "--seeds", "1", "--episodes", "200"]
    argv += ["--trials", "50", "--methods", "proto-bert,onehot", "--save-teams", "--out", str(out)]
    with deadline(240), ray_head() as address:
        monkeypatch.setenv("RAY_ADDRESS", address)  # what "auto" finds first
        assert protocomm([*argv, "--executor", "ray", "--address", "auto"]) == 0
    assert without_timing(runner.read_rows(out)) == without_timing(local_rows)
    assert teams.load_team("teams/proto-bert-bird-airplane-s0", models).sha256
