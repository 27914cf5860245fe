"""The reference game: the reward matrix, held-out classes, observations, the interface."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from synthetic_features import clustered

from agents import data
from agents.envs.base import check_env
from agents.envs.reference import (
    ReferenceConfig,
    ReferenceGame,
    all_holdouts,
    check_holdout,
    reward_matrix,
)


def synthetic(n: int = 2000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    return clustered(n, seed, scale=1.0)


def test_reward_matrix_has_the_papers_values() -> None:
    r = reward_matrix("paper")
    index = data.CLASSES.index
    assert r.shape == (10, 10)
    assert torch.equal(r.diagonal(), torch.ones(10))
    assert r[index("cat"), index("dog")] == 0.75
    assert r[index("automobile"), index("truck")] == 0.75
    assert r[index("cat"), index("truck")] == 0.0
    assert r[index("ship"), index("bird")] == 0.0
    assert torch.equal(r, r.T)
    assert sorted(r.unique().tolist()) == [0.0, 0.75, 1.0]
    assert torch.equal(reward_matrix("identity"), torch.eye(10))


def test_holdout_classes_are_never_sampled_in_training() -> None:
    features, labels = synthetic()
    cfg = ReferenceConfig(holdout=("deer", "ship"))
    env = ReferenceGame(features, labels, cfg)
    generator = torch.Generator().manual_seed(0)
    held = {data.CLASSES.index("deer"), data.CLASSES.index("ship")}
    seen: set[int] = set()
    for _ in range(20):
        env.reset(500, generator)
        target = set(env.labels[env.target].tolist())
        distractor = set(env.labels[env.distractor].tolist())
        assert not (target | distractor) & held
        assert bool((env.labels[env.target] != env.labels[env.distractor]).all())
        seen |= target | distractor
    assert seen == set(range(10)) - held


def test_there_are_24_holdouts_of_one_animal_and_one_vehicle() -> None:
    pairs = all_holdouts()
    assert len(pairs) == 24 == len(set(pairs))
    assert all(a in data.ANIMALS and v in data.VEHICLES for a, v in pairs)
    assert pairs[:2] == [("bird", "airplane"), ("bird", "automobile")]  # CIFAR-10 order


@pytest.mark.parametrize(
    ("pair", "message"),
    [
        (("cat", "dog"), "one animal"),
        (("truck", "cat"), "one animal"),
        (("cat", "unicorn"), "unknown class"),
        (("cat",), r"\(animal, vehicle\)"),
    ],
)
def test_bad_holdouts_are_refused(pair: tuple[str, ...], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        check_holdout(pair)
    with pytest.raises(ValueError, match=message):
        ReferenceConfig(holdout=pair)  # type: ignore[arg-type]


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="comm_dim"):
        ReferenceConfig(comm_dim=0)
    with pytest.raises(ValueError, match="sigma"):
        ReferenceConfig(sigma=-0.1)
    with pytest.raises(ValueError, match="reward"):
        ReferenceConfig(reward="other")  # type: ignore[arg-type]
    features, labels = synthetic()
    with pytest.raises(ValueError, match=r"features must be \(n, 10\)"):
        ReferenceGame(features[:, :5], labels, ReferenceConfig())


def test_the_game_conforms_to_the_env_interface() -> None:
    features, labels = synthetic()
    check_env(ReferenceGame(features, labels, ReferenceConfig(holdout=("cat", "truck"))))


def test_listener_hears_the_noisy_message_and_is_scored_by_r() -> None:
    features, labels = synthetic()
    env = ReferenceGame(features, labels, ReferenceConfig(sigma=0.0))
    generator = torch.Generator().manual_seed(0)
    speaker_obs, listener_obs = env.reset(256, generator)
    assert torch.equal(speaker_obs, env.features[env.target])
    assert bool((listener_obs[:, 20:] == 0).all())  # silent, phase 0 at t = 0
    message = torch.rand(256, 3, generator=generator)
    (_, heard), reward, done = env.step([message, torch.zeros(256, 2)])
    assert not done and torch.equal(reward, torch.zeros(256))
    assert torch.equal(heard[:, 20:23], message) and bool((heard[:, 23] == 1).all())
    right = torch.nn.functional.one_hot(env.target_slot, 2).float()
    _, reward, done = env.step([message, right])
    assert done and torch.equal(reward, torch.ones(256))


def test_wrong_picks_earn_the_group_reward() -> None:
    features, labels = synthetic()
    env = ReferenceGame(features, labels, ReferenceConfig(sigma=0.05))
    env.reset(512, torch.Generator().manual_seed(3))
    env.step([torch.zeros(512, 3), torch.zeros(512, 2)])
    wrong = torch.nn.functional.one_hot(1 - env.target_slot, 2).float()
    _, reward, _ = env.step([torch.zeros(512, 3), wrong])
    same = torch.tensor(
        [
            data.is_vehicle(int(a)) == data.is_vehicle(int(b))
            for a, b in zip(env.labels[env.target], env.labels[env.distractor])
        ]
    )
    assert torch.equal(reward, torch.where(same, 0.75, 0.0))


def test_noise_has_the_configured_scale() -> None:
    features, labels = synthetic()
    env = ReferenceGame(features, labels, ReferenceConfig(sigma=0.2))
    env.reset(4000, torch.Generator().manual_seed(0))
    (_, heard), _, _ = env.step([torch.full((4000, 3), 0.5), torch.zeros(4000, 2)])
    assert float((heard[:, 20:23] - 0.5).std()) == pytest.approx(0.2, rel=0.05)
