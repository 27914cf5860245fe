"""The game studies' rounds analysis on hand-made rounds.csv files with known counts:
accuracy cells, chi-square tests (checked against scipy), learning slopes (checked against
scikit-learn and the Wald interval computed by hand), degenerate data and the CLI."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from scipy import stats
from sklearn.linear_model import LogisticRegression

from agents import analysis, cli
from agents import game_analysis as ga
from agents.config import build
from agents.errors import AnalysisError, ConfigError
from agents.stats import exclusion

COLUMNS = (
    "study_id",
    "participant_id",
    "worker_id",
    "group",
    "round",
    "role",
    "held_out",
    "candidates",
    "correct",
    "duration_ms",
)
Rule = Callable[[int, int], bool]
"""Whether participant i is right in round r (from 1)."""


def rising(people: int, rounds: int) -> Rule:
    """Round r: the first round(people * (0.2 + 0.6 (r - 1) / (rounds - 1))) are right."""
    return lambda i, r: i < round(people * (0.2 + 0.6 * (r - 1) / (rounds - 1)))


def flat(i: int, r: int) -> bool:
    """Exactly half right in every round (people even)."""
    return (i + r) % 2 == 0


def write_rounds(
    path: Path,
    groups: dict[str, Rule],
    people: int = 20,
    rounds: int = 20,
    role: Callable[[int, int], str] = lambda i, r: "speaker",
    pictures: int = 2,
) -> Path:
    """A rounds.csv: ``people`` participants per group, ``rounds`` rounds each; the target
    of every odd round is held out; listener rounds take 3 s, speaker rounds 12 s."""
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(COLUMNS)
        for g, (name, right) in enumerate(groups.items()):
            for i in range(people):
                worker = f"{name}-{i}"
                for r in range(1, rounds + 1):
                    who = role(i, r)
                    writer.writerow(
                        [
                            1,
                            g * people + i,
                            worker,
                            name,
                            r - 1,
                            who,
                            int(r % 2 == 1),
                            json.dumps([f"img{k}" for k in range(pictures)]),
                            int(right(i, r)),
                            3000 + 10 * (i % 5) if who == "listener" else 12000 + 10 * (i % 5),
                        ]
                    )
    return path


def run(path: Path, **cfg: object) -> ga.RoundsAnalysis:
    _, rows = analysis.read_csv(path)
    return ga.analyze_rounds(ga.parse_rows(rows), build(ga.RoundsConfig, **cfg))


def test_accuracy_cells_count_condition_role_targets_and_blocks(tmp_path: Path) -> None:
    path = write_rounds(tmp_path / "rounds.csv", {"up": rising(20, 20), "flat": flat})
    result = run(path)
    assert (result.rounds, result.workers, result.pictures, result.chance) == (800, 40, 2, 0.5)
    assert result.blocks() == [1, 2, 3, 4] and result.block_label(2) == "6-10"
    rule = rising(20, 20)
    for block in (1, 2, 3, 4):
        numbers = range(5 * block - 4, 5 * block + 1)
        right = sum(rule(i, r) for i in range(20) for r in numbers)
        cell = result.cell("up", "speaker", "all", block)
        assert cell is not None and (cell.correct, cell.samples) == (right, 100)
        assert (cell.ci_low, cell.ci_high) == analysis.wilson(right, 100)
        assert cell.binom_p == pytest.approx(stats.binomtest(right, 100, 0.5).pvalue)
        held = [r for r in numbers if r % 2 == 1]
        held_cell = result.cell("up", "speaker", "held-out", block)
        assert held_cell is not None and held_cell.samples == 20 * len(held)
        assert held_cell.correct == sum(rule(i, r) for i in range(20) for r in held)
    flat_all = result.cell("flat", "speaker")
    assert flat_all is not None and flat_all.accuracy == 0.5 and flat_all.unique_workers == 20
    assert result.cell("flat", "listener") is None and result.roles("up") == ["speaker"]


def test_the_last_block_ends_at_the_last_round(tmp_path: Path) -> None:
    path = write_rounds(tmp_path / "rounds.csv", {"flat": flat}, people=4, rounds=8)
    result = run(path, block_rounds=3)
    assert [result.block_label(b) for b in result.blocks()] == ["1-3", "4-6", "7-8"]
    last = result.cell("flat", "speaker", "all", 3)
    assert last is not None and last.samples == 8


def test_chi_square_between_conditions_per_role_matches_scipy(tmp_path: Path) -> None:
    def alternating(i: int, r: int) -> str:
        return "speaker" if i % 2 == 0 else "listener"

    groups = {"a": rising(20, 20), "b": flat, "c": lambda i, r: r % 4 == 0}
    path = write_rounds(tmp_path / "rounds.csv", groups, role=alternating)
    result, compared = run(path), run(path, baseline="b")
    for role in ga.ROLES:
        counts = [
            (cell.correct, cell.samples)
            for cell in (result.cell(g, role) for g in ("a", "b", "c"))
            if cell is not None
        ]
        table = np.array([[c, n - c] for c, n in counts])
        expected = stats.chi2_contingency(table, correction=False)
        test = result.tests[role]
        assert test.conditions is not None and test.conditions.dof == 2
        assert test.conditions.chi2 == pytest.approx(expected.statistic)
        assert test.conditions.p == pytest.approx(expected.pvalue)
        assert test.pooled is None and not test.per_group
        # With a baseline: the paper's tests, the baseline against the pooled others and each.
        test = compared.tests[role]
        assert test.conditions is None
        assert test.per_group is not None and set(test.per_group) == {"a", "c"}
        pair = stats.chi2_contingency(table[[1, 0]], correction=False)
        assert test.per_group["a"].chi2 == pytest.approx(pair.statistic)
        pooled = stats.chi2_contingency(np.array([table[1], table[0] + table[2]]), correction=False)
        assert test.pooled is not None and test.pooled.chi2 == pytest.approx(pooled.statistic)


def wald_by_hand(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """The maximum-likelihood slope (scikit-learn, no penalty) and its Wald 95% interval
    from the inverse Fisher information."""
    model = LogisticRegression(C=np.inf, tol=1e-10, max_iter=10_000).fit(x[:, None], y)
    design = np.column_stack([np.ones_like(x), x])
    p = model.predict_proba(x[:, None])[:, 1]
    covariance = np.linalg.inv(design.T @ (design * (p * (1 - p))[:, None]))
    slope, se = float(model.coef_[0, 0]), math.sqrt(covariance[1, 1])
    return slope, slope - 1.959963984540054 * se, slope + 1.959963984540054 * se


def test_a_rising_condition_learns_and_a_flat_one_does_not(tmp_path: Path) -> None:
    path = write_rounds(tmp_path / "rounds.csv", {"up": rising(20, 20), "flat": flat})
    fits = {fit.condition: fit for fit in run(path).learning}
    assert set(fits) == {"up", "flat"} and fits["up"].role == "speaker"
    up, still = fits["up"], fits["flat"]
    assert up.slope is not None and up.ci_low is not None and up.p is not None
    assert up.slope > 0 and up.ci_low > 0 and up.p < 1e-6
    assert up.first_accuracy is not None and up.last_accuracy is not None
    assert up.first_accuracy < 0.3 < 0.7 < up.last_accuracy
    rule = rising(20, 20)
    x = np.array([r for i in range(20) for r in range(1, 21)], dtype=float)
    y = np.array([rule(i, r) for i in range(20) for r in range(1, 21)], dtype=float)
    slope, low, high = wald_by_hand(x, y)
    assert (up.slope, up.ci_low, up.ci_high) == pytest.approx((slope, low, high), rel=1e-4)
    assert up.p == pytest.approx(2 * stats.norm.sf(slope / ((high - low) / 2 / 1.96)), rel=1e-2)
    assert still.slope == pytest.approx(0.0, abs=1e-9)
    assert still.ci_low is not None and still.ci_high is not None
    assert still.ci_low < 0 < still.ci_high and still.p == pytest.approx(1.0)


def test_a_condition_playing_both_roles_is_fitted_over_both_and_each(tmp_path: Path) -> None:
    def blocks(i: int, r: int) -> str:
        return "speaker" if ((r - 1) // 5 + i) % 2 == 0 else "listener"

    path = write_rounds(tmp_path / "rounds.csv", {"up": rising(20, 20)}, role=blocks)
    result = run(path)
    assert [(fit.role, fit.samples) for fit in result.learning] == [
        (ga.BOTH, 400),
        ("speaker", 200),
        ("listener", 200),
    ]
    assert all(fit.slope is not None and fit.slope > 0 for fit in result.learning)
    assert result.tests["speaker"].note == "only up played this role: nothing to compare"


@pytest.mark.parametrize(
    ("groups", "people", "rounds", "note"),
    [
        ({"all-right": lambda i, r: True}, 4, 6, "all 24 rounds were right"),
        ({"all-wrong": lambda i, r: False}, 4, 6, "all 24 rounds were wrong"),
        ({"one-round": flat}, 4, 1, "all 4 round(s) are round 1: a slope needs two"),
        (
            {"late": lambda i, r: r > 3},
            4,
            6,
            "no wrong answer came after round 3 and no right one before round 4",
        ),
        (
            {"early": lambda i, r: r <= 2},
            4,
            6,
            "no right answer came after round 2 and no wrong one before round 3",
        ),
        (
            {"touch": lambda i, r: r > 1 or i == 0},
            4,
            6,
            "after round 1 and no right one before round 1",
        ),
    ],
)
def test_degenerate_data_gets_a_sentence_not_a_slope(
    tmp_path: Path, groups: dict[str, Rule], people: int, rounds: int, note: str
) -> None:
    path = write_rounds(tmp_path / "rounds.csv", groups, people=people, rounds=rounds)
    result = run(path)
    (fit,) = result.learning
    assert fit.slope is None and fit.ci_low is None and fit.note and note in fit.note
    assert "nothing to compare" in str(result.tests["speaker"].note)
    assert json.dumps(result.to_json(), allow_nan=False)  # valid JSON: no NaN
    assert note in ga.format_report(result, ga.RoundsConfig())


def test_two_conditions_that_are_always_right_get_no_chi_square(tmp_path: Path) -> None:
    groups: dict[str, Rule] = {"a": lambda i, r: True, "b": lambda i, r: True}
    result = run(write_rounds(tmp_path / "rounds.csv", groups, people=2, rounds=3))
    test = result.tests["speaker"]
    assert test.conditions is None and test.note == "every round of this role was right: no test"


def test_the_time_filter_works_within_each_role(tmp_path: Path) -> None:
    def halves(i: int, r: int) -> str:
        return "speaker" if i < 10 else "listener"

    path = write_rounds(tmp_path / "rounds.csv", {"flat": flat}, role=halves)
    with path.open("a", newline="") as handle:  # two listener rounds that took 20 s
        for r in (20, 21):
            handle.write(f'1,99,slow,flat,{r},listener,0,"[1, 2]",1,20000\n')
    on, off = run(path), run(path, sd_filter=None)
    assert on.dropped_by_time == 2 and on.rounds == 400
    assert off.dropped_by_time == 0 and off.rounds == 402
    # One filter over both roles would drop nothing: 12-s speaker rounds widen the SD.
    both = exclusion.time_filter(ga.parse_rows(analysis.read_csv(path)[1]), 3.0)
    assert len(both) == 402


def test_exclusions_and_the_baseline_are_checked(tmp_path: Path) -> None:
    path = write_rounds(tmp_path / "rounds.csv", {"a": flat, "b": flat}, people=2, rounds=3)
    assert run(path, exclude=("b",)).conditions() == ["a"]
    with pytest.raises(AnalysisError, match=r"unknown group\(s\) \['c'\]"):
        run(path, exclude=("c",))
    with pytest.raises(AnalysisError, match="baseline group 'c' has no rounds"):
        run(path, baseline="c")
    with pytest.raises(ConfigError, match="cannot also be excluded"):
        run(path, baseline="a", exclude=("a",))
    with pytest.raises(ConfigError, match="block_rounds"):
        run(path, block_rounds=0)
    with pytest.raises(AnalysisError, match="no rounds are left"):
        run(path, exclude=("a", "b"))


def test_two_studies_in_one_file_are_refused(tmp_path: Path) -> None:
    path = write_rounds(tmp_path / "rounds.csv", {"a": flat}, people=2, rounds=2)
    with path.open("a") as handle:
        handle.write('1,9,x,a,0,speaker,0,"[1, 2, 3]",1,1000\n')
    with pytest.raises(AnalysisError, match="show 2 or 3 pictures"):
        run(path)


@pytest.mark.parametrize(
    ("line", "error"),
    [
        ('1,1,w,a,0,pilot,0,"[1, 2]",1,1000', "role must be speaker or listener, got 'pilot'"),
        ('1,1,w,a,first,speaker,0,"[1, 2]",1,1000', "round must be a whole number"),
        ("1,1,w,a,0,speaker,0,not-json,1,1000", "candidates a JSON list"),
        ('1,1,w,a,0,speaker,0,"[1, 2]",maybe,1000', "line 2: correct must be 1/0"),
        ('1,1,w,a,0,speaker,0,"[1]",1,1000', "2 pictures or more"),
        ("1,1,w,a,0,speaker", "round must be a whole number"),  # a cut-off line
    ],
)
def test_bad_rows_are_one_sentence(tmp_path: Path, line: str, error: str) -> None:
    path = tmp_path / "rounds.csv"
    path.write_text(",".join(COLUMNS) + "\n" + line + "\n")
    with pytest.raises(AnalysisError, match=error.replace("(", r"\(").replace("[", r"\[")):
        run(path)


# --- the command line ------------------------------------------------------------------------


def test_cli_reports_a_rounds_export(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write_rounds(tmp_path / "rounds.csv", {"up": rising(20, 20), "flat": flat})
    assert cli.main(["analyze", str(path)]) == 0
    report = capsys.readouterr().out
    assert "800 rounds of 40 participant(s); 2 pictures per round, chance 50%" in report
    assert "by condition, role and block of 5 rounds" in report
    test = run(path).tests["speaker"].conditions  # checked against scipy above
    assert (
        test is not None and f"speaker: all conditions: chi2(1, N=800) = {test.chi2:.2f}" in report
    )
    up = next(line for line in report.splitlines() if line.startswith("up ") and "slope" in line)
    assert "slope +" in up and "fitted accuracy" in up
    assert cli.main(["analyze", str(path), "--json", "--block-rounds", "10"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["kind"] == "rounds" and out["block_rounds"] == 10 and out["rounds"] == 800
    blocks = {c["block"] for c in out["accuracy"] if c["condition"] == "up"}
    assert blocks == {None, 1, 2}
    assert {fit["condition"] for fit in out["learning"]} == {"up", "flat"}
    assert out["tests"]["speaker"]["conditions"]["n"] == 800


def test_cli_refuses_bad_rounds_files_and_flags_of_the_other_export(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lacking = tmp_path / "lacking.csv"
    lacking.write_text("group,round,role\na,0,speaker\n")
    assert cli.main(["analyze", str(lacking)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("protocomm: error: the rounds export lacks the column(s) worker_id")
    path = write_rounds(tmp_path / "rounds.csv", {"a": flat}, people=2, rounds=2)
    assert cli.main(["analyze", str(path), "--chance", "0.3"]) == 2
    assert "--chance does not apply to a rounds.csv export" in capsys.readouterr().err
    assert cli.main(["analyze", str(path), "--drop-failed-checks"]) == 2
    assert "no attention checks" in capsys.readouterr().err
    assert cli.main(["analyze", str(path), "--baseline", "z"]) == 2
    assert "baseline group 'z' has no rounds" in capsys.readouterr().err
    responses = tmp_path / "responses.csv"
    responses.write_text("group,worker_id,correct,duration_ms\nA,w,1,1000\n")
    assert cli.main(["analyze", str(responses), "--block-rounds", "4"]) == 2
    assert "--block-rounds does not apply to a responses.csv export" in capsys.readouterr().err
    assert cli.main(["analyze", str(responses), "--json"]) == 0  # still a responses analysis
    assert json.loads(capsys.readouterr().out)["groups"]["A"]["samples"] == 1


def test_paired_rounds_are_compared_with_agent_rounds_by_partner(tmp_path: Path) -> None:
    """A people group's rounds are one condition (human-human), its fallback and takeover
    rounds conditions of their own; a round two people played (two rows, one per role)
    counts once in each role and once in the fit over both roles."""
    path = tmp_path / "rounds.csv"
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow((*COLUMNS, "partner_source", "pair_id"))
        pictures = json.dumps(["a", "b"])
        for r in range(1, 9):  # pair 7: seat 0 speaks in rounds 1-4, listens in 5-8
            right = int(r % 3 != 0)
            speaker, listener = (0, 1) if r <= 4 else (1, 0)
            for seat, role in ((speaker, "speaker"), (listener, "listener")):
                row = (1, seat, f"p{seat}", "people", r - 1, role, 0, pictures, right, 4000)
                writer.writerow((*row, "human", 7))
        for i in range(6):  # agent rounds: an old export's empty partner_source, and fallbacks
            writer.writerow(
                (1, 10 + i, f"a{i}", "agent", 0, "speaker", 0, pictures, i % 2, 9000, "", "")
            )
            writer.writerow(
                (1, 20 + i, f"f{i}", "people", 0, "speaker", 0, pictures, 1, 9000, "fallback", "")
            )
    result = run(path, sd_filter=None)
    assert result.conditions() == ["agent", "people", "people · fallback"]
    assert result.partners == {"agent": "agent", "people": "human", "people · fallback": "fallback"}
    speaking = result.cell("people", "speaker")
    assert speaking is not None and speaking.samples == 8 and speaking.unique_workers == 2
    assert result.tests["speaker"].conditions is not None
    assert result.tests["speaker"].conditions.dof == 2  # agent vs people vs people · fallback
    both = next(f for f in result.learning if (f.condition, f.role) == ("people", ga.BOTH))
    assert both.samples == 8  # each of the pair's 8 rounds once, not its 16 rows
    report = ga.format_report(result, build(ga.RoundsConfig, sd_filter=None))
    assert "people: human" in report and "people · fallback: fallback" in report
    with path.open("a", newline="") as handle:
        csv.writer(handle).writerow(
            (1, 99, "x", "agent", 0, "speaker", 0, pictures, 1, 9000, "robot", "")
        )
    with pytest.raises(AnalysisError, match="partner_source must be one of"):
        run(path)


def test_rounds_whose_target_images_recur_are_compared_by_image_too(tmp_path: Path) -> None:
    """rounds.csv's target_image: where the same pictures recur across participants, the
    comparison with the baseline also clusters by image (agents.stats.clustered)."""
    path = write_rounds(tmp_path / "rounds.csv", {"up": rising(20, 20), "flat": flat})
    _, rows = analysis.read_csv(path)
    for row in rows:
        row["target_image"] = f"test-{int(row['round']) % 5:05d}"  # 5 pictures, everyone's
    played = ga.parse_rows(rows)
    assert {r.image for r in played} == {f"test-{k:05d}" for k in range(5)}
    result = ga.analyze_rounds(played, build(ga.RoundsConfig, baseline="flat"))
    compared = (result.tests["speaker"].per_group_clustered or {})["up"]
    assert compared.by_image is not None and compared.by_image.images == 5
    assert "clustered by participant and image (5 images recur)" in ga.format_report(
        result, build(ga.RoundsConfig, baseline="flat")
    )
    # Without the column (older exports) there is no test by image.
    without = ga.analyze_rounds(
        ga.parse_rows(analysis.read_csv(path)[1]), build(ga.RoundsConfig, baseline="flat")
    )
    assert (without.tests["speaker"].per_group_clustered or {})["up"].by_image is None
