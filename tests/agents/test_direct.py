"""The direct trainer: learns, never sees held-out classes, keeps a fixed T, stays at
chance for one-hot teams out of distribution, and saves/loads like a MADDPG team."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from agents import comm, config, data, direct, evaluation, language, listening, team
from agents.envs.reference import ReferenceConfig, ReferenceGame, all_holdouts
from agents.errors import ConfigError

HOLDOUT = ("cat", "truck")


def synthetic(seed: int, per_class: int) -> tuple[np.ndarray, np.ndarray]:
    """Class-conditional Gaussians whose means follow the hand-crafted label geometry.

    Returns: features (10 * per_class, 10) float32, labels (10 * per_class,).
    """
    rng = np.random.default_rng(1234)  # the class means are the same for every split
    tokens = hand_tokens()
    means = (tokens - tokens.mean(0)) @ rng.normal(size=(3, 10)) * 2
    means += rng.normal(size=(10, 10)) * 0.5  # (10, 10)
    labels = np.repeat(np.arange(len(data.CLASSES)), per_class)
    noise = np.random.default_rng(seed).normal(size=(len(labels), 10)) * 0.4
    return (means[labels] + noise).astype(np.float32), labels


def hand_tokens() -> np.ndarray:
    return language.label_tokens(language.load_embedder("hand"))  # (10, 3)


def small(steps: int = 40) -> direct.DirectConfig:
    return direct.DirectConfig(steps=steps, batch_size=128, listener_batch=128, lr=0.01)


def test_loss_decreases_on_a_tiny_game() -> None:
    features, labels = synthetic(0, 60)
    cfg = team.TeamConfig(method="proto-hand", holdout=HOLDOUT)
    game = ReferenceGame(features, labels, cfg.game)
    generator = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    speaker, _, messages = team.build_speaker(cfg, hand_tokens(), generator)
    listener = direct.Actor(game.agents[1].obs_dim, None, 2, "discrete")
    gset = direct.grounding.make_set(
        game.features, game.labels, game.classes, messages, 100, generator
    )
    pool = listening.GroundingPool(game, listening.rows_of(game, gset.inputs))
    result = direct.fit(speaker, listener, game, small(80), generator, gset, messages, pool)
    assert np.mean(result.losses[-10:]) < np.mean(result.losses[:10]) - 0.2
    assert np.mean(result.rewards[-10:]) > 0.8


def test_held_out_classes_never_reach_training() -> None:
    features, labels = synthetic(0, 40)
    held = np.isin(labels, [data.CLASSES.index(c) for c in HOLDOUT])
    features[held] = np.nan  # any use of a held-out image poisons the weights
    for method in ("proto-hand", "onehot"):
        cfg = team.TeamConfig(method=method, holdout=HOLDOUT)
        tokens = hand_tokens() if method == "proto-hand" else None
        trained = direct.train_team_direct(cfg, features, labels, tokens, small(10))
        assert trained.team.speaker is not None and trained.team.listener is not None
        weights = [*trained.team.speaker.parameters(), *trained.team.listener.parameters()]
        assert all(bool(torch.isfinite(w).all()) for w in weights)
        assert np.isfinite(trained.team.feature_scale)
    game = ReferenceGame(features, labels, ReferenceConfig(holdout=HOLDOUT), feature_scale=1.0)
    target, distractor = game.sampler.pairs(20_000, torch.Generator().manual_seed(0))
    seen = set(game.labels[torch.cat([target, distractor])].tolist())
    assert seen == set(ReferenceConfig(holdout=HOLDOUT).train_classes)


def test_listener_pool_refuses_held_out_images() -> None:
    features, labels = synthetic(0, 20)
    game = ReferenceGame(features, labels, ReferenceConfig(holdout=HOLDOUT))
    cat = torch.tensor(np.flatnonzero(labels == data.CLASSES.index("cat"))[:3])
    with pytest.raises(ValueError, match="training classes"):
        listening.GroundingPool(game, cat)


def test_fixed_tokens_stay_fixed() -> None:
    features, labels = synthetic(0, 40)
    tokens = hand_tokens()
    cfg = team.TeamConfig(method="proto-hand", holdout=HOLDOUT)
    trained = direct.train_team_direct(cfg, features, labels, tokens, small(20))
    head = trained.team.speaker.head if trained.team.speaker is not None else None
    assert isinstance(head, comm.PrototypeHead) and not head.learn_tokens
    expected = torch.logit(torch.from_numpy(comm.LexiconMap.fit(tokens, offset=0.5)(tokens)))
    assert torch.equal(head.tokens, expected)
    assert "tokens" not in dict(head.named_parameters())


@pytest.mark.slow
def test_one_hot_label_out_stays_at_chance() -> None:
    """One-hot symbols of held-out classes carry no meaning, so Label Out is chance.

    A single team's Label Out is spread widely (about 25-75% here: its listener answers a
    never-seen symbol with an arbitrary but fixed bias towards one group), so the check
    is on the mean over 48 small teams (24 holdouts x 2 seeds), as the zero-shot table
    reports it.
    """
    features, labels = synthetic(0, 30)
    test_features, test_labels = synthetic(1, 40)
    cfg_small = direct.DirectConfig(steps=30, batch_size=64, listener_batch=64, lr=0.01)
    label_in, label_out = [], []
    for seed in range(2):
        for holdout in all_holdouts():
            cfg = team.TeamConfig(method="onehot", holdout=holdout, seed=seed)
            trained = direct.train_team_direct(cfg, features, labels, None, cfg_small)
            result = evaluation.evaluate(trained.team, test_features, test_labels, trials=500)
            label_in.append(result["label_in"])
            label_out.append(result["label_out"])
    assert np.mean(label_in) > 0.7  # it did learn the seen classes
    assert abs(float(np.mean(label_out)) - 0.5) <= 0.03, np.mean(label_out)


def test_proto_team_generalises_on_a_structured_space() -> None:
    """With features that follow the token geometry, held-out labels are understood."""
    features, labels = synthetic(0, 60)
    test_features, test_labels = synthetic(1, 60)
    cfg = team.TeamConfig(method="proto-hand", holdout=HOLDOUT)
    trained = direct.train_team_direct(cfg, features, labels, hand_tokens(), small(60))
    embed = language.load_embedder("hand").embed
    result = evaluation.evaluate(trained.team, test_features, test_labels, embed=embed, trials=500)
    assert result["label_in"] > 0.7 and result["label_out"] > 0.9


def test_a_direct_team_saves_and_loads_like_a_maddpg_team(tmp_path: Path) -> None:
    features, labels = synthetic(0, 30)
    cfg = team.TeamConfig(method="proto-hand", holdout=HOLDOUT, seed=3)
    trained = direct.train_team_direct(cfg, features, labels, hand_tokens(), small(5))
    assert trained.team.id == "teams/proto-hand-direct-cat-truck-s3"
    saved = team.save_team(trained.team, {"train_reward": trained.train_reward}, tmp_path)
    loaded = team.load_team(saved.id, tmp_path)
    assert loaded.config["trainer"] == "direct"
    assert loaded.config["direct"]["steps"] == 5
    candidates = features[:8].reshape(4, 2, 10)
    messages = trained.team.speak(features[:4])  # (4, 3)
    np.testing.assert_allclose(
        loaded.listen(messages, candidates), trained.team.listen(messages, candidates)
    )
    np.testing.assert_array_equal(loaded.speak(features[:4]), messages)


def test_other_label_widths_train_in_memory() -> None:
    features, labels = synthetic(0, 30)
    tokens = np.random.default_rng(0).normal(size=(10, 5)).astype(np.float32)
    cfg = team.TeamConfig(method="proto-bert", holdout=HOLDOUT)
    trained = direct.train_team_direct(cfg, features, labels, tokens, small(5))
    assert trained.team.comm_dim == 5
    assert trained.team.speak(features[:3]).shape == (3, 5)


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"steps": 0}, "steps: input should be greater than or equal to 1"),
        ({"objective": "hinge"}, "objective: input should be 'reward', 'ce' or 'soft'"),
        ({"listener_pool": "some"}, "listener_pool: input should be 'grounding' or 'all'"),
        ({"listener_sigma": -1.0}, "listener_sigma: input should be greater than or equal to 0"),
        ({"lr": 0.0}, "lr: input should be greater than 0"),
        ({"sigma_start": -0.5}, "sigma_start: input should be greater than or equal to 0"),
    ],
)
def test_bad_settings_are_refused(settings: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError) as caught:
        config.build(direct.DirectConfig, **settings)
    assert str(caught.value).startswith(message)
    with pytest.raises(ValidationError):
        direct.DirectConfig(**settings)


def test_key_value_options_override_the_defaults() -> None:
    cfg = direct.DirectConfig.from_options(["steps=600", "objective=reward", "pretrain=false"])
    assert (cfg.steps, cfg.objective, cfg.pretrain) == (600, "reward", False)
    assert direct.DirectConfig.from_options(["sigma-start=0.3"]).sigma_start == 0.3
    assert direct.DirectConfig.from_options(["sigma_start=none"]).sigma_start is None
    assert direct.DirectConfig.from_options(None) == direct.DirectConfig()
    for bad, message in (
        (["speed=1"], "--direct takes KEY=VALUE with KEY one of steps"),
        (["steps"], "--direct takes KEY=VALUE"),
        (["steps=many"], "steps: input should be a valid integer"),
        (["pretrain=maybe"], "pretrain: input should be a valid boolean"),
        (["objective=hinge"], "objective: input should be 'reward', 'ce' or 'soft'"),
    ):
        with pytest.raises(ConfigError, match=message):
            direct.DirectConfig.from_options(bad)


def test_an_unknown_trainer_is_refused() -> None:
    features, labels = synthetic(0, 10)
    with pytest.raises(ValueError, match="unknown trainer"):
        direct.train(team.TeamConfig(), features, labels, trainer="ppo")


def test_choice_loss_objectives() -> None:
    logits = torch.tensor([[2.0, 0.0], [0.0, 0.0]])
    rewards = torch.tensor([[1.0, 0.75], [0.0, 1.0]])
    p = torch.softmax(logits, dim=-1)
    expected = -((p * rewards).sum(-1)).mean()
    assert torch.allclose(listening.choice_loss(logits, rewards, "reward"), expected)
    ce = torch.nn.functional.cross_entropy(logits, torch.tensor([0, 1]))
    assert torch.allclose(listening.choice_loss(logits, rewards, "ce"), ce)
    soft = listening.choice_loss(logits, rewards, "soft")
    assert float(soft) > float(ce) - 1e-6  # the soft target is less peaked on row 0


def test_noise_schedule_falls_to_the_game_sigma() -> None:
    cfg = direct.DirectConfig(steps=100, sigma_start=0.5)
    assert cfg.sigma_at(0, 0.05) == pytest.approx(0.5)
    assert cfg.sigma_at(50, 0.05) == pytest.approx(0.05)
    assert cfg.sigma_at(99, 0.05) == pytest.approx(0.05)
    assert direct.DirectConfig().sigma_at(7, 0.05) == 0.05
