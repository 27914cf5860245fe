"""Adaptive partners on vocabularies the design was not tuned on (issue 32).

Simulated people speak to a committed team's listener, each with a vocabulary of its own
kind: everyday words unrelated to the classes, nonsense syllables, descriptions that
shorten over the rounds, misspelled words in varied case, the class name mixed with a
private word, and (the control) ordinary captions. Each plays ``--rounds`` rounds of k
pictures (a target and k - 1 distractors of other classes, drawn at random from the
committed test-split features) with the static listener and with adaptive ones, in process
through the functions the service plays with (``play.listen``, ``play.adapted``,
``adaptation.Memory``) and the real Sentence-BERT; the static and adaptive listeners of a
person hear the same messages about the same pictures.

Prints accuracy per block of ``--block`` rounds and the first round after which the
accuracy over a window of ``WINDOW`` rounds (all people) reaches 0.8.

    python bench/adaptive_vocabularies.py [--k 2 4] [--people 12] [--rounds 30] \\
        [--spaces static shipped heard sbert@0.1 chars@0.1 contained@0.1]
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from agents import data  # noqa: E402
from app.config import Settings  # noqa: E402
from app.services.assets.resources import Resources  # noqa: E402
from app.services.game import adaptation, play  # noqa: E402
from app.services.participation.runs import TrialContent  # noqa: E402

TEAM = "teams/proto-bert-direct-cat-truck-s0"
WINDOW = 5
"""Rounds per window when finding where the accuracy passes 0.8."""

EVERYDAY = [
    "kettle",
    "piano",
    "lantern",
    "carpet",
    "pillow",
    "scissors",
    "compass",
    "blanket",
    "marble",
    "thimble",
    "button",
    "zipper",
    "teapot",
    "ribbon",
]
"""Everyday objects unrelated to the classes (none of the tests' words)."""
NONSENSE = [
    "dax",
    "wug",
    "blicket",
    "toma",
    "fep",
    "zorp",
    "kiki",
    "mib",
    "lorp",
    "gazzer",
    "tufa",
    "pilk",
]
"""Made-up syllables, as in word-learning studies."""
SPELLED = [
    "lemon",
    "guitar",
    "bucket",
    "ticket",
    "saucer",
    "pepper",
    "wallet",
    "hammer",
    "pickle",
    "mitten",
    "tulip",
]
"""Words the misspelling speaker writes (misspelled, in varied case)."""
PHRASES = (
    ("the fluffy white one on grass", "fluffy white", "fluffy"),
    ("the blurry thing near the corner", "blurry corner", "blurry"),
    ("the dark one with stripes", "dark stripes", "stripes"),
    ("a shiny object in bright sunlight", "shiny sunlight", "shiny"),
    ("the small spot in the middle", "small spot", "spot"),
    ("the one that looks very orange", "very orange", "orange"),
    ("greyish shape on a pale background", "greyish shape", "greyish"),
    ("the tall thing leaning to the left", "tall leaning", "leaning"),
    ("lots of green around the edges", "green edges", "green"),
    ("the crowded one full of detail", "crowded detail", "crowded"),
    ("the one with the red patch", "red patch", "patch"),
)
"""Descriptions of 4-6 words, their 2-3 word and 1 word shortenings (any class's picture)."""

Speaker = Callable[[str, int, np.random.Generator], str]
"""(target class, round, rng) -> the message."""


def private(words: list[str] | tuple[str, ...], rng: np.random.Generator) -> dict[str, str]:
    """One of ``words`` per class, a different draw per person."""
    chosen = rng.choice(len(words), size=len(data.CLASSES), replace=False)
    return {c: str(words[int(i)]) for c, i in zip(data.CLASSES, chosen, strict=True)}


def misspelled(word: str, rng: np.random.Generator) -> str:
    """``word`` with one letter dropped, doubled or swapped half the time, in a random case."""
    i = int(rng.integers(1, len(word) - 1))
    edit = int(rng.integers(6))
    if edit == 0:
        word = word[:i] + word[i + 1 :]
    elif edit == 1:
        word = word[:i] + word[i] + word[i:]
    elif edit == 2:
        word = word[: i - 1] + word[i] + word[i - 1] + word[i + 1 :]
    case = int(rng.integers(3))
    return word.upper() if case == 0 else word.capitalize() if case == 1 else word


def speakers(captions: dict[str, list[str]], rounds: int) -> dict[str, Callable[..., Speaker]]:
    """For each vocabulary kind: rng (a person) -> that person's speaker."""

    def everyday(rng: np.random.Generator) -> Speaker:
        words = private(EVERYDAY, rng)
        return lambda c, r, g: words[c]

    def nonsense(rng: np.random.Generator) -> Speaker:
        words = private(NONSENSE, rng)
        return lambda c, r, g: words[c]

    def shortening(rng: np.random.Generator) -> Speaker:
        phrases = private(list(range(len(PHRASES))), rng)  # type: ignore[arg-type]
        return lambda c, r, g: PHRASES[int(phrases[c])][min(2, 3 * r // rounds)]

    def misspellings(rng: np.random.Generator) -> Speaker:
        words = private(SPELLED, rng)
        return lambda c, r, g: misspelled(words[c], g)

    def mixed(rng: np.random.Generator) -> Speaker:
        words = private(EVERYDAY, rng)
        return lambda c, r, g: c if g.random() < 0.5 else words[c]

    def ordinary(rng: np.random.Generator) -> Speaker:
        return lambda c, r, g: str(g.choice(captions[c]))

    return {
        "everyday words": everyday,
        "nonsense syllables": nonsense,
        "shortening descriptions": shortening,
        "misspellings, case": misspellings,
        "class name + private word": mixed,
        "ordinary captions": ordinary,
    }


def load_resources(folder: Path) -> Resources:
    """The service's resources on the committed features, language PCA and one team."""
    models = REPO / "models"
    (folder / "teams").mkdir()
    for name in ("features", "language"):
        (folder / name).symlink_to(models / name)
    (folder / TEAM).symlink_to(models / TEAM)
    return Resources.load(Settings(models_dir=folder, data_dir=folder))


def trial(image_ids: list[str]) -> TrialContent:
    none = dict.fromkeys(("target_image", "target_class", "check_word", "labelled_tokens"))
    more = dict.fromkeys(("token", "role", "words", "team_id", "team_sha256", "pca_version"))
    return TrialContent(0, "", False, image_ids, [], **none, **more)


def play_person(
    res: Resources, speak: Speaker, k: int, rounds: int, rng: np.random.Generator
) -> list[tuple[str, play.Heard, list[str], int]]:
    """One person's rounds: message, what the team heard, the pictures, the target's place."""
    _, labels = res.image_features_table("test")
    by_class = [np.nonzero(labels == c)[0] for c in range(len(data.CLASSES))]
    team = res.teams[TEAM]
    played = []
    for number in range(rounds):
        classes = [int(c) for c in rng.choice(len(data.CLASSES), size=k, replace=False)]
        ids = [f"test-{int(rng.choice(by_class[c])):05d}" for c in classes]
        target = int(rng.integers(k))
        message = speak(data.CLASSES[classes[target]], number, rng)
        names = [data.CLASSES[c] for c in classes]
        heard = play.listen(res, team, message, trial(ids), names, np.zeros(team.comm_dim))
        played.append((message, heard, ids, target))
    return played


Space = Callable[[Resources, list[tuple[str, play.Heard, list[str], int]]], list[bool]]


def static(res: Resources, played: list) -> list[bool]:
    return [int(np.argmax(h.probabilities)) == t for _, h, _, t in played]


def shipped(res: Resources, played: list) -> list[bool]:
    """The service's memory, learning each round after it is played."""
    memory, correct = adaptation.EMPTY, []
    for number, (message, heard, ids, target) in enumerate(played):
        chosen = play.adapted(heard, memory, trial(ids), res)
        correct.append(int(np.argmax(chosen.probabilities)) == target)
        memory = memory.learned([("speaker", heard.heard, ids[target], message)], res, number + 1)
    return correct


Weigh = Callable[[list, tuple], np.ndarray]
"""(past rounds, this round) -> (n,) the past rounds' weights."""


def kernel(weigh: Weigh) -> Space:
    """An exemplar memory whose weights are ``weigh``'s, voting as the shipped one does."""

    def space(res: Resources, played: list) -> list[bool]:
        correct = []
        for number, (_message, heard, ids, target) in enumerate(played):
            pictures = res.image_features(ids).astype(np.float64)
            past = played[:number]
            team = np.asarray(heard.probabilities)
            if past:
                exemplars = res.image_features([i[t] for _, _, i, t in past]).astype(np.float64)
                weights = weigh(past, played[number])
                team = adaptation.vote(weights, exemplars, pictures, team)
            correct.append(int(np.argmax(team)) == target)
        return correct

    return space


def spaces(res: Resources) -> Callable[[str], Space]:
    """The listeners by name: static, shipped, or ``KIND@WIDTH`` (an alternative memory)."""
    encoder = res.embedder().encoder
    encoded: dict[str, np.ndarray] = {}

    def unit(text: str) -> np.ndarray:
        if text not in encoded:
            (vector,) = encoder.encode([text])
            encoded[text] = vector / np.linalg.norm(vector)
        return encoded[text]

    def grams(text: str) -> dict[str, float]:
        counts: dict[str, float] = {}
        for word in text.casefold().split():
            padded = f" {word} "
            for i in range(len(padded) - 2):
                counts[padded[i : i + 3]] = counts.get(padded[i : i + 3], 0) + 1
        return counts

    def cosine(a: dict[str, float], b: dict[str, float]) -> float:
        dot = sum(v * b.get(g, 0.0) for g, v in a.items())
        return dot / (sum(v * v for v in a.values()) * sum(v * v for v in b.values())) ** 0.5

    def contained(now: dict[str, float], past: dict[str, float]) -> float:
        return sum(min(v, past.get(g, 0.0)) for g, v in now.items()) / sum(now.values())

    similarities: dict[str, Callable[[list[str], str], np.ndarray]] = {
        "contained": lambda past, now: np.array(
            [adaptation.contained(adaptation.trigrams(now), adaptation.trigrams(m)) for m in past]
        ),
        "sbert": lambda past, now: np.array([unit(m) @ unit(now) for m in past]),
        "chars": lambda past, now: np.array([cosine(grams(m), grams(now)) for m in past]),
        "contain": lambda past, now: np.array([contained(grams(now), grams(m)) for m in past]),
    }
    similarities.pop("contain")
    similarities["both"] = lambda past, now: np.maximum(
        similarities["sbert"](past, now), similarities["chars"](past, now)
    )

    def named(name: str) -> Space:
        if name in ("static", "shipped"):
            return static if name == "static" else shipped
        if name == "heard":  # issue 19's memory: the 3-D token heard, bandwidth 0.02
            return kernel(lambda past, now: heard_kernel([p[1].heard for p in past], now[1].heard))
        if "^" in name:  # a power of the similarity: 0 for messages with nothing in common
            kind, _, power = name.partition("^")
            return kernel(lambda past, now: texts(similarities[kind], past, now) ** float(power))
        kind, _, width = name.partition("@")
        similar = similarities[kind]
        return kernel(lambda past, now: np.exp(-(1 - texts(similar, past, now)) / float(width)))

    return named


def texts(similar: Callable[[list[str], str], np.ndarray], past: list, now: tuple) -> np.ndarray:
    return similar([m for m, *_ in past], now[0])


def heard_kernel(past: list[list[float]], now: list[float]) -> np.ndarray:
    distance = ((np.asarray(past) - np.asarray(now)) ** 2).sum(axis=1)
    return np.exp(-distance / (2 * 0.02**2))


def first_pass(correct: np.ndarray) -> str:
    """The first round (from 1) that ends a window of ``WINDOW`` rounds at or above 0.8."""
    means = np.convolve(correct.mean(axis=0), np.ones(WINDOW) / WINDOW, mode="valid")
    passed = np.nonzero(means >= 0.8)[0]
    return str(int(passed[0]) + WINDOW) if len(passed) else "never"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--k", type=int, nargs="+", default=[2, 4])
    parser.add_argument("--people", type=int, default=12)
    parser.add_argument("--rounds", type=int, default=30)
    parser.add_argument("--block", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--spaces", nargs="+", default=["static", "shipped"])
    parser.add_argument("--vocabularies", nargs="+")
    args = parser.parse_args(argv)
    with open(REPO / "bench/data/captions-test.csv", newline="") as f:
        captions: dict[str, list[str]] = {}
        for row in csv.DictReader(f):
            captions.setdefault(row["class"], []).append(row["text"])
    with tempfile.TemporaryDirectory() as folder:
        res = load_resources(Path(folder))
        known = spaces(res)
        kinds = speakers(captions, args.rounds)
        print(f"team {TEAM}; {args.people} people, {args.rounds} rounds; blocks of {args.block}")
        print("| vocabulary | k | listener | accuracy per block | passes 0.8 after |")
        print("|---|---|---|---|---|")
        for name, kind in kinds.items():
            if args.vocabularies and name not in args.vocabularies:
                continue
            for k in args.k:
                games = []
                for person in range(args.people):
                    rng = np.random.default_rng([args.seed, k, person, len(name)])
                    games.append(play_person(res, kind(rng), k, args.rounds, rng))
                for space in args.spaces:
                    correct = np.array([known(space)(res, g) for g in games], dtype=float)
                    blocks = correct.reshape(args.people, -1, args.block).mean(axis=(0, 2))
                    shown = " ".join(f"{b:.2f}" for b in blocks)
                    print(f"| {name} | {k} | {space} | {shown} | {first_pass(correct)} |")
                    sys.stdout.flush()


if __name__ == "__main__":
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    main()
