"""Particle worlds: physics, geometry, observations, rewards, priors, noise, conformance."""

from __future__ import annotations

import math

import pytest
import torch

from agents.envs import particle
from agents.envs.base import check_env

ALL = [
    particle.ParticleConfig(),
    particle.ParticleConfig(prior=particle.SKEWED_PRIOR),
    particle.ParticleConfig(world="nine-points", c=3, sigma=0.0),
    particle.ParticleConfig(world="nine-points", c=9, sigma=0.5),
    particle.ParticleConfig(world="uniform", c=3, sigma=0.0),
    particle.ParticleConfig(world="uniform", c=5, sigma=0.05),
]


@pytest.mark.parametrize("cfg", ALL, ids=lambda c: f"{c.world}-c{c.c}-s{c.sigma}")
@pytest.mark.parametrize("noise", [True, False])
def test_every_world_conforms_to_the_env_interface(cfg, noise) -> None:
    check_env(particle.make_world(cfg, channel_noise=noise), batch=3)


def test_physics_step_matches_hand_computed_values() -> None:
    physics = particle.Physics()  # mass 0.1, damping 0.9, dt 1
    pos, vel = torch.tensor([[1.0, -2.0]]), torch.tensor([[10.0, 0.0]])
    pos, vel = physics.step(pos, vel, torch.tensor([[0.5, -1.0]]))
    # v' = 0.1 * (10, 0) + (0.5, -1) / 0.1 = (6, -10); x' = (1, -2) + (6, -10) = (7, -12)
    assert vel[0].tolist() == pytest.approx([6.0, -10.0])
    assert pos[0].tolist() == pytest.approx([7.0, -12.0])
    pos, vel = physics.step(pos, vel, torch.tensor([[3.0, 0.0]]))  # clipped to 1
    assert vel[0].tolist() == pytest.approx([10.6, -1.0])
    assert pos[0].tolist() == pytest.approx([17.6, -13.0])


def test_terminal_speed_is_reached_under_constant_force() -> None:
    physics = particle.Physics()
    pos, vel = torch.zeros(1, 2), torch.zeros(1, 2)
    for _ in range(30):
        pos, vel = physics.step(pos, vel, torch.tensor([[1.0, 0.0]]))
    assert vel[0, 0].item() == pytest.approx(physics.terminal_speed, rel=1e-6)
    assert physics.terminal_speed == pytest.approx(1 / 0.09)


def test_triangle_landmarks_form_an_equilateral_triangle_around_the_origin() -> None:
    points = particle.triangle_landmarks(200.0)
    assert points[0].tolist() == pytest.approx([200.0, 0.0])
    assert torch.linalg.vector_norm(points, dim=-1).tolist() == pytest.approx([200.0] * 3)
    sides = [torch.dist(points[i], points[(i + 1) % 3]).item() for i in range(3)]
    assert sides == pytest.approx([200 * math.sqrt(3)] * 3, rel=1e-5)


def test_nine_points_form_three_clusters_of_three() -> None:
    points = particle.nine_point_landmarks(200.0, 0.3)
    assert torch.linalg.vector_norm(points, dim=-1).tolist() == pytest.approx([200.0] * 9)
    assert points[4].tolist() == pytest.approx([-100.0, 200 * math.sin(2 * math.pi / 3)], abs=1e-3)
    angles = torch.atan2(points[:, 1], points[:, 0])
    assert (angles[1] - angles[0]).item() == pytest.approx(0.3, abs=1e-6)
    neighbor = 2 * 200 * math.sin(0.15)
    distances = torch.cdist(points, points)
    for i in range(9):
        same = [j for j in range(9) if j // 3 == i // 3 and j != i]
        other = [j for j in range(9) if j // 3 != i // 3]
        assert distances[i, same].max().item() <= 2 * neighbor + 1e-3
        assert distances[i, other].min().item() > 4 * neighbor


def _still(env, batch: int) -> list[torch.Tensor]:
    return [torch.zeros(batch, spec.total_action_dim) for spec in env.agents]


def test_target_world_reward_is_minus_distance_over_horizon() -> None:
    env = particle.make_world(particle.ParticleConfig(sigma=0.0))
    env.reset(4, torch.Generator().manual_seed(0))
    _, reward, done = env.step(_still(env, 4))
    assert reward.tolist() == pytest.approx([-200.0 / 50] * 4)
    assert not done
    actions = _still(env, 4)
    actions[1][:, -2:] = torch.tensor([1.0, 0.0])  # push along +x for one step
    _, reward, _ = env.step(actions)
    expected = torch.linalg.vector_norm(torch.tensor([10.0, 0.0]) - env.target, dim=-1) / 50
    assert reward.tolist() == pytest.approx((-expected).tolist(), rel=1e-5)


def test_episode_return_of_a_still_listener_is_minus_the_distance() -> None:
    env = particle.make_world(particle.ParticleConfig(world="nine-points", c=3, sigma=0.0))
    env.reset(2, torch.Generator().manual_seed(0))
    total, done = torch.zeros(2), False
    while not done:
        _, reward, done = env.step(_still(env, 2))
        total += reward
    assert total.tolist() == pytest.approx([-200.0, -200.0], rel=1e-5)


def test_observations_carry_target_state_and_the_delivered_message() -> None:
    env = particle.make_world(particle.ParticleConfig(c=9, sigma=0.0))
    speaker, listener = env.reset(5, torch.Generator().manual_seed(1))
    assert torch.allclose(speaker * 200, env.target)
    assert torch.all(listener == 0)  # at rest at the origin, nothing delivered yet
    actions = _still(env, 5)
    actions[0][:] = torch.linspace(0, 1, 9)
    actions[1][:, -2:] = torch.tensor([0.5, -0.5])
    _, listener = env.step(actions)[0]
    assert torch.allclose(listener[:, 4:], torch.linspace(0, 1, 9).expand(5, 9))
    assert listener[0, :2].tolist() == pytest.approx([5 / 200, -5 / 200])
    assert listener[0, 2:4].tolist() == pytest.approx([5 * 0.09, -5 * 0.09])


def test_channel_noise_in_training_and_none_in_evaluation() -> None:
    cfg = particle.ParticleConfig(c=9, sigma=0.9)
    noisy, clean = particle.make_world(cfg), particle.make_world(cfg, channel_noise=False)
    for env, expect_noise in ((noisy, True), (clean, False)):
        env.reset(2000, torch.Generator().manual_seed(2))
        actions = _still(env, 2000)
        actions[0][:] = 0.5
        message = env.step(actions)[0][1][:, 4:]  # (batch, 9)
        if expect_noise:
            assert (message - 0.5).std().item() == pytest.approx(0.9, rel=0.03)
        else:
            assert torch.all(message == 0.5)


def test_skewed_prior_frequencies() -> None:
    env = particle.make_world(particle.ParticleConfig(prior=particle.SKEWED_PRIOR))
    env.reset(100_000, torch.Generator().manual_seed(3))
    freq = torch.bincount(env.target_index, minlength=3).float() / 100_000
    assert freq.tolist() == pytest.approx([0.49, 0.49, 0.02], abs=0.005)


def test_uniform_prior_covers_every_landmark() -> None:
    env = particle.make_world(particle.ParticleConfig(world="nine-points", c=9, sigma=0.0))
    env.reset(90_000, torch.Generator().manual_seed(4))
    freq = torch.bincount(env.target_index, minlength=9).float() / 90_000
    assert freq.tolist() == pytest.approx([1 / 9] * 9, abs=0.006)


def test_uniform_world_spawns_in_the_square_and_exchanges_messages() -> None:
    env = particle.make_world(particle.ParticleConfig(world="uniform", c=3, sigma=0.0))
    seeker, observer = env.reset(1000, torch.Generator().manual_seed(5))
    assert env.horizon == 100
    assert env.position.abs().max() <= 200 and env.landmarks.abs().max() <= 200
    assert env.position.abs().max() > 190  # really spread over the square
    assert torch.allclose(observer[:, :4] * 200, env.landmarks.flatten(1))
    assert torch.equal(seeker[:, 4:6].argmax(-1), env.target_index)
    actions = _still(env, 1000)
    actions[0][:, :3] = torch.tensor([0.1, 0.2, 0.3])  # seeker speaks
    actions[1][:, :3] = torch.tensor([0.7, 0.8, 0.9])  # observer speaks
    start = env.position[:, 0].clone()
    actions[0][:, 3:] = torch.tensor([1.0, 1.0])  # seeker pushes diagonally
    (seeker, observer), reward, _ = env.step(actions)
    assert seeker[0, -3:].tolist() == pytest.approx([0.7, 0.8, 0.9])
    assert observer[0, -3:].tolist() == pytest.approx([0.1, 0.2, 0.3])
    assert torch.allclose(env.position[:, 0], start + 10.0)
    distance = torch.linalg.vector_norm(env.position[:, 0] - env.target, dim=-1)
    assert torch.allclose(reward, -distance / 100)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"world": "square"}, "world must be one of"),
        ({"c": 0}, "c must be >= 1"),
        ({"sigma": -0.1}, "sigma must be >= 0"),
        ({"prior": (0.5, 0.5)}, "prior needs 3 entries"),
        ({"prior": (0.5, 0.4, 0.2)}, "sum to 1"),
    ],
)
def test_bad_configs_are_refused(kwargs, message) -> None:
    with pytest.raises(ValueError, match=message):
        particle.ParticleConfig(**kwargs)


def test_bad_physics_is_refused() -> None:
    with pytest.raises(ValueError, match="damping"):
        particle.Physics(damping=0.0)
    with pytest.raises(ValueError, match="mass"):
        particle.Physics(mass=-1.0)


def test_bad_actions_are_refused() -> None:
    env = particle.make_world(particle.ParticleConfig())
    with pytest.raises(RuntimeError, match="reset"):
        env.step(_still(env, 2))
    env.reset(2, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="listener action must be"):
        env.step([torch.zeros(2, 9), torch.zeros(2, 3)])
