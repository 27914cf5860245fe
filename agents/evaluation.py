"""The paper's evaluation protocol for reference-game teams (section 6.1).

Six conditions of 500 trials each, on test-split images, with no channel noise:

    Label In / Out    the message is the team's encoding of the target class's label
                      (its label embedding through the team's lexicon map; one-hot teams:
                      the one-hot class label)
    Self In / Out     the message is the team's own speaker's greedy message
    Caption In / Out  the message encodes a random caption of the target's class from a
                      ``class,text`` CSV the caller gives (not for one-hot teams)

"In" draws target and distractor from the 8 training classes, "Out" from the 2 held-out
classes (one animal, one vehicle). The score is listener accuracy (the paper's "Out"
columns equal mean reward, as a wrong pick there always crosses groups); mean reward is
recorded beside it. Trial ``i`` of a condition uses the evaluation seed, so every team is
tested on the same trials. ``binary`` conditions use the words "animal"/"vehicle" as the
label (the appendix's binary rows).

Each trial is recorded as an :class:`Interaction`, the one record that evaluation,
logging and the service's stored trials share.
"""

from __future__ import annotations

import csv
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from agents import data, methods
from agents.envs.reference import ClassSampler, reward_matrix
from agents.errors import DataError
from agents.team import Team

TRIALS = 500
CONDITIONS: tuple[str, ...] = (
    "label_in",
    "label_out",
    "self_in",
    "self_out",
    "caption_in",
    "caption_out",
)


@dataclass(frozen=True)
class Interaction:
    """One reference-game trial: who saw what, what was said, and what was chosen."""

    target: int
    """Class index of the target image."""
    distractor: int
    """Class index of the distractor image."""
    target_slot: int
    """Where the target was shown: 0 or 1."""
    candidates: tuple[str, str]
    """Image ids in slot order (e.g. "test-00042"), or feature-row labels."""
    message: tuple[float, ...]
    """What the speaker (or the label / caption) sent, (c,)."""
    noisy_message: tuple[float, ...]
    """What the listener received, (c,)."""
    choice: int
    """The listener's pick: 0 or 1."""
    reward: float
    """R[target class, picked class]."""

    @property
    def correct(self) -> bool:
        return self.choice == self.target_slot


def load_captions(path: Path) -> dict[int, list[str]]:
    """Read a ``class,text`` CSV (class = CIFAR-10 name or paper label) -> texts per class."""
    from agents import language

    names = {name: i for i, name in enumerate(data.CLASSES)}
    names.update({label: i for i, label in enumerate(language.LABELS)})
    captions: dict[int, list[str]] = {}
    try:
        with Path(path).open(newline="", encoding="utf-8") as handle:
            reader = csv.DictReader(handle)
            if reader.fieldnames is None or {"class", "text"} - set(reader.fieldnames):
                raise DataError(f"{path} must have the header 'class,text'")
            for line, row in enumerate(reader, start=2):
                cls, text = (row["class"] or "").strip(), (row["text"] or "").strip()
                if cls not in names:
                    raise DataError(f"{path}:{line}: unknown class {cls!r}")
                if not text:
                    raise DataError(f"{path}:{line}: empty caption")
                captions.setdefault(names[cls], []).append(text)
    except FileNotFoundError:
        raise DataError(f"caption file {path} does not exist") from None
    except (IsADirectoryError, UnicodeDecodeError) as exc:
        raise DataError(f"caption file {path} is not a UTF-8 CSV file ({exc})") from None
    return captions


@dataclass(frozen=True)
class Trials:
    """A batch of trials: targets, distractors and their order, as test-split rows."""

    target: np.ndarray  # (n,) row indices
    distractor: np.ndarray  # (n,)
    target_slot: np.ndarray  # (n,) 0 or 1

    def slots(self) -> np.ndarray:
        """(n, 2) row indices in slot order."""
        first = np.where(self.target_slot == 0, self.target, self.distractor)
        second = np.where(self.target_slot == 0, self.distractor, self.target)
        return np.stack([first, second], axis=1)


def draw_trials(labels: np.ndarray, classes: tuple[int, ...], n: int, seed: int) -> Trials:
    """``n`` (target, distractor of another class, order) triples from the given classes."""
    generator = torch.Generator().manual_seed(seed)
    sampler = ClassSampler(torch.as_tensor(labels, dtype=torch.long), classes)
    target, distractor = sampler.pairs(n, generator)
    slot = torch.randint(2, (n,), generator=generator)
    return Trials(target.numpy(), distractor.numpy(), slot.numpy())


def play(
    team: Team,
    features: np.ndarray,
    labels: np.ndarray,
    trials: Trials,
    messages: np.ndarray,
    noise: float = 0.0,
    seed: int = 0,
) -> list[Interaction]:
    """Let the team's listener choose, for given messages (n, c); returns the records."""
    slots = trials.slots()  # (n, 2)
    rng = np.random.default_rng(seed)
    noisy = messages + noise * rng.standard_normal(messages.shape).astype(np.float32)
    probs = team.listen(noisy, features[slots])  # (n, 2)
    choice = probs.argmax(axis=1)
    rewards = reward_matrix("paper").numpy()
    picked = slots[np.arange(len(choice)), choice]
    return [
        Interaction(
            target=int(labels[trials.target[i]]),
            distractor=int(labels[trials.distractor[i]]),
            target_slot=int(trials.target_slot[i]),
            candidates=(f"test-{slots[i, 0]:05d}", f"test-{slots[i, 1]:05d}"),
            message=tuple(float(v) for v in messages[i]),
            noisy_message=tuple(float(v) for v in noisy[i]),
            choice=int(choice[i]),
            reward=float(rewards[labels[trials.target[i]], labels[picked[i]]]),
        )
        for i in range(len(choice))
    ]


def accuracy(records: list[Interaction]) -> float:
    """Fraction of correct picks."""
    return float(np.mean([r.correct for r in records])) if records else float("nan")


def accuracy_by_pair_group(records: list[Interaction]) -> dict[str, float]:
    """Accuracy on the trials whose target and distractor lie in different groups (animal
    vs vehicle: the only pairs the paper's human study shows) and in the same group."""
    across = [r for r in records if data.is_vehicle(r.target) != data.is_vehicle(r.distractor)]
    within = [r for r in records if data.is_vehicle(r.target) == data.is_vehicle(r.distractor)]
    return {"across": accuracy(across), "within": accuracy(within)}


def self_accuracy_by_pair_group(
    team: Team, features: np.ndarray, labels: np.ndarray, trials: int = TRIALS, seed: int = 0
) -> dict[str, float]:
    """Self accuracy over all ten classes, split by :func:`accuracy_by_pair_group`, for a
    team trained on all classes (the human-study models)."""
    batch = draw_trials(labels, tuple(range(len(data.CLASSES))), trials, seed)
    records = play(team, features, labels, batch, team.speak(features[batch.target]))
    return {"all": accuracy(records), **accuracy_by_pair_group(records)}


def evaluate(
    team: Team,
    features: np.ndarray,
    labels: np.ndarray,
    captions: dict[int, list[str]] | None = None,
    embed: Callable[[list[str]], np.ndarray] | None = None,
    trials: int = TRIALS,
    seed: int = 0,
) -> dict[str, float]:
    """Run every condition that applies to the team; returns accuracy (and reward) each.

    Args:
        features: (n, 10) raw test features; labels: (n,) classes.
        captions: texts per class index (from :func:`load_captions`); Caption rows need it.
        embed: the team's language embedder's ``embed`` (texts -> (n, 3)); needed for
            the Label, binary and Caption rows of bert/hand teams.
        trials: trials per condition (the paper's 500).
        seed: seeds the trials and the caption choice.

    Returns: {"label_in": acc, "label_in_reward": mean reward, ...}; conditions that do
        not apply (Out for a team with no holdout, Caption for one-hot) are absent.
    """
    return scores(play_conditions(team, features, labels, captions, embed, trials, seed))


def play_conditions(
    team: Team,
    features: np.ndarray,
    labels: np.ndarray,
    captions: dict[int, list[str]] | None = None,
    embed: Callable[[list[str]], np.ndarray] | None = None,
    trials: int = TRIALS,
    seed: int = 0,
) -> dict[str, list[Interaction]]:
    """:func:`evaluate`'s trials, played: each condition's records, keyed as its scores
    ("self_in", "caption_out", ...), for a caller that needs more than the means."""
    label_messages = _label_messages(team, embed)
    played: dict[str, list[Interaction]] = {}
    for split, classes in _splits(team).items():
        batch = draw_trials(labels, classes, trials, seed)
        target_classes = labels[batch.target]
        sources: dict[str, np.ndarray | None] = {
            "self": team.speak(features[batch.target]),
            "label": label_messages[target_classes] if label_messages is not None else None,
            "caption": _caption_messages(team, captions, embed, target_classes, seed),
            "binary": _binary_messages(team, embed, target_classes),
        }
        for source, messages in sources.items():
            if messages is not None:
                played[f"{source}_{split}"] = play(team, features, labels, batch, messages)
    return played


def scores(played: dict[str, list[Interaction]]) -> dict[str, float]:
    """Each condition's accuracy and mean reward: {"label_in": acc, "label_in_reward": r}."""
    results: dict[str, float] = {}
    for condition, records in played.items():
        results[condition] = accuracy(records)
        results[f"{condition}_reward"] = float(np.mean([r.reward for r in records]))
    return results


def _splits(team: Team) -> dict[str, tuple[int, ...]]:
    """The classes of "in" (seen in training) and "out" (held out), where 2 or more."""
    holdout = tuple(data.CLASSES.index(c) for c in team.holdout) if team.holdout else ()
    seen = tuple(i for i in range(len(data.CLASSES)) if i not in holdout)
    return {split: c for split, c in (("in", seen), ("out", holdout)) if len(c) >= 2}


def caption_sent(
    captions: dict[int, list[str]], records: list[Interaction], seed: int = 0
) -> list[tuple[int, int]]:
    """Per record of a Caption condition that :func:`play_conditions` played with ``seed``,
    the caption it sent, as (class, index in ``captions[class]``): whose caption it was."""
    return _caption_choices(captions, np.array([r.target for r in records]), seed)


def _caption_choices(
    captions: dict[int, list[str]], target_classes: np.ndarray, seed: int
) -> list[tuple[int, int]]:
    """Per trial, the caption drawn for its target: (class, index in captions[class])."""
    rng = np.random.default_rng(seed)
    return [(int(c), int(rng.integers(len(captions[int(c)])))) for c in target_classes]


def _label_messages(
    team: Team, embed: Callable[[list[str]], np.ndarray] | None
) -> np.ndarray | None:
    """(10, c) the message for each class label, or None if the team cannot take one."""
    if methods.method(team.method).head == "one-hot":  # its labels are the class indices
        return np.eye(team.comm_dim, dtype=np.float32)
    if team.lexicon is None or embed is None:
        return None
    from agents import language

    return team.language_messages(embed(list(language.LABELS)))


def _caption_messages(
    team: Team,
    captions: dict[int, list[str]] | None,
    embed: Callable[[list[str]], np.ndarray] | None,
    target_classes: np.ndarray,
    seed: int,
) -> np.ndarray | None:
    if captions is None or embed is None or team.lexicon is None or team.embedder != "bert":
        return None
    missing = sorted({data.CLASSES[c] for c in target_classes if c not in captions})
    if missing:
        raise ValueError(f"the caption file has no caption of class {', '.join(missing)}")
    texts = [captions[c][i] for c, i in _caption_choices(captions, target_classes, seed)]
    unique = sorted(set(texts))
    vectors = dict(zip(unique, embed(unique)))
    return team.language_messages(np.stack([vectors[t] for t in texts]))


def _binary_messages(
    team: Team, embed: Callable[[list[str]], np.ndarray] | None, target_classes: np.ndarray
) -> np.ndarray | None:
    if embed is None or team.lexicon is None or team.embedder != "bert":
        return None
    words = team.language_messages(embed(["animal", "vehicle"]))  # (2, c)
    vehicle = np.array([data.is_vehicle(int(c)) for c in target_classes], dtype=int)
    return words[vehicle]
