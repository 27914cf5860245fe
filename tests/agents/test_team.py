"""Teams: recipes, an end-to-end run that beats chance, save/load, the service contract."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from synthetic_features import clustered

from agents import data, evaluation, language, registry
from agents import team as teams
from agents.language import HAND_TABLE, LABELS

HAND = np.array([HAND_TABLE[label] for label in LABELS], dtype=np.float32)  # (10, 3)


def synthetic(n: int = 3000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    return clustered(n, seed)


def unseen_images() -> tuple[np.ndarray, np.ndarray]:
    """3,000 more images of the same clusters as ``synthetic()`` (which are the first 3,000)."""
    features, labels = clustered(6000, 0)
    return features[3000:], labels[3000:]


@pytest.fixture(scope="module")
def trained() -> teams.TrainedTeam:
    features, labels = synthetic()
    cfg = teams.TeamConfig(method="proto-hand", holdout=("cat", "truck"), episodes=8000)
    return teams.train_team(cfg, features, labels, HAND)


def test_a_short_reference_game_run_beats_chance(trained: teams.TrainedTeam) -> None:
    results = evaluation.evaluate(trained.team, *unseen_images(), trials=400)
    # Chance is 0.5 (standard error 0.025 over 400 trials); the hand-crafted lexicon packs
    # its tokens closely, so a short run lands near 0.78 (seeded, so reproducible).
    assert results["self_in"] > 0.7
    assert trained.pretrain["loss"] < 0.01  # the speaker has learned the lexicon of the 100 pairs


def test_listener_grounding_teaches_the_listener_the_label_tokens(
    trained: teams.TrainedTeam,
) -> None:
    features, labels = synthetic()
    cfg = teams.TeamConfig(
        method="proto-hand", holdout=("cat", "truck"), episodes=8000, listener_grounding=0.0
    )
    speaker_only = teams.train_team(cfg, features, labels, HAND)
    test = (*unseen_images(), None, language.load_embedder("hand").embed)
    grounded = evaluation.evaluate(trained.team, *test, trials=400)
    ungrounded = evaluation.evaluate(speaker_only.team, *test, trials=400)
    assert grounded["label_in"] > ungrounded["label_in"] + 0.05


def test_lexicon_tokens_are_the_mapped_label_embeddings(trained: teams.TrainedTeam) -> None:
    team = trained.team
    assert team.lexicon is not None and team.speaker is not None
    emitted = team.speak(synthetic()[0])  # (n, 3), each one of the ten lexicon tokens
    lexicon = team.language_messages(HAND)  # (10, 3)
    distance = np.abs(emitted[:, None, :] - lexicon[None]).sum(-1).min(axis=1)
    assert np.allclose(distance, 0, atol=1e-5)
    assert ((emitted > 0) & (emitted < 1)).all()


def test_saved_teams_load_and_behave_identically(
    trained: teams.TrainedTeam, tmp_path: Path
) -> None:
    saved = teams.save_team(trained.team, {"self_in": 0.9}, tmp_path)
    loaded = teams.load_team(saved.id, tmp_path)
    assert loaded.id == "teams/proto-hand-cat-truck-s0" and loaded.sha256 == saved.sha256
    assert (loaded.method, loaded.holdout, loaded.comm_dim) == ("proto-hand", ("cat", "truck"), 3)
    assert loaded.metrics["self_in"] == 0.9 and loaded.embedder == "hand"
    features, _ = synthetic(50)
    assert np.array_equal(loaded.speak(features), trained.team.speak(features))
    messages = loaded.speak(features)
    candidates = np.stack([features, features[::-1]], axis=1)  # (50, 2, 10)
    probs = loaded.listen(messages, candidates)
    assert probs.shape == (50, 2) and np.allclose(probs.sum(axis=1), 1)
    assert np.allclose(probs, trained.team.listen(messages, candidates))
    assert [t.id for t in teams.list_teams(tmp_path)] == [saved.id]
    assert teams.load_team("proto-hand-cat-truck-s0", tmp_path).sha256 == saved.sha256


def test_speak_and_listen_refuse_bad_shapes(trained: teams.TrainedTeam) -> None:
    with pytest.raises(ValueError, match=r"features must be \(n, 10\)"):
        trained.team.speak(np.zeros((3, 9)))
    with pytest.raises(ValueError, match=r"messages must be \(n, 3\)"):
        trained.team.listen(np.zeros((3, 2)), np.zeros((3, 2, 10)))
    with pytest.raises(ValueError, match=r"candidates must be \(3, 2, 10\)"):
        trained.team.listen(np.zeros((3, 3)), np.zeros((3, 3, 10)))


def test_human_study_team_exports_a_token_per_class(tmp_path: Path) -> None:
    features, labels = synthetic()
    cfg = replace(teams.human_study_config(seed=0), episodes=200, grounding_examples=50)
    assert (cfg.comm_dim, cfg.sigma, cfg.holdout, cfg.method) == (2, 0.2, None, "proto-free")
    team = teams.train_team(cfg, features, labels).team
    tokens = teams.most_frequent_tokens(team, features, labels, runs=1000)
    assert set(tokens) == set(data.CLASSES)
    assert all(len(t) == 2 and all(0 < v < 1 for v in t) for t in tokens.values())
    saved = teams.save_team(replace(team, class_tokens=tokens), {}, tmp_path)
    assert teams.load_team(saved.id, tmp_path).class_tokens == tokens


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"method": "smoke-signals"}, "unknown method"),
        ({"method": "proto-free", "z": 0}, "z must be an integer >= 1"),
        ({"holdout": ("cat", "dog")}, "one animal"),
        ({"method": "onehot", "comm_dim": 3}, "comm_dim is 10"),
        ({"method": "proto-bert", "comm_dim": 2}, "comm_dim must be 3"),
        ({"sigma": -1.0}, "sigma"),
        ({"listener_grounding": -1.0}, "listener_grounding must be >= 0"),
    ],
)
def test_bad_team_configs_are_refused(settings: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        teams.TeamConfig(**settings)  # type: ignore[arg-type]


def test_loading_something_that_is_not_a_team_is_refused(tmp_path: Path) -> None:
    registry.save("teams", "broken", {"w": torch.zeros(2)}, {"method": "proto-bert"}, {}, tmp_path)
    with pytest.raises(registry.ArtifactError, match="not a loadable team"):
        teams.load_team("teams/broken", tmp_path)
    with pytest.raises(registry.ArtifactError, match="not a team id"):
        teams.load_team("features/cifar10", tmp_path)
