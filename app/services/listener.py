"""The zero-shot listener: caption -> Sentence-BERT + fixed PCA token -> a team's listener."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents import data
from app.services.errors import Invalid, NotFound, Unavailable
from app.services.resources import Resources

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Prediction:
    choice: str
    probabilities: list[float]
    token: list[float]
    team: str


def pick_team(res: Resources, team_id: str | None) -> Any:
    """The named team, the configured default, or the first registered 3-D (caption) team."""
    if team_id:
        team = res.team(team_id)
    elif res.settings.default_team:
        team = res.team(res.settings.default_team)
    else:
        speakers = [t for t in res.teams.values() if t.comm_dim == 3]
        if not speakers:
            raise Unavailable(
                "no listener team that reads 3-D language tokens is registered: train one "
                "(see `protocomm models list --kind teams`)"
            )
        team = speakers[0]
    if team.comm_dim != 3:
        raise Invalid(
            f"team {team.id!r} reads {team.comm_dim}-D tokens; captions embed to 3-D tokens, "
            "so pick a team trained with language tokens (comm_dim 3)"
        )
    return team


def check_caption(caption: str, max_chars: int) -> str:
    text = " ".join(caption.split())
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
        res.image_class(image_id) if res.splits else None  # raises NotFound for out-of-range ids


def predict(res: Resources, items: list[tuple[str, list[str], str | None]]) -> list[Prediction]:
    """Batch prediction: (caption, [image a, image b], team or None) per item.

    Captions are embedded in one batch; each team listens to its items in one call.
    """
    max_chars = res.settings.max_caption_chars
    captions = [check_caption(caption, max_chars) for caption, _, _ in items]
    teams = [pick_team(res, team_id) for _, _, team_id in items]
    for _, image_ids, _ in items:
        check_pair(res, image_ids)
    tokens = np.asarray(res.embedder().embed(captions), dtype=np.float32)  # (n, 3)
    candidates = np.stack([res.image_features(ids) for _, ids, _ in items])  # (n, 2, 10)
    probs = np.zeros((len(items), 2), dtype=np.float64)
    for team_id in {t.id for t in teams}:
        rows = [i for i, t in enumerate(teams) if t.id == team_id]
        team = res.team(team_id)
        out = np.asarray(team.listen(tokens[rows], candidates[rows]), dtype=np.float64)  # (k, 2)
        probs[rows] = out
    return [
        Prediction(
            choice=items[i][1][int(np.argmax(probs[i]))],
            probabilities=[round(float(p), 6) for p in probs[i]],
            token=[round(float(v), 6) for v in tokens[i]],
            team=teams[i].id,
        )
        for i in range(len(items))
    ]
