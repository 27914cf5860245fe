"""The study analysis on hand-made exports with known counts (the paper's Table)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
from scipy import stats

from agents import analysis, cli
from agents.config import build
from agents.errors import AnalysisError, ConfigError

# The paper's user-study table: group -> (samples, accuracy); correct = round(n * acc).
PAPER = {
    "BERT": (597, 0.6583),
    "Proto-1": (294, 0.4932),
    "Proto-2": (301, 0.7608),
    "Proto-3": (296, 0.7027),
    "Proto-4": (300, 0.7900),
    "Proto-5": (305, 0.7410),
}


def write_export(path: Path, groups: dict[str, tuple[int, float]], outliers: int = 0) -> None:
    """A responses.csv with the given counts; workers (one run each) cycle through 30 ids per
    group."""
    columns = [
        "study_id",
        "participant_id",
        "worker_id",
        "group",
        "trial_index",
        "correct",
        "duration_ms",
        "attention_check",
    ]
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for name, (n, acc) in groups.items():
            correct = round(n * acc)
            for i in range(n):
                duration = 4000 + (i % 7) * 100
                worker = f"{name}-w{i % 30}"
                writer.writerow([1, worker, worker, name, i, int(i < correct), duration, 0])
        # Attention checks are never scored; outliers are dropped by the 3-SD rule.
        writer.writerow([1, "x", "x", "BERT", 99, 0, 4000, 1])
        for i in range(outliers):
            writer.writerow([1, "slow", "slow", "BERT", 100 + i, 0, 10_000_000, 0])


def test_paper_chi_square_is_reproduced(tmp_path: Path) -> None:
    export = tmp_path / "responses.csv"
    write_export(export, PAPER)
    result = analysis.analyze(analysis.read_export(export), analysis.AnalysisConfig("BERT"))
    assert result.groups["BERT"].samples == 597
    assert result.groups["BERT"].correct == 393
    assert result.groups["BERT"].unique_workers == 30
    assert result.pooled.n == 2093 and result.pooled.dof == 1
    assert result.pooled.chi2 == pytest.approx(3.21, abs=0.005)
    assert result.pooled.p == pytest.approx(0.073, abs=0.0005)
    # Without Proto-1: chi2(1, N=1799) = 16.15, p < .0001.
    cfg = analysis.AnalysisConfig("BERT", exclude=("Proto-1",))
    without = analysis.analyze(analysis.read_export(export), cfg)
    assert without.pooled.n == 1799
    assert without.pooled.chi2 == pytest.approx(16.15, abs=0.005)
    assert without.pooled.p < 1e-4


def test_time_filter_drops_outliers_and_can_be_switched_off(tmp_path: Path) -> None:
    export = tmp_path / "responses.csv"
    write_export(export, {"BERT": (100, 0.6), "Proto": (100, 0.8)}, outliers=2)
    responses = analysis.read_export(export)
    on = analysis.analyze(responses, analysis.AnalysisConfig("BERT"))
    off = analysis.analyze(responses, analysis.AnalysisConfig("BERT", sd_filter=None))
    assert on.dropped_by_time == 2 and on.groups["BERT"].samples == 100
    assert off.dropped_by_time == 0 and off.groups["BERT"].samples == 102


def test_a_table_of_conditions_is_tested_as_scipy_does() -> None:
    counts = [(393, 597), (1045, 1496), (40, 100)]  # (correct, n) per group
    table = [[c, n - c] for c, n in counts]
    expected = stats.chi2_contingency(table, correction=False)
    three = analysis.chi_square_table(counts)
    assert (three.chi2, three.p, three.dof, three.n) == (
        pytest.approx(expected.statistic),
        pytest.approx(expected.pvalue),
        2,
        2193,
    )
    assert analysis.chi_square_table(counts[:2]).chi2 == pytest.approx(3.21, abs=0.005)
    assert math.isnan(analysis.chi_square_table([(5, 5), (7, 7)]).chi2)  # nobody was wrong


def test_accuracy_interval_and_binomial_test() -> None:
    low, high = analysis.wilson(70, 100)
    assert low < 0.7 < high and high - low == pytest.approx(0.18, abs=0.01)
    stats = analysis.group_stats(
        [analysis.Response("g", f"w{i}", i < 70, 1.0) for i in range(100)], 0.5
    )
    assert stats.accuracy == 0.7 and stats.binom_p < 0.001


def test_cli_json_shape(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    export = tmp_path / "responses.csv"
    write_export(export, PAPER)
    assert cli.main(["analyze", str(export), "--baseline", "BERT", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"groups", "pooled", "per_group"}
    assert out["groups"]["Proto-2"]["samples"] == 301
    assert set(out["pooled"]) >= {"chi2", "p", "dof", "n"}
    assert set(out["per_group"]["Proto-1"]) >= {"chi2", "p", "n"}
    assert cli.main(["analyze", str(export), "--baseline", "BERT", "--exclude", "Proto-1"]) == 0
    text = capsys.readouterr().out
    assert "chi2(1, N=1799) = 16.15" in text


def test_cli_errors_are_one_sentence(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    export = tmp_path / "responses.csv"
    write_export(export, PAPER)
    assert cli.main(["analyze", str(export), "--baseline", "Nope"]) == 2
    assert "baseline group 'Nope'" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    assert cli.main(["analyze", str(bad), "--baseline", "BERT"]) == 2
    assert "lacks the column" in capsys.readouterr().err
    assert cli.main(["analyze", str(tmp_path / "missing.csv"), "--baseline", "BERT"]) == 2


def test_attention_checks_are_not_scored_and_can_exclude_workers(tmp_path: Path) -> None:
    export = tmp_path / "responses.csv"
    columns = "group,worker_id,correct,duration_ms,attention_check\n"
    rows = ["A,good,1,1000,1", "A,good,1,1000,0", "A,good,0,1000,0", "A,lazy,0,1000,1"]
    rows += ["A,lazy,1,1000,0", "B,other,1,1000,0", "B,other,0,1000,0"]
    export.write_text(columns + "\n".join(rows) + "\n")
    responses = analysis.read_export(export)
    kept = analysis.analyze(responses, analysis.AnalysisConfig("A", sd_filter=None))
    assert kept.groups["A"].samples == 3 and kept.failed_checks == 1
    cfg = analysis.AnalysisConfig("A", sd_filter=None, drop_failed_checks=True)
    dropped = analysis.analyze(responses, cfg)
    assert dropped.groups["A"].samples == 2 and dropped.dropped_by_checks == 1
    assert dropped.groups["A"].unique_workers == 1


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"baseline": "BERT", "exclude": ("BERT",)}, "cannot also be excluded"),
        ({"sd_filter": 0.0}, "sd_filter: input should be greater than 0"),
        ({"chance": 1.0}, "chance: input should be less than 1"),
    ],
)
def test_contradictory_or_out_of_range_settings_are_refused(values: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        build(analysis.AnalysisConfig, **values)


def test_cli_time_filter_flags(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    export = tmp_path / "responses.csv"
    write_export(export, {"BERT": (50, 0.6), "Proto": (50, 0.7)}, outliers=2)
    base = ["analyze", str(export), "--baseline", "BERT", "--json"]
    counts = {}
    for flags in ([], ["--sd", "100"], ["--no-time-filter"]):
        assert cli.main([*base, *flags]) == 0
        out = json.loads(capsys.readouterr().out)
        counts[tuple(flags)] = (out["dropped_by_time"], out["kept"])
    assert counts[()] == (2, 100)
    assert counts[("--sd", "100")] == counts[("--no-time-filter",)] == (0, 102)
    with pytest.raises(SystemExit):  # argparse: the two flags contradict
        cli.main([*base, "--sd", "2", "--no-time-filter"])


def test_cli_without_a_baseline_tests_each_group_against_chance(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    export = tmp_path / "responses.csv"
    write_export(export, PAPER)
    assert cli.main(["analyze", str(export), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["pooled"] is None and out["groups"]["BERT"]["samples"] == 597


def test_unreadable_exports_are_user_errors(tmp_path: Path) -> None:
    with pytest.raises(AnalysisError, match="is a folder"):
        analysis.read_export(tmp_path)
    binary = tmp_path / "binary.csv"
    binary.write_bytes(b"group,worker_id\n\xff\xfe\x00")
    with pytest.raises(AnalysisError, match="not a UTF-8 CSV"):
        analysis.read_export(binary)
