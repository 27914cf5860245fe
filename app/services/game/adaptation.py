"""Adaptive partners: in a condition with ``adapt``, the agent's listener learns each
participant's words as they play.

After every round where the participant spoke, its feedback reveals the target picture;
the agent keeps that round as an exemplar: what its listener heard (the message token in
the team's channel, as logged in ``rounds.heard``) and the target picture's 10-D
features. In a later round each exemplar votes over the new pictures, for those that look
like its target picture, with a weight that falls off with the distance between what the
listener hears now and what it heard then; the team's own listener votes too, with a fixed
weight. So a participant's word that once named a picture comes to name pictures like it,
whatever the team's listener makes of the word (a word it never learned, a class it never
saw), while an unfamiliar message leaves the team's listener in charge::

    w_i = exp(-|heard - heard_i|^2 / (2 BANDWIDTH^2))                       (n,)
    q_ij = softmax_j(-|picture_j - picture_i|^2 / (2 PICTURE_SCALE^2))      (n, k)
    p = (PRIOR p_team + sum_i w_i q_i) / (PRIOR + sum_i w_i)                (k,)

This design was chosen by measurement (docs/game.md, *Adaptive partners*) over a few
gradient steps of the listener-grounding loss on a per-participant copy of the listener
(no gain in 30 rounds) and over translating a familiar message into the agent's own token
for the target (weaker with k > 2 and on held-out classes, where the team's speaker has no
token of its own).

The memory is a pure function of the participant's logged rounds, so it is rebuilt by
replaying them (``replay``) after a restart or in another worker; each worker keeps the
last participants' memories (``MEMORIES``) and reads only the rounds played since. Every
round of an adaptive condition logs the hash of the memory it was played with
(``rounds.adaptation_sha256``).
"""

from __future__ import annotations

import hashlib
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from difflib import SequenceMatcher

import numpy as np
from sqlalchemy import Table, bindparam, select
from sqlalchemy.orm import Session

from app.models import Condition, Participant, Round
from app.services.assets.lru import LruCache
from app.services.assets.resources import Resources

BANDWIDTH = 0.02
"""How near (in the channel's units) what the listener hears must be to an exemplar's
message to count as the same word. Sentence-BERT's 3-D PCA puts the ten label words at
least 0.16 apart but everyday words unrelated to the classes close together (ten such
words: median 0.14 apart, the closest 0.02), so the bandwidth is narrow."""
TEXT_WIDTH = 0.1
"""How fast an exemplar's weight falls as less of the message now is found in its message:
``exp(-(1 - contained) / TEXT_WIDTH)``. The message's letter trigrams all found again (the
same word in any case, a shortening of the description) weigh 1; four in five (a letter
dropped or doubled) 0.14; two in three ("a brown dog" after "a brown horse") 0.04, too
little against the team's vote for a word it understands."""
WORD_MATCH = 0.8
"""How alike the words of the message now must be, on average, to the words of an exemplar's
message for it to weigh 1: ``exp(-max(0, WORD_MATCH - spelled) / WORD_WIDTH)``, where
``spelled`` averages, over the message's uncommon words, the best ``difflib`` ratio with a
word of the exemplar's. One letter dropped, doubled or swapped in a word of five or six
letters keeps 0.8 to 0.92 of it ("lemn" and "lemmon": 0.8); two misspellings of different
words of the benchmark's rarely reach 0.73 ("bucket" and "ticket": 0.67, weight 0.01)."""
WORD_WIDTH = 0.03
"""How fast that weight falls below ``WORD_MATCH``: sharp, so that a caption sharing one
word of two with another class's ("a brown dog" after "a brown horse": 0.62) weighs
nothing."""
WORD_LENGTH = 5
"""Words shorter than this match only themselves: one letter apart, four-letter words are
often different words ("lorp" and "zorp")."""
COMMON = frozenset(
    [
        "a",
        "an",
        "the",
        "of",
        "on",
        "in",
        "at",
        "with",
        "and",
        "to",
        "is",
        "it",
        "its",
        "one",
        "this",
        "that",
        "some",
    ]
)
"""Words the spelling match ignores, so that captions do not match on them."""
PRIOR = 0.3
"""The team listener's vote, against 1 for an exemplar heard exactly again."""
PICTURE_SCALE = 8.0
"""Length scale of picture similarity in the raw 10-D features (the classifier's logits)."""
CACHED_PARTICIPANTS = 1024
"""Memories each worker keeps: at most 200 rounds of 13 numbers each, about 20 kB apiece."""

Played = tuple[str, Sequence[float] | None, str, str | None]
"""A played round as the memory learns it: role, what the listener heard, target image,
the participant's message."""

_R: Table = Round.__table__  # type: ignore[assignment]
_P: Table = Participant.__table__  # type: ignore[assignment]
_C: Table = Condition.__table__  # type: ignore[assignment]
_ADAPTIVE = (
    select(_C.c.adapt)
    .select_from(_P.join(_C, _C.c.id == _P.c.condition_id))
    .where(_P.c.id == bindparam("participant"))
)
_PLAYED = (
    select(_R.c.role, _R.c.heard, _R.c.target_image, _R.c.message)
    .where(
        _R.c.participant_id == bindparam("participant"),
        _R.c.index >= bindparam("start"),
        _R.c.index < bindparam("stop"),
    )
    .order_by(_R.c.index)
)


@dataclass(frozen=True)
class Memory:
    """One participant's exemplars, from their rounds before ``through``."""

    through: int
    """The rounds before this index are in the memory (those where the participant spoke)."""
    heard: np.ndarray
    """(n, c) what the listener heard in each exemplar round."""
    pictures: np.ndarray
    """(n, 10) the features of each exemplar round's target picture."""
    messages: tuple[str, ...] = ()
    """(n,) what the participant wrote in each exemplar round."""
    grams: tuple[Counter[str], ...] = ()
    """(n,) the letter trigrams of each message (``trigrams``), kept so as not to redo them."""
    words: tuple[tuple[str, ...], ...] = ()
    """(n,) the uncommon words of each message (``uncommon``), kept so as not to redo them."""

    @property
    def sha256(self) -> str:
        """The hash of the state: the exemplars and the design's parameters."""
        parameters = (BANDWIDTH, TEXT_WIDTH, WORD_MATCH, WORD_WIDTH, WORD_LENGTH, PRIOR)
        digest = hashlib.sha256(repr((*parameters, PICTURE_SCALE, sorted(COMMON))).encode())
        for array in (self.heard, self.pictures):
            digest.update(np.ascontiguousarray(array, dtype=np.float64).tobytes())
        digest.update(repr(self.messages).encode())
        return digest.hexdigest()

    def choose(
        self, message: str, heard: Sequence[float], pictures: np.ndarray, team: np.ndarray
    ) -> np.ndarray:
        """(k,) choice probabilities over the round's (k, 10) ``pictures``, given the
        participant's message, what the listener heard now and the (k,) probabilities of
        the team's own listener."""
        if not len(self.heard):
            return np.asarray(team, dtype=np.float64)
        return vote(self.weights(message, heard), self.pictures, pictures, team)

    def weights(self, message: str, heard: Sequence[float]) -> np.ndarray:
        """(n,) each exemplar's weight: the nearest of what the listener heard (the channel
        keeps the label words apart), of what the participant wrote (the text keeps any two
        words apart, and matches a word recased or cut from a phrase) and of how they
        spelled its words (a word misspelled another way)."""
        distance = ((self.heard - np.asarray(heard, dtype=np.float64)) ** 2).sum(axis=1)  # (n,)
        now = trigrams(message)
        found = np.array([contained(now, past) for past in self.grams])  # (n,)
        words = uncommon(message)
        alike = np.array([spelled(words, past) for past in self.words])  # (n,)
        by_words = np.where(alike > 0, np.exp(-np.maximum(0, WORD_MATCH - alike) / WORD_WIDTH), 0)
        by_text = np.maximum(np.exp(-(1 - found) / TEXT_WIDTH), by_words)
        return np.maximum(np.exp(-distance / (2 * BANDWIDTH**2)), by_text)

    def learned(self, rounds: Iterable[Played], res: Resources, through: int) -> Memory:
        """This memory with the played ``rounds`` learned, up to round ``through``."""
        spoken = [(h, t, m or "") for role, h, t, m in rounds if role == "speaker"]
        if not spoken:
            return Memory(through, self.heard, self.pictures, self.messages, self.grams, self.words)
        heard = np.asarray([h for h, _, _ in spoken], dtype=np.float64)
        pictures = res.image_features([t for _, t, _ in spoken]).astype(np.float64)
        if len(self.heard):
            heard = np.concatenate([self.heard, heard])
            pictures = np.concatenate([self.pictures, pictures])
        messages = tuple(m for _, _, m in spoken)
        grams = self.grams + tuple(trigrams(m) for m in messages)
        words = self.words + tuple(uncommon(m) for m in messages)
        return Memory(through, heard, pictures, self.messages + messages, grams, words)


def trigrams(text: str) -> Counter[str]:
    """The letter trigrams of each word of ``text``, case folded, the word padded by a space
    at each end (so "dax" has " da", "dax", "ax ").

    Example:
        >>> sorted(trigrams("Dax"))
        [' da', 'ax ', 'dax']
    """
    return Counter(
        padded[i : i + 3]
        for padded in (f" {word} " for word in text.casefold().split())
        for i in range(len(padded) - 2)
    )


def contained(now: Counter[str], past: Counter[str]) -> float:
    """The share of the trigrams of ``now`` that ``past`` has too, in [0, 1]. One-sided, so
    that a shortening of an earlier description ("fluffy" after "the fluffy white one")
    counts as found: people shorten their descriptions as they play."""
    total = sum(now.values())
    return sum((now & past).values()) / total if total else 0.0


def uncommon(text: str) -> tuple[str, ...]:
    """The words of ``text``, case folded, but the ``COMMON`` ones.

    Example:
        >>> uncommon("The Lemmon on a plate")
        ('lemmon', 'plate')
    """
    return tuple(word for word in text.casefold().split() if word not in COMMON)


def spelled(now: tuple[str, ...], past: tuple[str, ...]) -> float:
    """How alike the words ``now`` are to the words ``past``, in [0, 1]: for each word now,
    the best ``difflib`` ratio with a word past (1 for the same word; 0 between different
    words one of which is shorter than ``WORD_LENGTH``), averaged over the words now.
    One-sided, as ``contained`` is.

    Example:
        >>> round(spelled(("lemn",), ("lemmon",)), 2), spelled(("lorp",), ("zorp",))
        (0.8, 0.0)
    """
    if not now or not past:
        return 0.0
    return sum(_best(word, past) for word in now) / len(now)


def _best(word: str, past: tuple[str, ...]) -> float:
    if word in past:
        return 1.0
    best = 0.0
    for other in past:
        if max(len(word), len(other)) < WORD_LENGTH:
            continue
        match = SequenceMatcher(None, word, other)  # the bounds first: cheaper than ratio
        if match.real_quick_ratio() > best and match.quick_ratio() > best:
            best = max(best, match.ratio())
    return best


def vote(
    weights: np.ndarray, exemplars: np.ndarray, pictures: np.ndarray, team: np.ndarray
) -> np.ndarray:
    """(k,) choice probabilities: the team listener's (k,) ``team`` with weight ``PRIOR``
    and each of the (n, 10) ``exemplars``' target pictures with its (n,) ``weights``, voting
    for the (k, 10) ``pictures`` that look like it."""
    unlike = ((exemplars[:, None, :] - pictures[None]) ** 2).sum(axis=2)  # (n, k)
    votes = np.exp(-(unlike - unlike.min(axis=1, keepdims=True)) / (2 * PICTURE_SCALE**2))
    votes /= votes.sum(axis=1, keepdims=True)
    return (PRIOR * np.asarray(team) + weights @ votes) / (PRIOR + weights.sum())


EMPTY = Memory(0, np.empty((0, 0)), np.empty((0, 10)))


def replay(session: Session, participant_id: int, through: int, res: Resources) -> Memory:
    """The memory of rounds before ``through``, rebuilt from the rounds table."""
    return _extended(session, EMPTY, participant_id, through, res)


def _extended(
    session: Session, memory: Memory, participant_id: int, through: int, res: Resources
) -> Memory:
    params = {"participant": participant_id, "start": memory.through, "stop": through}
    rows = session.connection().execute(_PLAYED, params).all()
    return memory.learned(rows, res, through)


MEMORIES: LruCache[str, Memory] = LruCache(CACHED_PARTICIPANTS)
"""The last participants' memories, by participant token (ids can be reused, tokens not)."""
ADAPTIVE: LruCache[str, bool] = LruCache(4 * CACHED_PARTICIPANTS)
"""Whether each recent participant's condition adapts (fixed once they started)."""


def memory_before(
    session: Session, participant_id: int, token: str, index: int, res: Resources
) -> Memory | None:
    """The participant's memory for playing round ``index``; None in a static condition.

    From this worker's cache when it is up to date, else extended with the rounds played
    since (in another worker, or before a restart) from the rounds table.
    """
    if not _adaptive(session, participant_id, token):
        return None
    memory = MEMORIES.get(token)
    if memory is None or memory.through > index:  # a simultaneous submit of it won already
        memory = EMPTY
    if memory.through < index:
        memory = _extended(session, memory, participant_id, index, res)
        MEMORIES.put(token, memory)
    return memory


def remember(token: str, memory: Memory, played: Played, res: Resources) -> None:
    """Keep ``memory`` with the round just committed learned."""
    MEMORIES.put(token, memory.learned([played], res, memory.through + 1))


def _adaptive(session: Session, participant_id: int, token: str) -> bool:
    adaptive = ADAPTIVE.get(token)
    if adaptive is None:
        found = session.connection().execute(_ADAPTIVE, {"participant": participant_id})
        adaptive = bool(found.scalar())
        ADAPTIVE.put(token, adaptive)
    return adaptive
