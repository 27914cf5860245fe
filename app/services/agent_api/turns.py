"""One turn of a protocomm agent in a reference game over k pictures, for pages outside
the service (the jsPsych plugin, ``clients/jspsych``): its listener picks the picture a
person's caption describes, or its speaker's token is drawn on a map for a person to read.

The listener is the live game's (``play.pairwise_choice``: the two-picture listener heard
on every pair, in both orders); the map is the token studies' (``plot.communication_plot``)
with the team's class tokens labeled, except the candidates' own classes and the team's
held-out ones, so the map never names a picture on the screen.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from fastapi.concurrency import run_in_threadpool

from agents import data, language
from app.services import plot
from app.services.agent_api import listener
from app.services.agent_api.disclosure import Access
from app.services.assets.resources import Resources
from app.services.design import SPEAK_SAMPLE
from app.services.errors import Invalid
from app.services.game import play

MAX_CANDIDATES = 10
"""Most pictures in one turn (the listener hears k (k - 1) ordered pairs)."""
BASELINE = "baseline"
"""The team name of the paper's Sentence-BERT-PCA baseline on a map (its class tokens)."""
MIN_LABELED = 2
"""A map needs at least this many labeled classes to be read at all."""


@dataclass(frozen=True)
class Choice:
    """The listener's answer: its pick, (k,) probabilities in the order sent, the caption's
    (3,) language token, the team."""

    choice: str
    probabilities: list[float]
    token: list[float] | None
    team: str


@dataclass(frozen=True)
class SpokenMap:
    """The speaker's (2,) token about the target, the map's labeled class tokens, the SVG."""

    team: str
    token: list[float]
    labeled: dict[str, list[float]]
    svg: str
    pca_version: str


def check_candidates(res: Resources, image_ids: list[str], access: Access) -> None:
    """2 to ``MAX_CANDIDATES`` different images that exist and ``access`` may see.

    Raises: Invalid, NotFound."""
    if not 2 <= len(image_ids) <= MAX_CANDIDATES or len(set(image_ids)) != len(image_ids):
        raise Invalid(
            f"image_ids must name 2 to {MAX_CANDIDATES} different images, "
            "e.g. ['test-00001', 'test-05001', 'test-07002']"
        )
    listener.check_images(res, image_ids, access)


async def choose(
    res: Resources,
    caption: str,
    image_ids: list[str],
    team_id: str | None,
    access: Access,
    client: object,
) -> Choice:
    """The team's listener (``team_id``, or the default listener) picks among ``image_ids``
    the picture ``caption`` describes, with the teams, images and tokens ``access`` allows.
    ``client`` is whom the caption batcher shares among."""
    text = listener.check_caption(caption, res.settings.max_caption_chars)
    team = listener.pick_team(res, team_id, access)
    check_candidates(res, image_ids, access)
    if team.embedder == "bert":  # batched and cached with the other API requests' captions
        tokens, _ = await listener.embed(res, [text], client)
    else:
        tokens = await run_in_threadpool(_hand_tokens, res, team.embedder, text)
    token = np.asarray(tokens, dtype=np.float64)[0]  # (3,)
    probabilities = await run_in_threadpool(_listen, res, team, token, image_ids)
    return Choice(
        choice=image_ids[int(np.argmax(probabilities))],
        probabilities=[round(float(p), 6) for p in probabilities],
        token=[round(float(v), 6) for v in token] if access.language_tokens else None,
        team=team.id,
    )


def _hand_tokens(res: Resources, embedder: str, text: str) -> np.ndarray:
    try:
        return np.asarray(res.language_embedder(embedder).embed([text]))  # (1, 3)
    except language.LanguageError as exc:
        raise Invalid(str(exc)) from exc


def _listen(res: Resources, team: Any, token: np.ndarray, image_ids: list[str]) -> np.ndarray:
    message = np.asarray(team.language_messages(token[None]))[0]  # (comm_dim,)
    return play.pairwise_choice(team, message, res.image_features(image_ids))  # (k,)


def speaker_map(
    res: Resources, team_id: str, image_ids: list[str], target: int, access: Access
) -> SpokenMap:
    """The team's token about ``image_ids[target]`` on a map of its class tokens, leaving
    unlabeled every candidate's class and the team's held-out classes.

    ``team_id`` is a team that speaks 2-D tokens, or ``"baseline"`` (the label tokens' first
    two PCA dimensions; its token is the target class's).

    Raises: Invalid for a 3-D team, a target out of range or too few labeled classes;
        NotFound for unknown teams or images, or those ``access`` withholds; Forbidden for
        the baseline while ``access`` withholds language tokens.
    """
    if team_id == BASELINE:
        access.check_language()
    else:
        access.check_team(team_id)
    check_candidates(res, image_ids, access)
    if not 0 <= target < len(image_ids):
        raise Invalid(f"target is the index of the target in image_ids: 0 to {len(image_ids) - 1}")
    hidden = {res.image_class(image_id) for image_id in image_ids}
    target_id = image_ids[target]
    if team_id == BASELINE:
        base = res.baseline_tokens()
        tokens = {c: base.tokens[i] for i, c in enumerate(data.CLASSES)}
        spoken, version = tokens[res.image_class(target_id)], base.version
    else:
        team = _speaking_team(res, team_id)
        hidden |= set(team.holdout or ())
        tokens = _class_tokens(res, team, target_id.partition("-")[0], hidden)
        spoken = np.asarray(team.speak(res.image_features([target_id])), np.float64)[0, :2]
        version = str(res.features.pca_sha256) if res.features is not None else ""
    labeled = {c: _rounded(tokens[c]) for c in data.CLASSES if c in tokens and c not in hidden}
    if len(labeled) < MIN_LABELED:
        raise Invalid(
            f"the map would label only {len(labeled)} of the classes: use candidates of fewer "
            f"classes (every candidate's class is left unlabeled), so that at least "
            f"{MIN_LABELED} remain"
        )
    token = _rounded(spoken)
    svg = plot.communication_plot(labeled, token)
    return SpokenMap(team_id, token, labeled, svg, version)


def _speaking_team(res: Resources, team_id: str) -> Any:
    team = res.team(team_id)
    if team.comm_dim != 2 or team.speaker is None:
        two_d = sorted(t.id for t in res.teams.values() if t.comm_dim == 2)
        raise Invalid(
            f"team {team_id!r} speaks {team.comm_dim}-D tokens; a map shows 2-D tokens: use "
            f"{BASELINE!r} or a 2-D team ({', '.join(two_d) or 'none is installed'})"
        )
    return team


def _class_tokens(res: Resources, team: Any, split: str, hidden: set[str]) -> dict[str, Any]:
    """The team's (2,) token of each class to label: its recorded class tokens, else its
    speaker's mean token over ``SPEAK_SAMPLE`` pictures of the class (as token studies do)."""
    recorded = team.class_tokens or {}
    features, labels = res.image_features_table(split)
    tokens: dict[str, Any] = {}
    for index, cls in enumerate(data.CLASSES):
        if cls in hidden:
            continue
        if cls in recorded:
            tokens[cls] = np.asarray(recorded[cls], np.float64)[:2]
            continue
        (rows,) = np.nonzero(labels == index)
        spoken = np.asarray(team.speak(features[rows[:SPEAK_SAMPLE]]), np.float64)  # (n, 2)
        tokens[cls] = spoken[:, :2].mean(axis=0)
    return tokens


def _rounded(vector: Any) -> list[float]:
    return [round(float(x), 6) for x in list(vector)[:2]]
