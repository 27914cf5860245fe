"""The zero-shot listener: caption -> language token -> a team's lexicon -> its listener.

The token is the caption's embedding by the team's own language embedder (Sentence-BERT
+ the fixed 3-D PCA for bert teams, the paper's table for hand teams); the team's
lexicon maps it into its channel, and its listener scores the two candidate images.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents import data
from app.services.errors import Invalid, NotFound, Unavailable
from app.services.resources import TEAMS_FIX, Resources
from app.services.text import plain_text

log = logging.getLogger(__name__)

# A listener call is a few tiny torch ops; dozens of request threads running them at once
# spend most of their time fighting over the GIL and torch's thread pool, and starve the
# caption encoder. One at a time they take microseconds each.
_LISTEN_ONE_AT_A_TIME = threading.Lock()


@dataclass(frozen=True)
class Prediction:
    choice: str
    probabilities: list[float]
    token: list[float]
    team: str


def reads_language(team: Any) -> bool:
    return team.lexicon is not None and team.embedder is not None


def default_rank(team: Any) -> tuple[bool, bool, bool]:
    """Why one team is a better default listener than another, most important first.

    The direct trainer's teams understand unseen captions far better than MADDPG's
    (README, "A second trainer"), a team trained on all ten classes has seen every class a
    caption may name, and prototype tokens are the paper's method.
    """
    return (
        team.config.get("trainer") == "direct",
        team.holdout is None,
        team.method == "proto-bert",
    )


def pick_team(res: Resources, team_id: str | None) -> Any:
    """The named team, the configured default, or the best-ranked team that reads language."""
    if team_id:
        team = res.team(team_id)
    elif res.settings.default_team:
        team = res.team(res.settings.default_team)
    else:
        readers = [t for t in res.teams.values() if reads_language(t) and t.embedder == "bert"]
        if not readers:
            raise Unavailable(
                "no registered team reads language (proto-bert, cont-bert): "
                f"run `{TEAMS_FIX}` or name a team"
            )
        team = max(readers, key=default_rank)
    if not reads_language(team):
        raise Invalid(
            f"team {team.id!r} ({team.method}) has no language channel; use a proto-bert, "
            "proto-hand or cont-bert team"
        )
    return team


def check_caption(caption: str, max_chars: int) -> str:
    text = plain_text(caption, "caption")
    if not text:
        raise Invalid("caption is empty: send a short description of the target image")
    if len(caption) > max_chars:
        raise Invalid(f"caption is longer than {max_chars} characters")
    return text


def check_pair(res: Resources, image_ids: list[str]) -> None:
    if len(image_ids) != 2 or image_ids[0] == image_ids[1]:
        raise Invalid("image_ids must name two different images, e.g. ['test-00001', 'test-05001']")
    for image_id in image_ids:
        try:
            data.parse_image_id(image_id)
        except ValueError as exc:
            raise NotFound(str(exc)) from exc
    res.image_features(image_ids)  # raises NotFound for ids past the end of a split


def _embed(res: Resources, embedder: str, texts: list[str]) -> np.ndarray:
    from agents import language

    try:
        if embedder == "bert":  # shared across concurrent requests: one encode for many
            return res.caption_batcher().embed(texts)  # (n, 3)
        return np.asarray(res.language_embedder(embedder).embed(texts), dtype=np.float32)
    except language.LanguageError as exc:
        raise Invalid(str(exc)) from exc


def predict(res: Resources, items: list[tuple[str, list[str], str | None]]) -> list[Prediction]:
    """Batch prediction: (caption, [image a, image b], team or None) per item.

    Captions are embedded in one batch per embedder; each team listens in one call.
    """
    max_chars = res.settings.max_caption_chars
    captions = [check_caption(caption, max_chars) for caption, _, _ in items]
    teams = [pick_team(res, team_id) for _, _, team_id in items]
    for _, image_ids, _ in items:
        check_pair(res, image_ids)
    tokens = np.zeros((len(items), 3), dtype=np.float32)  # (n, 3)
    for embedder in {t.embedder for t in teams}:
        rows = [i for i, t in enumerate(teams) if t.embedder == embedder]
        tokens[rows] = _embed(res, embedder, [captions[i] for i in rows])
    candidates = np.stack([res.image_features(ids) for _, ids, _ in items])  # (n, 2, 10)
    probs = np.zeros((len(items), 2), dtype=np.float64)  # (n, 2)
    for team_id in {t.id for t in teams}:
        rows = [i for i, t in enumerate(teams) if t.id == team_id]
        team = res.team(team_id)
        with _LISTEN_ONE_AT_A_TIME:
            messages = team.language_messages(tokens[rows])  # (k, comm_dim)
            probs[rows] = np.asarray(team.listen(messages, candidates[rows]), dtype=np.float64)
    return [
        Prediction(
            choice=items[i][1][int(np.argmax(probs[i]))],
            probabilities=[round(float(p), 6) for p in probs[i]],
            token=[round(float(v), 6) for v in tokens[i]],
            team=teams[i].id,
        )
        for i in range(len(items))
    ]
