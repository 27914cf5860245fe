"""Self-play sweeps: settings, teams, checkpoints, resumable CSV, tables, figures, CLI."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from agents import cli, comm, maddpg, selfplay
from agents.envs import particle

TINY = selfplay.SweepConfig(
    rows=("9p-c9",), seeds=1, eval_episodes=8, episode_scale=0.006, workers=1, batch_size=64
)


def test_rows_carry_the_papers_settings() -> None:
    rows = selfplay.ROWS_BY_KEY
    assert [(r.world.world, r.world.sigma, r.world.c, r.z, r.episodes) for r in selfplay.ROWS] == [
        ("triangle", 0.9, 9, 3, 10_000),
        ("triangle", 0.9, 9, 3, 10_000),
        ("nine-points", 0.0, 3, 9, 5_000),
        ("nine-points", 0.0, 9, 9, 5_000),
        ("nine-points", 0.5, 9, 9, 5_000),
        ("uniform", 0.0, 3, 5, 5_000),
    ]
    assert rows["tri-skew"].world.prior == (0.49, 0.49, 0.02)
    assert rows["tri-unif"].paper == {"proto": (-124, 12), "one-hot": (-201, 10)}
    assert rows["uniform"].paper["cont"] == (-97.8, 3.8)
    assert rows["9p-c3"].best_checkpoint_every == {"one-hot": 1000}
    assert rows["uniform"].episodes_per_update == 1 and rows["tri-unif"].episodes_per_update == 2
    assert rows["uniform"].world_for("one-hot").c == 5  # one channel dim per token
    assert rows["tri-unif"].world_for("one-hot").c == 9  # 9 one-hot tokens vs 3 prototypes
    assert rows["9p-c3"].world_for("one-hot").c == 3  # too few tokens for 9 landmarks


@pytest.mark.parametrize("row", selfplay.ROWS, ids=lambda r: r.key)
def test_teams_fit_their_worlds(row: selfplay.Row) -> None:
    for method in row.paper:
        env = particle.make_world(row.world_for(method))
        actors = selfplay.make_team(env, method, row.z, torch.Generator().manual_seed(0))
        maddpg.check_agents(env, actors)
        speakers = [a.head for a in actors if a.head is not None]
        expected = {"proto": comm.PrototypeHead, "one-hot": comm.OneHotHead}
        assert all(isinstance(h, expected.get(method, comm.ContinuousHead)) for h in speakers)
        if method == "proto":
            assert all(h.in_dim == row.z for h in speakers)


def test_a_tiny_team_trains_and_scores() -> None:
    row = selfplay.ROWS_BY_KEY["9p-c9"]
    actors, score = selfplay.train_team(row, "proto", 0, TINY)
    assert score.episodes == 30 and score.row == "9p-c9" and score.method == "proto"
    assert math.isfinite(score.reward) and score.reward < 0
    _, twin = selfplay.train_team(row, "proto", 0, TINY)
    assert twin.reward == score.reward  # a seed fixes the team
    env = particle.make_world(row.world, channel_noise=False)
    again = selfplay.evaluate(env, actors, 8, 0 + selfplay.EVAL_SEED_OFFSET)
    assert again == pytest.approx(score.reward)  # evaluation is deterministic


def test_best_checkpoint_restores_the_best_weights() -> None:
    row = selfplay.ROWS_BY_KEY["9p-c3"]
    env = particle.make_world(row.world, channel_noise=False)
    actors = selfplay.make_team(env, "one-hot", row.z, torch.Generator().manual_seed(0))
    sweep = selfplay.SweepConfig(eval_episodes=16)
    keeper = selfplay._BestCheckpoint(actors, env, 1, row, sweep)
    scores = []
    for step in range(1, 4):
        with torch.no_grad():  # a different policy at every checkpoint
            for p in actors[1].parameters():
                p.add_(torch.randn(p.shape, generator=torch.Generator().manual_seed(step)))
        keeper(step, seed=0)
        scores.append(selfplay.evaluate(env, actors, 16, 2 * selfplay.EVAL_SEED_OFFSET))
    keeper.restore()
    assert selfplay.evaluate(env, actors, 16, 2 * selfplay.EVAL_SEED_OFFSET) == max(scores)


def test_sweep_is_resumable(tmp_path: Path) -> None:
    path = tmp_path / "sweep.csv"
    seen: list[selfplay.TeamScore] = []
    first = selfplay.run_sweep(TINY, path, lambda s, i, n: seen.append(s))
    assert sorted(s.method for s in first) == ["one-hot", "proto"] and len(seen) == 2
    again = selfplay.run_sweep(TINY, path, lambda s, i, n: seen.append(s))
    assert len(seen) == 2 and again == first  # nothing retrained
    assert selfplay.read_scores(path) == first


def test_summarize_gives_median_and_standard_error() -> None:
    scores = [
        selfplay.TeamScore("tri-unif", "proto", seed, 10, reward, 1.0)
        for seed, reward in enumerate([-100.0, -120.0, -110.0, -150.0])
    ]
    cell = selfplay.summarize(scores)[("tri-unif", "proto")]
    assert cell.median == -115.0 and cell.teams == 4
    assert cell.stderr == pytest.approx(21.602468994692867 / 2)


def test_tables_print_ours_beside_the_paper() -> None:
    cells = {("tri-unif", "proto"): selfplay.Cell(-50.0, 3.0, 5)}
    text = selfplay.format_tables(cells, ("tri-unif", "uniform"))
    assert "robustness" in text and "uniform" in text
    assert "-50.0 (3.0) n=5" in text and "-124 (12)" in text and "-97.8 (3.8)" in text
    one = selfplay.format_tables(
        {("uniform", "cont"): selfplay.Cell(-90.0, float("nan"), 1)}, ("uniform",)
    )
    assert "-90.0 (-) n=1" in one and "nan" not in one


def test_bad_inputs_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown row"):
        selfplay.SweepConfig(rows=("tri-unif", "square"))
    with pytest.raises(ValueError, match="episode_scale"):
        selfplay.SweepConfig(episode_scale=2.0)
    with pytest.raises(ValueError, match="compares"):
        selfplay.train_team(selfplay.ROWS_BY_KEY["tri-unif"], "cont", 0, TINY)
    bad = tmp_path / "other.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="not a sweep CSV"):
        selfplay.read_scores(bad)


def test_cli_sweep_selfplay(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["sweep", "selfplay", "--rows", "9p-c9", "--seeds", "1", "--eval-episodes", "8"]
    argv += ["--episode-scale", "0.006", "--workers", "1", "--batch-size", "64"]
    assert cli.main([*argv, "--out", str(tmp_path / "s.csv")]) == 0
    out = capsys.readouterr().out
    assert "9p-c9 proto seed 0" in out and "-65 (2)" in out and "-66 (6)" in out
    assert cli.main(["sweep", "selfplay", "--rows", "nowhere"]) == 2
    assert "unknown row" in capsys.readouterr().err


@pytest.mark.slow
def test_sweep_runs_in_two_worker_processes(tmp_path: Path) -> None:
    sweep = selfplay.SweepConfig(
        rows=("tri-unif",), seeds=1, eval_episodes=4, episode_scale=0.002, workers=2, batch_size=32
    )
    scores = selfplay.run_sweep(sweep, tmp_path / "s.csv")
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
    row = selfplay.FIGURE_ROWS["uniform"]
    env = particle.UniformWorld(row.world, channel_noise=False)
    actors = selfplay.make_team(env, "proto", row.z, torch.Generator().manual_seed(0))
    means = selfplay.interpolated_destinations(actors, env, trials=3, steps=2, seed=0)
    assert len(means) == 10 and all(m.shape == (3, 2) for m in means.values())
    # The endpoints of pair (0, 1) and pair (0, 2) both force token 0: same destination.
    assert torch.allclose(means[(0, 1)][0], means[(0, 2)][0])
