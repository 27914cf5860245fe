"""The evaluation protocol: captions files, trial draws, conditions, interaction records."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from synthetic_features import clustered

from agents import data, evaluation
from agents import team as teams
from agents.errors import DataError

CAPTIONS = Path(__file__).resolve().parent.parent / "data" / "captions.csv"


@pytest.fixture(scope="module")
def onehot_team() -> teams.Team:
    features, labels = clustered()
    cfg = teams.TeamConfig(method="onehot", holdout=("dog", "ship"), episodes=200)
    return teams.train_team(cfg, features, labels).team


def test_the_shipped_caption_file_has_every_class() -> None:
    captions = evaluation.load_captions(CAPTIONS)
    assert sorted(captions) == list(range(10))
    assert all(len(texts) == 3 for texts in captions.values())


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("label,caption\ncat,a cat\n", "header 'class,text'"),
        ("class,text\nunicorn,a horse with a horn\n", "unknown class 'unicorn'"),
        ("class,text\ncat,\n", "empty caption"),
    ],
)
def test_bad_caption_files_are_refused(tmp_path: Path, content: str, message: str) -> None:
    path = tmp_path / "captions.csv"
    path.write_text(content)
    with pytest.raises(DataError, match=message):
        evaluation.load_captions(path)
    with pytest.raises(DataError, match="does not exist"):
        evaluation.load_captions(tmp_path / "missing.csv")


def test_out_trials_use_only_the_held_out_classes() -> None:
    _, labels = clustered()
    held = (data.CLASSES.index("dog"), data.CLASSES.index("ship"))
    trials = evaluation.draw_trials(labels, held, 500, seed=0)
    assert set(labels[trials.target]) | set(labels[trials.distractor]) == set(held)
    assert (labels[trials.target] != labels[trials.distractor]).all()
    assert 0.4 < trials.target_slot.mean() < 0.6
    again = evaluation.draw_trials(labels, held, 500, seed=0)
    assert np.array_equal(trials.target, again.target)  # every team sees the same trials


def test_onehot_teams_get_label_and_self_rows_only(onehot_team: teams.Team) -> None:
    features, labels = clustered(seed=1)
    results = evaluation.evaluate(onehot_team, features, labels, trials=100)
    accuracies = {k for k in results if not k.endswith("_reward")}
    assert accuracies == {"label_in", "label_out", "self_in", "self_out"}
    assert all(0 <= v <= 1 for v in results.values())
    # Out trials always cross groups, so a wrong pick earns 0 and reward equals accuracy.
    assert results["self_out_reward"] == pytest.approx(results["self_out"])


def test_interactions_record_the_trial(onehot_team: teams.Team) -> None:
    features, labels = clustered(seed=2)
    trials = evaluation.draw_trials(labels, tuple(range(10)), 50, seed=3)
    messages = onehot_team.speak(features[trials.target])
    records = evaluation.play(onehot_team, features, labels, trials, messages, noise=0.1)
    assert len(records) == 50
    record = records[0]
    assert record.message != record.noisy_message and len(record.message) == 10
    assert record.correct == (record.choice == record.target_slot)
    assert record.reward == (1.0 if record.correct else record.reward)
    assert record.candidates[record.target_slot] == f"test-{trials.target[0]:05d}"
    assert evaluation.accuracy(records) == np.mean([r.correct for r in records])


@pytest.mark.slow
def test_bert_teams_read_labels_captions_and_binary_words() -> None:
    from agents import language

    embedder = language.load_embedder("bert")
    features, labels = clustered()
    cfg = teams.TeamConfig(method="proto-bert", holdout=("cat", "truck"), episodes=200)
    team = teams.train_team(cfg, features, labels, language.label_tokens(embedder)).team
    captions = evaluation.load_captions(CAPTIONS)
    results = evaluation.evaluate(team, features, labels, captions, embedder.embed, trials=50)
    for row in ("label", "self", "caption", "binary"):
        assert {f"{row}_in", f"{row}_out"} <= set(results)


def _record(target: int, distractor: int, correct: bool) -> evaluation.Interaction:
    return evaluation.Interaction(target, distractor, 0, ("a", "b"), (0.5,), (0.5,), 1 - correct, 0)


def test_pair_groups_split_animal_vehicle_pairs_from_same_group_pairs() -> None:
    cat, dog, truck = (data.CLASSES.index(c) for c in ("cat", "dog", "truck"))
    records = [
        _record(cat, truck, True),
        _record(truck, dog, True),
        _record(cat, dog, False),
        _record(dog, cat, True),
    ]
    assert evaluation.accuracy_by_pair_group(records) == {"across": 1.0, "within": 0.5}
    assert np.isnan(evaluation.accuracy_by_pair_group(records[:2])["within"])


def test_the_committed_maddpg_human_study_team_names_only_the_group() -> None:
    """Issue 20's measured reason: the MADDPG human-study team tells an animal from a
    vehicle but picks near chance between two animals or two vehicles."""
    from agents import features

    test = features.load_features()
    team = teams.load_team("teams/proto-free-all-s0")
    split = evaluation.self_accuracy_by_pair_group(team, test.test, test.test_labels, 2000)
    assert split["across"] > 0.9 and split["within"] < 0.65
    assert split["across"] > split["all"] > split["within"]
