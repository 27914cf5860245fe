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
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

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
PRIOR = 0.3
"""The team listener's vote, against 1 for an exemplar heard exactly again."""
PICTURE_SCALE = 8.0
"""Length scale of picture similarity in the raw 10-D features (the classifier's logits)."""
CACHED_PARTICIPANTS = 1024
"""Memories each worker keeps: at most 200 rounds of 13 numbers each, about 20 kB apiece."""

Played = tuple[str, Sequence[float] | None, str]
"""A played round as the memory learns it: role, what the listener heard, target image."""

_R: Table = Round.__table__  # type: ignore[assignment]
_P: Table = Participant.__table__  # type: ignore[assignment]
_C: Table = Condition.__table__  # type: ignore[assignment]
_ADAPTIVE = (
    select(_C.c.adapt)
    .select_from(_P.join(_C, _C.c.id == _P.c.condition_id))
    .where(_P.c.id == bindparam("participant"))
)
_PLAYED = (
    select(_R.c.role, _R.c.heard, _R.c.target_image)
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

    @property
    def sha256(self) -> str:
        """The hash of the state: the exemplars and the design's parameters."""
        digest = hashlib.sha256(repr((BANDWIDTH, PRIOR, PICTURE_SCALE)).encode())
        for array in (self.heard, self.pictures):
            digest.update(np.ascontiguousarray(array, dtype=np.float64).tobytes())
        return digest.hexdigest()

    def choose(self, heard: Sequence[float], pictures: np.ndarray, team: np.ndarray) -> np.ndarray:
        """(k,) choice probabilities over the round's (k, 10) ``pictures``, given what the
        listener heard now and the (k,) probabilities of the team's own listener."""
        if not len(self.heard):
            return np.asarray(team, dtype=np.float64)
        distance = ((self.heard - np.asarray(heard, dtype=np.float64)) ** 2).sum(axis=1)  # (n,)
        weights = np.exp(-distance / (2 * BANDWIDTH**2))
        unlike = ((self.pictures[:, None, :] - pictures[None]) ** 2).sum(axis=2)  # (n, k)
        votes = np.exp(-(unlike - unlike.min(axis=1, keepdims=True)) / (2 * PICTURE_SCALE**2))
        votes /= votes.sum(axis=1, keepdims=True)
        return (PRIOR * np.asarray(team) + weights @ votes) / (PRIOR + weights.sum())

    def learned(self, rounds: Iterable[Played], res: Resources, through: int) -> Memory:
        """This memory with the played ``rounds`` learned, up to round ``through``."""
        spoken = [(heard, target) for role, heard, target in rounds if role == "speaker"]
        if not spoken:
            return Memory(through, self.heard, self.pictures)
        heard = np.asarray([h for h, _ in spoken], dtype=np.float64)
        pictures = res.image_features([t for _, t in spoken]).astype(np.float64)
        if len(self.heard):
            heard = np.concatenate([self.heard, heard])
            pictures = np.concatenate([self.pictures, pictures])
        return Memory(through, heard, pictures)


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
