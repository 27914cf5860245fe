"""Oracle teams: the attainable optimum of every particle-world row (issue 20)."""

from __future__ import annotations

import pytest
import torch

from agents.envs import particle
from agents.selfplay import oracle
from agents.selfplay.rows import ROWS, ROWS_BY_KEY, Row


@pytest.fixture(scope="module")
def scores() -> dict[str, oracle.OracleScore]:
    return {score.row: score for score in oracle.oracle_scores(seeds=2, episodes=200)}


@pytest.mark.parametrize("row", ROWS, ids=lambda row: row.key)
def test_oracle_beats_every_reported_median(
    row: Row, scores: dict[str, oracle.OracleScore]
) -> None:
    score = scores[row.key]
    best_paper = max(median for median, _ in row.paper.values())
    assert score.channel > best_paper
    assert score.told >= score.channel  # being told cannot be worse than hearing it later


@pytest.mark.parametrize("through_channel", [False, True])
def test_the_listener_ends_on_its_target(through_channel: bool) -> None:
    env = particle.TargetWorld(ROWS_BY_KEY["9p-c3"].world, channel_noise=False)
    oracle.target_world_return(
        env, 64, torch.Generator().manual_seed(3), env.landmarks.__getitem__, through_channel
    )
    final_distance = torch.linalg.vector_norm(env.position - env.target, dim=-1)
    assert float(final_distance.max()) < 1e-3


def test_the_seeker_ends_on_its_target() -> None:
    env = particle.UniformWorld(ROWS_BY_KEY["uniform"].world, channel_noise=False)
    oracle.uniform_world_return(env, 64, torch.Generator().manual_seed(3), "channel")
    final_distance = torch.linalg.vector_norm(env.position[:, 0] - env.target, dim=-1)
    assert float(final_distance.max()) < 1e-3


def test_steering_to_the_wrong_landmark_scores_clearly_worse() -> None:
    env = particle.TargetWorld(ROWS_BY_KEY["tri-unif"].world, channel_noise=False)
    n = env.landmarks.shape[0]

    def run(goal_of: oracle.GoalRule) -> float:
        generator = torch.Generator().manual_seed(oracle.EVAL_SEED_OFFSET)
        return float(oracle.target_world_return(env, 200, generator, goal_of, True).mean())

    right = run(env.landmarks.__getitem__)
    wrong = run(lambda index: env.landmarks[(index + 1) % n])
    assert wrong < right - 100


def test_best_force_never_leaves_the_box() -> None:
    physics = particle.Physics()
    force = oracle.best_force(
        physics, torch.zeros(1, 2), torch.zeros(1, 2), torch.tensor([[500.0, -3.0]])
    )
    assert force[0].tolist() == pytest.approx([1.0, -0.3])


def test_three_tokens_cost_what_naming_only_the_cluster_costs(
    scores: dict[str, oracle.OracleScore],
) -> None:
    few = scores["9p-c3"].one_hot_tokens
    assert few is not None
    assert scores["9p-c3"].channel - 10 > few > ROWS_BY_KEY["9p-c3"].paper["one-hot"][0]
    assert all(score.one_hot_tokens is None for key, score in scores.items() if key != "9p-c3")


def test_no_perturbed_control_beats_the_told_oracle() -> None:
    env = particle.TargetWorld(ROWS_BY_KEY["tri-unif"].world, channel_noise=False)
    targets = torch.arange(3).repeat(20)
    generator = torch.Generator().manual_seed(5)

    def returns(noise: float) -> torch.Tensor:
        env.reset(len(targets), generator)
        env.target_index, env.target = targets, env.landmarks[targets]
        total, done = torch.zeros(len(targets)), False
        while not done:
            force = oracle.best_force(env.cfg.physics, env.position, env.velocity, env.target)
            force = force + noise * torch.randn(force.shape, generator=generator)
            _, reward, done = env.step([torch.zeros(len(targets), env.cfg.c), force])
            total += reward
        return total

    best = returns(0.0)
    assert bool((returns(0.3) <= best + 1e-4).all())


def test_the_silent_floor_is_the_origin_in_symmetric_worlds_and_better_with_a_skewed_prior(
    scores: dict[str, oracle.OracleScore],
) -> None:
    for key in ("tri-unif", "9p-c3", "9p-c9", "9p-s05"):
        assert scores[key].silent == pytest.approx(-200.0)
    skewed = scores["tri-skew"]
    assert -200.0 < skewed.silent < skewed.channel - 100
    assert scores["uniform"].silent < scores["uniform"].channel - 100


def test_no_point_of_a_grid_is_closer_in_expectation_than_the_silent_point() -> None:
    env = particle.TargetWorld(ROWS_BY_KEY["tri-skew"].world, channel_noise=False)
    probs = env.cfg.target_probs
    point = oracle.silent_point(env.landmarks, probs)

    def expected_distance(points: torch.Tensor) -> torch.Tensor:
        distances = torch.cdist(
            points, env.landmarks.float(), compute_mode="donot_use_mm_for_euclid_dist"
        )
        return (distances * probs).sum(dim=-1)

    axis = torch.linspace(-200.0, 200.0, 81)
    grid = torch.cartesian_prod(axis, axis)
    assert float(expected_distance(point.unsqueeze(0))[0]) <= float(expected_distance(grid).min())
