"""Teams: recipes, an end-to-end run that beats chance, save/load, the service contract,
and the method table driving both trainers."""

from __future__ import annotations

import typing
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError
from synthetic_features import clustered

from agents import config, data, direct, evaluation, grounding, language, methods, registry
from agents import team as teams
from agents.errors import ConfigError
from agents.language import HAND_TABLE, LABELS

HAND = np.array([HAND_TABLE[label] for label in LABELS], dtype=np.float32)  # (10, 3)
COMMITTED = Path(__file__).resolve().parents[2] / "models"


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
        ({"method": "smoke-signals"}, "method: input should be 'proto-bert', 'proto-hand'"),
        ({"method": "proto-free", "z": 0}, "z: input should be greater than or equal to 1"),
        ({"holdout": ("cat", "dog")}, "holdout: a holdout must be one animal"),
        ({"holdout": ("truck", "cat")}, "holdout: a holdout must be one animal"),
        ({"holdout": ("cat", "unicorn")}, "holdout: unknown class 'unicorn'"),
        ({"method": "onehot", "comm_dim": 3}, "onehot sends 10-D class messages, so comm_dim"),
        ({"method": "proto-bert", "comm_dim": 2}, "proto-bert sends 3-D class messages"),
        ({"method": "proto-hand", "z": 5}, "proto-hand grounds one prototype per class, so z"),
        ({"sigma": -1.0}, "sigma: input should be greater than or equal to 0"),
        ({"reward": "other"}, "reward: input should be 'paper' or 'identity'"),
        ({"critic_target": "mc"}, "critic_target: input should be 'td' or 'monte-carlo'"),
        ({"listener_grounding": -1.0}, "listener_grounding: input should be greater"),
        ({"episodes": 0}, "episodes: input should be greater than or equal to 1"),
    ],
)
def test_bad_team_configs_are_refused(settings: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError) as caught:  # from a user: one sentence
        config.build(teams.TeamConfig, **settings)
    assert str(caught.value).startswith(message) and "\n" not in str(caught.value)
    with pytest.raises(ValidationError):  # in code: pydantic's error, a bug shows its traceback
        teams.TeamConfig(**settings)


def test_grounding_settings_are_checked_too() -> None:
    with pytest.raises(ConfigError, match="examples: input should be greater than or equal to 1"):
        config.build(grounding.GroundingConfig, examples=0)
    assert teams.TeamConfig(grounding_examples=7).grounding_config.examples == 7


def test_holdouts_are_normalized_and_configs_round_trip_through_json() -> None:
    cfg = teams.TeamConfig(holdout=["cat", "truck"])
    assert cfg.holdout == ("cat", "truck")
    assert teams.TeamConfig(**config.as_json(cfg)) == cfg
    assert list(asdict(cfg)) == [
        "method", "holdout", "seed", "z", "comm_dim", "sigma", "reward", "temperature",
        "episodes", "grounding_examples", "updates_per_round", "critic_target", "tau",
        "listener_grounding",
    ]  # fmt: skip


def test_the_method_names_are_the_tables() -> None:
    assert typing.get_args(methods.MethodName) == methods.NAMES
    embedders = {n: m.embedder for n, m in methods.METHODS.items() if m.embedder}
    assert embedders == {"proto-bert": "bert", "proto-hand": "hand", "cont-bert": "bert"}
    assert methods.reading("bert") == ("proto-bert", "cont-bert")


def test_names_say_method_trainer_holdout_and_seed() -> None:
    cfg = teams.TeamConfig(holdout=("cat", "truck"))
    assert teams.team_name(cfg, "maddpg") == teams.team_name(cfg) == "proto-bert-cat-truck-s0"
    assert teams.team_name(cfg, "direct") == "proto-bert-direct-cat-truck-s0"
    assert teams.team_name(teams.human_study_config(seed=3)) == "proto-free-all-s3"


QUICK = direct.DirectConfig(steps=3, batch_size=64, listener_batch=64)


def _quick_team(method: str, trainer: str, seed: int = 0) -> teams.TrainedTeam:
    """A few updates of a small team of ``method`` (bert methods read the hand tokens)."""
    features, labels = synthetic(1500)
    row = methods.METHODS[method]
    cfg = teams.TeamConfig(
        method=method,
        holdout=("cat", "truck"),
        seed=seed,
        episodes=1100,  # the buffer holds a 1024-transition batch after 512 episodes
        grounding_examples=30,
        comm_dim=2 if row.head == "learned-prototype" else None,
    )
    tokens = HAND if row.reads_language else None
    return direct.train(cfg, features, labels, tokens, trainer, QUICK)


@pytest.mark.parametrize("trainer", direct.TRAINERS)
@pytest.mark.parametrize("method", methods.NAMES)
def test_every_method_trains_with_both_trainers_saves_and_loads(
    method: str, trainer: str, tmp_path: Path
) -> None:
    trained = _quick_team(method, trainer)
    row, team = methods.METHODS[method], trained.team
    cfg = teams.TeamConfig(**team.config["team"])
    assert team.id == f"teams/{teams.team_name(cfg, trainer)}"
    assert (
        team.comm_dim
        == cfg.channel_dim
        == (2 if row.head == "learned-prototype" else row.channel_dim)
    )
    assert team.embedder == row.embedder and (team.lexicon is not None) == row.reads_language
    assert len(trained.rewards) > 0 and np.isfinite(trained.train_reward)
    loaded = teams.load_team(teams.save_team(team, {}, tmp_path).id, tmp_path)
    assert loaded.config.get("trainer", "maddpg") == trainer
    features, _ = synthetic(20)
    messages = team.speak(features)
    assert np.array_equal(loaded.speak(features), messages)
    candidates = np.stack([features, features[::-1]], axis=1)  # (20, 2, 10)
    assert np.allclose(loaded.listen(messages, candidates), team.listen(messages, candidates))


@pytest.mark.parametrize("trainer", direct.TRAINERS)
def test_the_same_seed_trains_the_same_team(trainer: str) -> None:
    first, again = _quick_team("proto-free", trainer, 1), _quick_team("proto-free", trainer, 1)
    assert first.rewards == again.rewards
    assert all(torch.equal(a, b) for a, b in zip(_weights(first), _weights(again)))
    assert _quick_team("proto-free", trainer, 2).rewards != first.rewards


def _weights(trained: teams.TrainedTeam) -> list[torch.Tensor]:
    assert trained.team.speaker is not None and trained.team.listener is not None
    return [*trained.team.speaker.state_dict().values(), *trained.team.listener.parameters()]


def test_label_tokens_only_for_methods_that_read_language() -> None:
    features, labels = synthetic(500)
    with pytest.raises(ValueError, match="onehot teams take no label tokens"):
        teams.prepare(teams.TeamConfig(method="onehot"), features, labels, HAND)
    with pytest.raises(ValueError, match=r"proto-hand teams need \(10, w\) label tokens"):
        teams.prepare(teams.TeamConfig(method="proto-hand"), features, labels, HAND[:9])


def test_the_committed_teams_load() -> None:
    loaded = teams.list_teams(COMMITTED)
    assert len(loaded) >= 100
    assert {t.config.get("trainer", "maddpg") for t in loaded} == {"maddpg", "direct"}
    for team in loaded:
        cfg = teams.TeamConfig(**team.config["team"])
        trainer = team.config.get("trainer", "maddpg")
        assert team.id == f"teams/{teams.team_name(cfg, trainer)}"


def test_loading_something_that_is_not_a_team_is_refused(tmp_path: Path) -> None:
    registry.save("teams", "broken", {"w": torch.zeros(2)}, {"method": "proto-bert"}, {}, tmp_path)
    with pytest.raises(registry.ArtifactError, match="not a loadable team"):
        teams.load_team("teams/broken", tmp_path)
    with pytest.raises(registry.ArtifactError, match="not a team id"):
        teams.load_team("features/cifar10", tmp_path)


def test_human_study_recipe_learns_where_the_printed_tau_does_not() -> None:
    """Issue 20's fix, with the recipe's 50,000 episodes on the committed features: with the
    printed human-agent tau (1e-4) the listener stays near chance; with the recipe's (0.01)
    the team understands itself. Seed 0, one thread, on an AVX-512 CPU: 56% and 80% (the
    seeds 1 and 2: 51% and 74%, 49% and 77%). At 20,000 episodes, as this test was first,
    the printed tau reached 51% on one CPU and 58% on another: training's sums differ by
    CPU, and the shorter run left too little room between the two."""
    from agents import sweep

    context = sweep.load_context(None, None)
    recipe = teams.human_study_config(seed=0)
    assert recipe.tau == teams.HUMAN_STUDY_TAU == 0.01 and recipe.episodes == 50_000
    printed = replace(recipe, tau=1e-4)
    new, _ = sweep.run_team(recipe, context, trials=500)
    old, _ = sweep.run_team(printed, context, trials=500)
    assert old["self_in"] < 0.65 < new["self_in"]
    assert new["self_in"] - old["self_in"] >= 0.1
