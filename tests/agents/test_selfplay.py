"""Self-play sweeps: settings, teams, checkpoints, resumable CSV, tables, figures, CLI."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest
import torch
from pydantic import ValidationError

from agents import cli, comm, config, maddpg, runner
from agents.envs import particle
from agents.errors import ConfigError, DataError
from agents.selfplay import figures, oracle, rows, sweep, tables, training

TINY_TRAINING = training.TrainingConfig(eval_episodes=8, episode_scale=0.006, batch_size=64)
TINY = sweep.SweepConfig(rows=("9p-c9",), seeds=1, training=TINY_TRAINING)
IN_PROCESS = runner.ExecutorConfig(workers=1)


def test_rows_carry_the_papers_settings() -> None:
    by_key = rows.ROWS_BY_KEY
    assert [(r.world.world, r.world.sigma, r.world.c, r.z, r.episodes) for r in rows.ROWS] == [
        ("triangle", 0.9, 9, 3, 10_000),
        ("triangle", 0.9, 9, 3, 10_000),
        ("nine-points", 0.0, 3, 9, 5_000),
        ("nine-points", 0.0, 9, 9, 5_000),
        ("nine-points", 0.5, 9, 9, 5_000),
        ("uniform", 0.0, 3, 5, 5_000),
    ]
    assert by_key["tri-skew"].world.prior == (0.49, 0.49, 0.02)
    assert by_key["tri-unif"].paper == {"proto": (-124, 12), "one-hot": (-201, 10)}
    assert by_key["uniform"].paper["cont"] == (-97.8, 3.8)
    assert by_key["9p-c3"].best_checkpoint_every == {"one-hot": 1000}
    assert by_key["uniform"].episodes_per_update == 1
    assert by_key["tri-unif"].episodes_per_update == 2
    assert by_key["uniform"].world_for("one-hot").c == 5  # one channel dim per token
    assert by_key["tri-unif"].world_for("one-hot").c == 9  # 9 one-hot tokens vs 3 prototypes
    assert by_key["9p-c3"].world_for("one-hot").c == 3  # too few tokens for 9 landmarks


@pytest.mark.parametrize("row", rows.ROWS, ids=lambda r: r.key)
def test_teams_fit_their_worlds(row: rows.Row) -> None:
    for method in row.paper:
        env = particle.make_world(row.world_for(method))
        actors = training.make_team(env, method, row.z, torch.Generator().manual_seed(0))
        maddpg.check_agents(env, actors)
        speakers = [a.head for a in actors if a.head is not None]
        expected = {"proto": comm.PrototypeHead, "one-hot": comm.OneHotHead}
        assert all(isinstance(h, expected.get(method, comm.ContinuousHead)) for h in speakers)
        if method == "proto":
            assert all(h.in_dim == row.z for h in speakers)


def test_a_tiny_team_trains_and_scores() -> None:
    row = rows.ROWS_BY_KEY["9p-c9"]
    actors, score = training.train_team(row, "proto", 0, TINY_TRAINING)
    assert score.episodes == 30 and score.row == "9p-c9" and score.method == "proto"
    assert math.isfinite(score.reward) and score.reward < 0
    _, twin = training.train_team(row, "proto", 0, TINY_TRAINING)
    assert twin.reward == score.reward  # a seed fixes the team
    env = particle.make_world(row.world, channel_noise=False)
    again = training.evaluate(env, actors, 8, 0 + training.EVAL_SEED_OFFSET)
    assert again == pytest.approx(score.reward)  # evaluation is deterministic


def test_maddpg_pytorchs_exploration_and_input_norm_are_options() -> None:
    """Issue 20: the recipe takes the other agents' current actions and Gaussian noise of
    std 0.1 on raw inputs; maddpg-pytorch's OU exploration and input norms are variants."""
    recipe = training.TrainingConfig()
    assert (recipe.others_actions, recipe.exploration, recipe.norm_in) == (
        "policy",
        "gaussian",
        False,
    )
    assert recipe.exploration_noise == recipe.exploration_noise_final == 0.1
    variant = training.TrainingConfig(
        eval_episodes=8,
        episode_scale=0.006,
        batch_size=64,
        exploration="ou",
        exploration_noise=0.3,
        exploration_noise_final=0.0,
        norm_in=True,
    )
    actors, score = training.train_team(rows.ROWS_BY_KEY["9p-c9"], "proto", 0, variant)
    assert all(a.norm_in is not None and not a.training for a in actors)
    _, plain = training.train_team(rows.ROWS_BY_KEY["9p-c9"], "proto", 0, TINY_TRAINING)
    assert score.reward != plain.reward  # the options change the team


def test_saved_teams_keep_their_input_norm(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A team saved with input norms loads with them and their running statistics, and
    scores the same; a team saved without (before issue 20) loads without."""
    monkeypatch.setenv("PROTOCOMM_MODELS_DIR", str(tmp_path / "models"))
    row = rows.ROWS_BY_KEY["9p-c9"]
    env = particle.make_world(row.world, channel_noise=False)
    for seed, norm_in in ((0, True), (1, False)):
        quick = training.TrainingConfig(
            eval_episodes=8, episode_scale=0.006, batch_size=64, norm_in=norm_in
        )
        actors, score = training.train_team(row, "proto", seed, quick)
        training.save_team(row, actors, score)
        loaded, _ = training.load_team(row, "proto", seed, score.episodes)
        assert all((a.norm_in is not None) == norm_in and not a.training for a in loaded)
        again = training.evaluate(env, loaded, 8, seed + training.EVAL_SEED_OFFSET)
        assert again == pytest.approx(score.reward)


@pytest.mark.slow
def test_input_norms_get_9_points_one_hot_listeners_talking_in_500_episodes() -> None:
    """Issue 20's measured fix, small: after a tenth of the training, seeds 0-3, more
    9-points c = 3 one-hot listeners steer by the message with input norms than without.
    One seed alone is not a test: its trajectory moves with the CPU's float kernels.
    Measured on an Intel Xeon (AVX-512): without norms 0 of 4 talk (-200.4, -210.0, -199.7,
    -200.2), with norms 3 of 4 (-183.8, -143.9, -181.5, -132.2); on an AMD EPYC (AVX2)
    without norms 1 of 4 (-204.8, -202.7, -160.2, -196.9), with norms seeds 0-1 -159.2, -101.6.
    """
    row = rows.ROWS_BY_KEY["9p-c3"]
    floor = oracle.oracle_score(row)

    def returns(norm_in: bool) -> list[float]:
        quick = training.TrainingConfig(episode_scale=0.1, eval_episodes=200, norm_in=norm_in)
        return [training.train_team(row, "one-hot", seed, quick)[1].reward for seed in range(4)]

    plain, normed = returns(norm_in=False), returns(norm_in=True)
    talking = [[tables.channel_use(r, floor) for r in rs].count(1) for rs in (plain, normed)]
    assert talking[1] >= 2 and talking[1] > talking[0], (plain, normed)
    assert sum(normed) > sum(plain) + 4 * 20, (plain, normed)  # 20 better per team on average


def test_best_checkpoint_restores_the_best_weights() -> None:
    row = rows.ROWS_BY_KEY["9p-c3"]
    env = particle.make_world(row.world, channel_noise=False)
    actors = training.make_team(env, "one-hot", row.z, torch.Generator().manual_seed(0))
    keeper = training.BestCheckpoint(actors, env, 1, training.TrainingConfig(eval_episodes=16))
    scores = []
    for step in range(1, 4):
        with torch.no_grad():  # a different policy at every checkpoint
            for p in actors[1].parameters():
                p.add_(torch.randn(p.shape, generator=torch.Generator().manual_seed(step)))
        keeper(step, seed=0)
        scores.append(training.evaluate(env, actors, 16, 2 * training.EVAL_SEED_OFFSET))
    keeper.restore()
    assert training.evaluate(env, actors, 16, 2 * training.EVAL_SEED_OFFSET) == max(scores)


def test_sweep_is_resumable_and_keeps_its_settings(tmp_path: Path) -> None:
    path = tmp_path / "sweep.csv"
    seen: list[str] = []

    def describe(row: Mapping[str, Any]) -> str:
        seen.append(sweep.describe_team(row))
        return seen[-1]

    first = sweep.run_sweep(TINY, path, IN_PROCESS, describe)
    assert sorted(s.method for s in first) == ["one-hot", "proto"] and len(seen) == 2
    assert seen[0].startswith("9p-c9 proto seed 0: -")  # one worker: in job order
    assert path.read_text().splitlines()[0] == ",".join(sweep.CSV_FIELDS)
    assert {r["key"] for r in runner.read_rows(path)} == {
        "9p-c9|proto|s0|e30",
        "9p-c9|one-hot|s0|e30",
    }
    again = sweep.run_sweep(TINY, path, IN_PROCESS, describe)
    assert len(seen) == 2 and again == first  # nothing retrained
    assert sweep.read_scores(path) == first
    faster = config.replace(TINY, training=config.replace(TINY_TRAINING, threads=2))
    assert sweep.run_sweep(faster, path, IN_PROCESS) == first  # threads change speed only
    other = config.replace(TINY, training=config.replace(TINY_TRAINING, eval_episodes=9))
    with pytest.raises(ConfigError, match="eval_episodes"):
        sweep.run_sweep(other, path, IN_PROCESS)


def test_scores_are_read_from_csvs_with_and_without_keys(tmp_path: Path) -> None:
    old = tmp_path / "old.csv"  # results/selfplay.csv predates the key column
    old.write_text("row,method,seed,episodes,reward,wall_s\ntri-unif,proto,0,10000,-203.9,227.8\n")
    assert sweep.read_scores(old) == [
        training.TeamScore("tri-unif", "proto", 0, 10000, -203.9, 227.8)
    ]
    bad = tmp_path / "other.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(DataError, match="not a self-play sweep CSV"):
        sweep.read_scores(bad)


def test_jobs_cover_every_cell_seed_major() -> None:
    jobs = sweep.jobs_for(config.replace(TINY, rows=("tri-unif", "uniform"), seeds=2))
    assert [job.key for job in jobs[:5]] == [
        "tri-unif|proto|s0|e60",
        "tri-unif|one-hot|s0|e60",
        "uniform|cont|s0|e30",
        "uniform|proto|s0|e30",
        "uniform|one-hot|s0|e30",
    ]
    assert len(jobs) == 10 and {job.seed for job in jobs[5:]} == {1}


def test_summarize_gives_median_and_standard_error() -> None:
    scores = [
        training.TeamScore("tri-unif", "proto", seed, 10, reward, 1.0)
        for seed, reward in enumerate([-100.0, -120.0, -110.0, -150.0])
    ]
    cell = tables.summarize(scores)[("tri-unif", "proto")]
    assert cell.median == -115.0 and cell.teams == 4
    assert cell.stderr == pytest.approx(21.602468994692867 / 2)


def test_tables_print_ours_beside_the_paper() -> None:
    cells = {("tri-unif", "proto"): tables.Cell(-50.0, 3.0, 5)}
    text = tables.format_tables(cells, ("tri-unif", "uniform"))
    assert "robustness" in text and "uniform" in text
    assert "-50.0 (3.0) n=5" in text and "-124 (12)" in text and "-97.8 (3.8)" in text
    one = tables.format_tables(
        {("uniform", "cont"): tables.Cell(-90.0, float("nan"), 1)}, ("uniform",)
    )
    assert "-90.0 (-) n=1" in one and "nan" not in one


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"rows": ("tri-unif", "square")}, "rows: unknown row.s. square; expected some of"),
        ({"rows": ("uniform", "uniform")}, "rows must not repeat"),
        ({"rows": ()}, "rows: "),
        ({"seeds": 0}, "seeds: "),
        ({"training": {"episode_scale": 2.0}}, "episode_scale"),
        ({"training": {"eval_episodes": 0}}, "eval_episodes"),
        ({"training": {"tau": 0.0}}, "tau"),
        ({"training": {"batch_size": 64, "buffer_size": 32}}, "must not exceed buffer_size"),
    ],
)
def test_bad_settings_are_refused_in_one_sentence(values: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        config.build(sweep.SweepConfig, **values)


def test_bad_settings_in_code_are_bugs() -> None:
    with pytest.raises(ValidationError):
        sweep.SweepConfig(rows=("square",))
    with pytest.raises(ValueError, match="compares"):
        training.train_team(rows.ROWS_BY_KEY["tri-unif"], "cont", 0, TINY_TRAINING)


def test_cli_sweep_selfplay(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["sweep", "selfplay", "--rows", "9p-c9", "--seeds", "1", "--eval-episodes", "8"]
    argv += ["--episode-scale", "0.006", "--workers", "1", "--batch-size", "64"]
    assert cli.main([*argv, "--out", str(tmp_path / "s.csv")]) == 0
    captured = capsys.readouterr()
    assert "9p-c9 proto seed 0" in captured.err  # the runner's line per finished team
    assert "-65 (2)" in captured.out and "-66 (6)" in captured.out
    assert cli.main(["sweep", "selfplay", "--rows", "nowhere"]) == 2
    assert "unknown row" in capsys.readouterr().err


@pytest.mark.slow
def test_sweep_runs_in_two_worker_processes(tmp_path: Path) -> None:
    quick = training.TrainingConfig(eval_episodes=4, episode_scale=0.002, batch_size=32)
    two = sweep.SweepConfig(rows=("tri-unif",), seeds=1, training=quick)
    scores = sweep.run_sweep(two, tmp_path / "s.csv", runner.ExecutorConfig(workers=2))
    assert {(s.method, s.episodes) for s in scores} == {("proto", 20), ("one-hot", 20)}


@pytest.mark.slow
def test_figures_are_rendered_and_teams_reused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("PROTOCOMM_MODELS_DIR", str(tmp_path / "models"))
    argv = [
        "sweep",
        "selfplay-figures",
        "--out",
        str(tmp_path / "docs"),
        "--episode-scale",
        "0.004",
    ]
    assert cli.main(argv) == 0
    first = capsys.readouterr().out
    for name in ("prototypes.png", "uniform_paths.png", "interpolation.png"):
        assert (tmp_path / "docs" / name).stat().st_size > 10_000
    assert cli.main(argv) == 0  # loads the saved teams instead of retraining
    second = capsys.readouterr().out
    assert first.splitlines()[:2] == second.splitlines()[:2]
    assert len(list((tmp_path / "models" / "selfplay").iterdir())) == 2


def test_interpolation_ends_at_the_tokens_own_destinations() -> None:
    row = rows.FIGURE_ROWS["uniform"]
    env = particle.UniformWorld(row.world, channel_noise=False)
    actors = training.make_team(env, "proto", row.z, torch.Generator().manual_seed(0))
    means = figures.interpolated_destinations(actors, env, trials=3, steps=2, seed=0)
    assert len(means) == 10 and all(m.shape == (3, 2) for m in means.values())
    # The endpoints of pair (0, 1) and pair (0, 2) both force token 0: same destination.
    assert torch.allclose(means[(0, 1)][0], means[(0, 2)][0])


def test_cells_count_the_teams_that_talk_and_those_below_the_silent_floor() -> None:
    floor = oracle.OracleScore("tri-unif", told=-30.0, channel=-33.0, silent=-200.0)
    rewards = [-60.0, -140.0, -190.0, -205.0, -420.0]  # talk, talk, silent, silent, below
    scores = [
        training.TeamScore("tri-unif", "proto", seed, 10, reward, 1.0)
        for seed, reward in enumerate(rewards)
    ]
    cell = tables.summarize(scores, {"tri-unif": floor})[("tri-unif", "proto")]
    assert (cell.talking, cell.below_floor) == (2, 1)
    assert tables.summarize(scores)[("tri-unif", "proto")].talking is None
    text = tables.format_tables({("tri-unif", "proto"): cell}, ("tri-unif",))
    assert "-190.0 (" in text and "talk=2 below=1" in text
