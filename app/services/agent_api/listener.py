"""The zero-shot listener: caption -> language token -> a team's lexicon -> its listener.

The token is the caption's embedding by the team's own language embedder (Sentence-BERT
+ the fixed 3-D PCA for bert teams, the paper's table for hand teams); the team's
lexicon maps it into its channel, and its listener scores the two candidate images.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Hashable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
from fastapi.concurrency import run_in_threadpool

from agents import data, methods
from app.services.agent_api.disclosure import Access
from app.services.assets.batching import FollowUp
from app.services.assets.resources import TEAMS_FIX, Resources
from app.services.errors import Invalid, NotFound, Unavailable
from app.services.game.play import reads_language
from app.services.text.plain import plain_text

log = logging.getLogger(__name__)

# A listener call is a few tiny torch ops; dozens of request threads running them at once
# spend most of their time fighting over the GIL and torch's thread pool, and starve the
# caption encoder. Sentence-BERT teams listen on the caption batcher's thread; the others
# one at a time.
_LISTEN_ONE_AT_A_TIME = threading.Lock()


@dataclass(frozen=True)
class Prediction:
    choice: str
    probabilities: list[float]
    token: list[float] | None
    """The caption's language token; None where the client may not see language tokens."""
    team: str


def default_rank(team: Any) -> tuple[bool, bool, bool]:
    """Why one team is a better default listener than another, most important first.

    The direct trainer's teams understand unseen captions far better than MADDPG's
    (docs/results.md, "The direct trainer"), a team trained on all ten classes has seen
    every class a caption may name, and prototype tokens are the paper's method.
    """
    return (
        team.config.get("trainer") == "direct",
        team.holdout is None,
        methods.method(team.method).head == "lexicon-prototype",
    )


def pick_team(res: Resources, team_id: str | None, access: Access) -> Any:
    """The named team, the configured default, or the best-ranked team that reads language
    among those ``access`` allows.

    Raises: NotFound for an unknown team or one ``access`` withholds (the configured default
        too); Unavailable when no team reads language; Invalid for a team that cannot read.
    """
    if team_id or res.settings.default_team:
        team_id = team_id or res.settings.default_team
        access.check_team(team_id)
        team = res.team(team_id)
    else:
        readers = [
            t
            for t in res.teams.values()
            if reads_language(t) and t.embedder == "bert" and access.allows_team(t.id)
        ]
        if not readers:
            raise Unavailable(
                f"no registered team that this client may use reads language "
                f"({', '.join(methods.reading('bert'))}): run `{TEAMS_FIX}` or name a team"
            )
        team = max(readers, key=default_rank)
    if not reads_language(team):
        raise Invalid(
            f"team {team.id!r} ({team.method}) has no language channel; use a "
            f"{' or '.join(methods.reading())} team"
        )
    return team


def check_caption(caption: str, max_chars: int) -> str:
    text = plain_text(caption, "caption")
    if not text:
        raise Invalid("caption is empty: send a short description of the target image")
    if len(caption) > max_chars:
        raise Invalid(f"caption is longer than {max_chars} characters")
    return text


def check_pair(res: Resources, image_ids: list[str], access: Access) -> None:
    if len(image_ids) != 2 or image_ids[0] == image_ids[1]:
        raise Invalid("image_ids must name two different images, e.g. ['test-00001', 'test-05001']")
    check_images(res, image_ids, access)


def check_images(res: Resources, image_ids: list[str], access: Access) -> None:
    """Images that exist and that ``access`` may see (public pictures, unless everything).

    Raises: NotFound, as for an id that names no image.
    """
    for image_id in image_ids:
        try:
            data.parse_image_id(image_id)
        except ValueError as exc:
            raise NotFound(str(exc)) from exc
    res.image_features(image_ids)  # raises NotFound for ids past the end of a split
    if not access.everything:
        for image_id in image_ids:
            if not res.is_public(image_id):
                raise NotFound(f"no public image {image_id!r}; {PUBLIC_IMAGES}")


PUBLIC_IMAGES = (
    "GET /api/v1/images lists the public pictures of a class (the others are kept for studies)"
)
Item = tuple[str, list[str], str | None]
"""(caption, [image a, image b], team or None)."""
Listened = tuple[np.ndarray, np.ndarray]
"""(language tokens (k, 3), probabilities (k, 2)) of k requests."""


@dataclass(frozen=True)
class _Checked:
    """A batch of predictions, validated: captions, their teams and candidate images."""

    items: list[Item]
    captions: list[str]
    teams: list[Any]
    candidates: np.ndarray  # (n, 2, 10)
    show_tokens: bool
    """Whether the answers carry the captions' language tokens (``Access.language_tokens``)."""

    def by_team(self) -> list[tuple[Any, list[int]]]:
        """(team, the rows it listens to), one entry per team."""
        rows: dict[str, list[int]] = {}
        for i, team in enumerate(self.teams):
            rows.setdefault(team.id, []).append(i)
        return [(self.teams[mine[0]], mine) for mine in rows.values()]

    def follow_up(self, team: Any, rows: list[int]) -> FollowUp:
        """The listening the caption batcher does for ``rows`` once their tokens exist."""
        return FollowUp(listen_many, team.id, (team, self.candidates[rows]))

    def predictions(self, done: list[tuple[list[int], Listened]]) -> list[Prediction]:
        """The answers from each team's (rows, (tokens, probabilities))."""
        tokens = np.zeros((len(self.items), 3), dtype=np.float32)  # (n, 3)
        probs = np.zeros((len(self.items), 2), dtype=np.float64)  # (n, 2)
        for rows, (found, chosen) in done:
            tokens[rows], probs[rows] = found, chosen
        return [
            Prediction(
                choice=image_ids[int(np.argmax(probs[i]))],
                probabilities=[round(float(p), 6) for p in probs[i]],
                token=[round(float(v), 6) for v in tokens[i]] if self.show_tokens else None,
                team=self.teams[i].id,
            )
            for i, (_, image_ids, _) in enumerate(self.items)
        ]


def listen_many(
    _team_id: Hashable, jobs: list[tuple[tuple[Any, np.ndarray], np.ndarray]]
) -> list[Listened]:
    """One team listens to many requests at once: ((team, candidates (k_i, 2, 10)), language
    tokens (k_i, 3)) per request -> (tokens, probabilities (k_i, 2)) per request."""
    team = jobs[0][0][0]
    tokens = np.concatenate([found for _, found in jobs])  # (k, 3)
    candidates = np.concatenate([cands for (_, cands), _ in jobs])  # (k, 2, 10)
    probs = np.asarray(team.listen(team.language_messages(tokens), candidates), np.float64)
    ends = np.cumsum([len(found) for _, found in jobs])[:-1]
    return list(zip(np.split(tokens, ends), np.split(probs, ends), strict=True))


def _check(res: Resources, items: list[Item], access: Access) -> _Checked:
    max_chars = res.settings.max_caption_chars
    captions = [check_caption(caption, max_chars) for caption, _, _ in items]
    teams = [pick_team(res, team_id, access) for _, _, team_id in items]
    for _, image_ids, _ in items:
        check_pair(res, image_ids, access)
    candidates = np.stack([res.image_features(ids) for _, ids, _ in items])  # (n, 2, 10)
    return _Checked(items, captions, teams, candidates, access.language_tokens)


def _predict_checked(res: Resources, checked: _Checked, client: Hashable) -> list[Prediction]:
    done = []
    for team, rows in checked.by_team():
        texts = [checked.captions[i] for i in rows]
        with _refused_text_is_invalid():
            if team.embedder == "bert":  # shared across concurrent requests: one encode for many
                listened = res.caption_batcher().embed_then(
                    texts, checked.follow_up(team, rows), client
                )
            else:
                found = np.asarray(res.language_embedder(team.embedder).embed(texts), np.float32)
                with _LISTEN_ONE_AT_A_TIME:
                    (listened,) = listen_many(team.id, [((team, checked.candidates[rows]), found)])
        done.append((rows, listened))
    return checked.predictions(done)


async def predict(
    res: Resources, items: list[Item], access: Access, client: Hashable = None
) -> list[Prediction]:
    """Batch prediction: (caption, [image a, image b], team or None) per item, with the
    teams, images and tokens ``access`` allows.

    ``client`` (an API key, an address) is whom the caption batcher shares batches among.

    Sentence-BERT captions go to the shared batcher, whose worker thread also runs their
    listeners, batched with other requests'; each team listens in one call. The event loop
    waits for it, holding no thread; other teams (or a batcher not loaded yet) run in the
    thread pool.
    """
    checked = _check(res, items, access)
    batcher = res.loaded_caption_batcher()
    if batcher is None or any(t.embedder != "bert" for t in checked.teams):
        return await run_in_threadpool(_predict_checked, res, checked, client)
    groups = checked.by_team()
    with _refused_text_is_invalid():
        listened = await asyncio.gather(
            *(
                batcher.embed_then_async(
                    [checked.captions[i] for i in rows], checked.follow_up(team, rows), client
                )
                for team, rows in groups
            )
        )
    return checked.predictions(
        [(rows, out) for (_, rows), out in zip(groups, listened, strict=True)]
    )


async def embed(
    res: Resources, texts: list[str], client: Hashable = None
) -> tuple[np.ndarray, str]:
    """(tokens (n, 3), the PCA version) of checked captions, batched with other requests'.

    The event loop waits for the batcher, holding no thread; the model's first load runs
    in the thread pool.
    """
    batcher = res.loaded_caption_batcher()
    if batcher is None:
        batcher = await run_in_threadpool(res.caption_batcher)
    with _refused_text_is_invalid():
        tokens = await batcher.embed_async(texts, client)
    return tokens, res.embedder().version


@contextmanager
def _refused_text_is_invalid() -> Iterator[None]:
    """Text the language embedder refuses is the client's error (422), not the server's."""
    from agents import language

    try:
        yield
    except language.LanguageError as exc:
        raise Invalid(str(exc)) from exc
