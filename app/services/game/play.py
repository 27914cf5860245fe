"""The live reference game (study kind ``game``): a person and an agent team play rounds
of the paper's game over k pictures, with feedback and a running score after each.

The rounds are drawn when the participant starts: roles, classes and the target's
position by ``design.game_order``, then here the pictures and, in rounds where the
participant listens, the agent's token. They are played one at a time:

- **The participant speaks, the agent listens.** The target is marked; the message
  (checked like a caption: ``visible_text``, not empty, not too long) is embedded by the
  team's language embedder (Sentence-BERT + the fixed 3-D PCA; the baseline's too),
  mapped into the team's channel by its lexicon, corrupted by the study's noise ``sigma``
  (seeded per round: study seed, participant, round) and heard by the team's listener,
  which picks one of the k pictures (:func:`pairwise_choice`). The baseline picks the
  picture whose class's label token lies nearest the (noisy) message token.
- **The agent speaks, the participant listens.** The team's speaker talks about the target
  picture itself (greedy, no noise). A 2-D team's token is drawn among its labeled class
  tokens as in the token task; a 3-D team's on the first two dimensions of the language
  PCA among its class messages (the label tokens through its lexicon), with the words of
  a fixed vocabulary (``WORDS``) nearest the token. Maps label the team's seen classes
  only. Nothing on the page (keys, image bytes, order) tells the target before the pick.

In a condition with ``adapt`` the listener also learns the participant's words from the
rounds they played (``app.services.game.adaptation``).

A played round is one commit: the trial's claim, so a reload or a second submit plays
nothing twice, and its row in ``rounds``, the log ``rounds.csv`` exports. The reward is
the paper's: 1 for the target, 0.75 for a picture of the target's group (animal or
vehicle), else 0.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import Connection, Table, bindparam, func, insert, select
from sqlalchemy.orm import Session

from agents import data, language, methods
from agents.envs.reference import reward_matrix
from app.models import Condition, Round, Study, Trial
from app.services import design
from app.services.assets.resources import Resources
from app.services.errors import Invalid, NotFound
from app.services.game import adaptation, reading
from app.services.participation import runs
from app.services.participation.runs import Run, TrialContent
from app.services.text.plain import visible_text

WORDS: tuple[str, ...] = (
    *sorted({name for names in language.NAMES.values() for name in names}),
    "animal",
    "vehicle",
)
"""The fixed vocabulary that describes a 3-D Sentence-BERT team's token: the class names
and synonyms the language PCA is fitted on, and the two groups. (The hand-crafted
embedder knows only the ten label words, ``language.LABELS``.)"""
NEAREST_WORDS = 3
"""Words shown beside a 3-D token, nearest first."""
PROBABILITY_FLOOR = 1e-6
"""Pairwise odds are clipped to [floor, 1 - floor] before their logits are taken."""

_R: Table = Round.__table__  # type: ignore[assignment]


@dataclass(frozen=True)
class GameSettings:
    """A game study's settings, read from ``Study.config``."""

    roles: str
    candidates: int
    block_rounds: int
    sigma: float
    bonus_per_point: float | None
    seed: int
    currency: str = "USD"
    """Shown beside bonus amounts (older studies lack the setting: USD)."""


def game_settings(config: Mapping[str, Any]) -> GameSettings:
    per_point = config.get("bonus_per_point")
    return GameSettings(
        roles=str(config["roles"]),
        candidates=int(config["candidates"]),
        block_rounds=int(config["block_rounds"]),
        sigma=float(config["sigma"]),
        bonus_per_point=None if per_point is None else float(per_point),
        seed=int(config.get("seed", 0)),
        currency=str(config.get("currency") or "USD"),
    )


# --- who can play which role ----------------------------------------------------------------


def reads_language(team: Any) -> bool:
    """Whether a team hears language: it has a lexicon and a language embedder."""
    return team.lexicon is not None and team.embedder is not None


def partner_roles(team: Any) -> tuple[str, ...]:
    """The participant roles ``team`` can partner: "speaker" when its listener reads
    language, "listener" when its tokens can be shown to a person (2-D, or 3-D language
    tokens)."""
    roles = []
    if reads_language(team):
        roles.append("speaker")
    if team.comm_dim == 2 or (reads_language(team) and team.comm_dim == 3):
        roles.append("listener")
    return tuple(roles)


def check_condition(team: Any | None, roles: str) -> None:
    """Refuse a condition that cannot play the study's ``roles`` (``team`` None: baseline).

    Raises: Invalid, with a sentence saying why and what would do.
    """
    needed = design.ROLES if roles == "alternate" else (roles,)
    if team is None:
        if "listener" in needed:
            raise Invalid(
                "the baseline only listens, so it cannot speak to participants in listener "
                f"rounds (roles {roles!r}); use a team"
            )
        return
    playable = partner_roles(team)
    readers = ", ".join(methods.reading())
    if "speaker" in needed and "speaker" not in playable:
        raise Invalid(
            f"team {team.id!r} ({team.method}) reads no language, so it cannot listen to a "
            f"participant in the speaker role; use a team of {readers}, or the baseline"
        )
    if "listener" in needed and "listener" not in playable:
        raise Invalid(
            f"team {team.id!r} ({team.method}) speaks {team.comm_dim}-D tokens that cannot be "
            "shown to a participant in the listener role; use a 2-D team (`protocomm train "
            f"--human-study`) or a team of {readers}"
        )


# --- drawing the rounds ---------------------------------------------------------------------


@dataclass(frozen=True)
class SpeakerView:
    """A team's speaker as a participant sees it: a map of its seen classes' tokens and,
    for 3-D tokens, the vocabulary words nearest a token."""

    team: Any
    labeled: dict[str, list[float]]
    """The map's labeled points (the tokens' first two dimensions) by class."""
    pca_version: str
    vocabulary: tuple[str, ...] = ()
    word_messages: np.ndarray | None = None
    """(v, c): each vocabulary word through the team's embedder and lexicon; None for 2-D."""
    label_tokens: np.ndarray | None = None
    """(10, 3): the baseline's tokens (team None), which it says of a picture's class."""

    def speak(self, res: Resources, image_id: str) -> list[float]:
        """The team's token about one picture, (c,)."""
        if self.team is None:
            assert self.label_tokens is not None
            return _rounded(self.label_tokens[data.CLASSES.index(res.image_class(image_id))])
        spoken = np.asarray(self.team.speak(res.image_features([image_id])))  # (1, c)
        return _rounded(spoken[0])

    def words(self, token: list[float]) -> list[str] | None:
        if self.word_messages is None:
            return None
        distance = np.linalg.norm(self.word_messages - np.asarray(token), axis=1)  # (v,)
        nearest = np.argsort(distance, kind="stable")[:NEAREST_WORDS]
        return [self.vocabulary[int(i)] for i in nearest]


def speaker_view(study: Study, cond: Condition, res: Resources) -> SpeakerView:
    """How the condition's team speaks to a participant (the team must be able to)."""
    if cond.source == "baseline":
        return baseline_speaker(res)
    team = design.condition_team(cond, res)
    hidden = tuple(team.holdout or ())
    if team.comm_dim == 2:
        source = design.token_source(study, cond, res)
        return SpeakerView(team, source.labeled(hidden), source.pca_version)
    vocabulary = WORDS if team.embedder == "bert" else language.LABELS
    labels = team.language_messages(language_tokens(res, team.embedder, language.LABELS))
    labeled = {c: _rounded(labels[i, :2]) for i, c in enumerate(data.CLASSES) if c not in hidden}
    words = np.asarray(team.language_messages(language_tokens(res, team.embedder, vocabulary)))
    version = str(res.language_embedder(team.embedder).version)
    return SpeakerView(team, labeled, version, vocabulary, words)  # words: (v, c)


def baseline_speaker(res: Resources) -> SpeakerView:
    """The baseline as a speaker, which it is only as a human group's fallback: it says the
    picture's class, the label token of its class name (Sentence-BERT + the fixed PCA), the
    token its own listener reads best; the map labels all ten label tokens."""
    labels = language_tokens(res, "bert", language.LABELS)  # (10, 3)
    labeled = {c: _rounded(labels[i, :2]) for i, c in enumerate(data.CLASSES)}
    words = language_tokens(res, "bert", WORDS)  # (v, 3)
    version = str(res.language_embedder("bert").version)
    return SpeakerView(None, labeled, version, WORDS, words, label_tokens=labels)


def round_trials(
    study: Study, cond: Condition, slot: int, res: Resources
) -> list[design.TrialSpec]:
    """Every round of the participant in ``slot`` of group ``cond``, in playing order."""
    rounds = design.game_order(study, cond.position, slot, design.condition_holdout(cond, res))
    team = design.condition_team(cond, res) if cond.source == "team" else None
    view = speaker_view(study, cond, res) if any(r.role == "listener" for r in rounds) else None
    draw = design.participant_images(study, cond, slot, res)
    embedder_version = language_version(team, res)
    specs = []
    for planned in rounds:
        images = [draw(c) for c in planned.classes]
        spec = design.TrialSpec(
            images,
            target_image=images[planned.target_position],
            target_class=planned.target,
            team_id=team.id if team is not None else None,
            team_sha256=team.sha256 if team is not None else None,
            pca_version=embedder_version,
            role=planned.role,
        )
        if planned.role == "listener":
            assert view is not None
            spec.token = view.speak(res, images[planned.target_position])
            spec.labelled_tokens = view.labeled
            spec.words = view.words(spec.token)
            spec.pca_version = view.pca_version
        specs.append(spec)
    return specs


def language_version(team: Any | None, res: Resources) -> str | None:
    """The version of the embedder a team (None: the baseline) reads messages with."""
    if team is not None and not reads_language(team):
        return None
    return str(res.language_embedder(team.embedder if team is not None else "bert").version)


# --- listening to a participant -------------------------------------------------------------


def check_message(message: str | None, max_chars: int) -> str:
    """A speaker's message as the listener reads it: ``visible_text``, not empty, at most
    ``max_chars`` characters. Raises: Invalid."""
    text = visible_text(message or "", "message")
    if not text:
        raise Invalid("the message is empty: type a few words about the marked picture")
    if len(text) > max_chars:
        raise Invalid(f"the message is longer than {max_chars} characters: shorten it")
    return text


def language_tokens(res: Resources, embedder: str, texts: Sequence[str]) -> np.ndarray:
    """(n, 3) tokens of ``texts`` by the ``embedder`` ("bert" or "hand"). Sentence-BERT's go
    through the caption batcher the listener API shares: batched, and cached per text."""
    if embedder == "bert":
        return np.asarray(res.caption_batcher().embed(list(texts)), dtype=np.float64)
    return np.asarray(res.language_embedder(embedder).embed(list(texts)), dtype=np.float64)


def embed_message(res: Resources, team: Any | None, text: str) -> np.ndarray:
    """(3,) language token of ``text`` by the team's embedder (the baseline's: Sentence-BERT).

    Raises: Invalid for text the embedder refuses (the hand-crafted one knows ten words).
    """
    try:
        (token,) = language_tokens(res, team.embedder if team is not None else "bert", [text])
    except language.LanguageError as exc:
        raise Invalid(str(exc)) from exc
    return token


def pairwise_choice(team: Any, message: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """A two-picture listener choosing among k pictures: (c,) message, (k, 10) candidate
    features -> (k,) probabilities.

    The listener hears every pair (i, j) in both orders; ``q[i, j]``, the chance it picks i
    over j, averages the two, so the screen order does not matter. The Bradley-Terry
    strengths that fit those odds by least squares, ``b_i = mean_j logit q[i, j]`` (j over
    all k, ``q[i, i] = 1/2``), give the choice probabilities ``softmax(b)`` (Luce's choice
    rule). For k = 2 that is ``q[0, 1]`` itself: the paper's listener, heard both ways.
    """
    k = len(candidates)
    pairs = [(i, j) for i in range(k) for j in range(k) if i != j]
    shown = np.stack([candidates[[i, j]] for i, j in pairs])  # (k (k - 1), 2, 10)
    heard = np.repeat(message[None, :], len(pairs), axis=0)  # (k (k - 1), c)
    first = np.asarray(team.listen(heard, shown), dtype=np.float64)[:, 0]  # P(the first)
    beats = np.eye(k) / 2  # (k, k): q[i, j]
    for (i, j), p in zip(pairs, first, strict=True):
        beats[i, j] += p / 2
        beats[j, i] += (1 - p) / 2
    odds = np.clip(beats, PROBABILITY_FLOOR, 1 - PROBABILITY_FLOOR)
    strength = np.log(odds / (1 - odds)).mean(axis=1)  # (k,)
    weights = np.exp(strength - strength.max())
    return weights / weights.sum()


def nearest_label(res: Resources, heard: np.ndarray, classes: list[str]) -> np.ndarray:
    """The baseline listener: all the probability on the picture whose class's label token
    lies nearest the (3,) message token, shared on a tie. -> (k,)."""
    labels = language_tokens(res, "bert", language.LABELS)  # (10, 3)
    distance = np.array([np.linalg.norm(labels[data.CLASSES.index(c)] - heard) for c in classes])
    nearest = np.isclose(distance, distance.min()).astype(np.float64)
    return nearest / nearest.sum()


@dataclass(frozen=True)
class Heard:
    """What the agent's listener made of a participant's message."""

    message: str
    token: list[float]
    """(3,) the message's language token."""
    heard: list[float]
    """What the listener received: the token in its channel, plus the noise."""
    probabilities: list[float]
    """(k,) of each picture, in screen order."""


def listen(
    res: Resources,
    team: Any | None,
    text: str,
    trial: TrialContent,
    classes: list[str],
    noise: np.ndarray,
) -> Heard:
    """The condition's listener (``team``, or the baseline for None) hears ``text``; ``noise``
    is standard normal of the channel's shape, scaled by the study's sigma."""
    token = embed_message(res, team, text)  # (3,)
    sent = np.asarray(team.language_messages(token[None]))[0] if team is not None else token
    heard = sent + noise  # (c,)
    if team is None:
        probabilities = nearest_label(res, heard, classes)
    else:
        probabilities = pairwise_choice(team, heard, res.image_features(list(trial.image_ids)))
    return Heard(text, _rounded(token), _rounded(heard), _rounded(probabilities))


# --- playing a round ------------------------------------------------------------------------


def play(
    session: Session,
    run: Run,
    trial_id: str,
    res: Resources,
    message: str | None = None,
    choice: str | None = None,
    ask_unreadable: bool = True,
) -> None:
    """Play the participant's current round: their ``message`` to the agent's listener
    (they speak) or their ``choice``, an image key (they listen). Committed with its log
    row; a round already played is left as it is. A message Sentence-BERT can hardly read
    is sent back once (``reading.ask_once``) to a listener that does not adapt, unless
    ``ask_unreadable`` is False (a pilot's simulated participant, who cannot answer).

    Raises: Invalid (nothing stored) for a missing, empty, invisible or overlong message
        or a choice that is not one of the round's pictures; Invalid (the refusal stored)
        asking for English, the first time a round's message is unreadable; Conflict when
        the study is closed or the round is not the current one.
    """
    index = runs.answerable(run, trial_id)
    if index is None:
        return
    trial = run.trials[index]
    classes = [res.image_class(i) for i in trial.image_ids]
    team = (
        design.registered_team(res, trial.team_id, trial.team_sha256)
        if trial.team_id is not None
        else None
    )
    memory = adaptation.memory_before(session, run.id, run.token, index, res)
    heard = None
    if trial.role == "speaker":
        text = check_message(message, res.settings.max_caption_chars)
        # An adaptive listener learns the participant's own words, in any language.
        if ask_unreadable and memory is None and reading.reads_by_sentence_bert(team):
            reading.ask_once(session, run, index, res, text)
        config = _config(session, run)
        rng = np.random.default_rng([config.seed, run.id, index])
        width = team.comm_dim if team is not None else 3
        heard = listen(res, team, text, trial, classes, config.sigma * rng.standard_normal(width))
        if memory is not None:
            heard = adapted(heard, memory, trial, res)
        chosen = trial.image_ids[int(np.argmax(heard.probabilities))]
    else:
        chosen = _picked(trial, choice)
    row = _round_row(run, index, trial, classes, team, chosen, heard)
    row["adaptation_sha256"] = memory.sha256 if memory is not None else None
    row["partner_source"] = partner_source(run)
    shown = session.scalar(select(Trial.shown_at).where(Trial.id == trial.id))
    log = _RoundLog(row, shown)
    runs.submit_round(session, run, index, chosen, log)
    if memory is not None and log.written:
        played = (str(trial.role), row["heard"], str(trial.target_image), row["message"])
        adaptation.remember(run.token, memory, played, res)


def partner_source(run: Run) -> str:
    """Who an agent round's partner is: the condition's agent, or a human group's fallback
    team (after the lobby's wait: "fallback"; after the partner left: "takeover")."""
    if run.pair_id is not None:
        return "takeover"
    return "fallback" if run.outcome == "fallback" else "agent"


def adapted(heard: Heard, memory: adaptation.Memory, trial: TrialContent, res: Resources) -> Heard:
    """An adaptive listener's reading of the message: its team's, and the votes of the
    participant's earlier rounds (app.services.game.adaptation)."""
    pictures = res.image_features(list(trial.image_ids)).astype(np.float64)  # (k, 10)
    votes = memory.choose(heard.message, heard.heard, pictures, np.asarray(heard.probabilities))
    return replace(heard, probabilities=_rounded(votes))


def _picked(trial: TrialContent, key: str | None) -> str:
    if key is None or key not in trial.image_keys:
        raise Invalid("choose one of the pictures shown")
    return trial.image_ids[trial.image_keys.index(key)]


_REWARDS: list[list[float]] = reward_matrix("paper").tolist()
"""The paper's reward matrix as plain numbers: every round's pick looks it up, and building
the tensor each time was a percent of the servers' CPU under load."""


def reward(target_class: str, chosen_class: str) -> float:
    """The paper's reward: 1 for the target's class, 0.75 for its group, else 0."""
    return _REWARDS[data.CLASSES.index(target_class)][data.CLASSES.index(chosen_class)]


def _round_row(
    run: Run,
    index: int,
    trial: TrialContent,
    classes: list[str],
    team: Any | None,
    chosen: str,
    heard: Heard | None,
) -> dict[str, Any]:
    assert trial.target_image is not None and trial.target_class is not None
    chosen_class = classes[trial.image_ids.index(chosen)]
    return {
        "trial_id": trial.id,
        "participant_id": run.id,
        "index": index,
        "role": trial.role,
        "candidates": list(trial.image_ids),
        "candidate_classes": classes,
        "target_image": trial.target_image,
        "target_class": trial.target_class,
        "held_out": team is not None and trial.target_class in (team.holdout or ()),
        "message": heard.message if heard else None,
        "message_token": heard.token if heard else None,
        "heard": heard.heard if heard else None,
        "agent_token": trial.token if trial.role == "listener" else None,
        "probabilities": heard.probabilities if heard else None,
        "choice": chosen,
        "choice_class": chosen_class,
        "correct": chosen == trial.target_image,
        "reward": reward(trial.target_class, chosen_class),
        "team_id": trial.team_id,
        "team_sha256": trial.team_sha256,
        "pca_version": trial.pca_version,
    }


@dataclass
class _RoundLog:
    """Writes a round's log row in the commit that claims the round (a
    ``runs.RoundLog``); ``written`` once this request's claim won."""

    row: dict[str, Any]
    shown: datetime | None
    written: bool = False

    def __call__(self, connection: Connection, now: datetime) -> None:
        connection.execute(
            insert(_R), {**self.row, "shown_at": self.shown or now, "submitted_at": now}
        )
        self.written = True


_STUDY_CONFIG = select(Study.config).where(Study.id == bindparam("study"))
"""A study's settings (alone, or inside another statement: the feedback's)."""


def _config(session: Session, run: Run) -> GameSettings:
    return game_settings(session.scalar(_STUDY_CONFIG, {"study": run.study.id}) or {})


# --- feedback -------------------------------------------------------------------------------


FEEDBACK_COLUMNS = (
    "role",
    "message",
    "choice",
    "target_image",
    "target_class",
    "correct",
    "reward",
    "partner_source",
)
"""The columns of a played round that its feedback shows (``Feedback.played``)."""


@dataclass(frozen=True)
class Feedback:
    """What the page after a round shows: what happened, the reward and the score so far."""

    played: Any
    """The round's ``FEEDBACK_COLUMNS``, by name (a row of ``_FEEDBACK``)."""
    number: int
    """The round's number, from 1."""
    total: int
    points: float
    """The rewards of this round and every one before it."""
    bonus: float | None
    """``points`` times the study's bonus per point; None without a bonus."""
    chosen_key: str
    target_key: str
    last: bool
    currency: str = "USD"
    """The study's currency, shown beside ``bonus``."""

    @property
    def group(self) -> str:
        """The target's group, as the page names it: "animals" or "vehicles"."""
        return "vehicles" if self.played.target_class in data.VEHICLES else "animals"


# A played round as its feedback page shows it, the points of it and every round before
# (summed by the database: loading each played round would cost more with every round of
# the game), and the study's settings, in one statement built once: both seats of every
# round between people read it, and an ORM query of the whole row cost several times more.
_MINE = _R.c.participant_id == bindparam("participant")
_SO_FAR = select(func.sum(_R.c.reward)).where(_MINE, _R.c.index <= bindparam("index"))
_FEEDBACK = (
    select(
        *(_R.c[name] for name in FEEDBACK_COLUMNS),
        _SO_FAR.scalar_subquery().label("points"),
        _STUDY_CONFIG.scalar_subquery().label("config"),
    )
    .where(_MINE, _R.c.index == bindparam("index"))
    .order_by(_R.c.id)
    .limit(1)
)


def feedback(session: Session, run: Run, trial_id: str) -> Feedback | None:
    """The feedback on a played round of this participant; None when it is not played yet.

    Raises: NotFound for a round of someone else.
    """
    index = next((i for i, t in enumerate(run.trials) if t.public_id == trial_id), None)
    if index is None:
        raise NotFound("that round does not belong to this participant")
    params = {"participant": run.id, "index": index, "study": run.study.id}
    this = session.connection().execute(_FEEDBACK, params).one_or_none()
    if this is None:
        return None
    points = float(this.points)
    trial = run.trials[index]
    settings = game_settings(this.config or {})  # the study's, in the same statement
    per_point = settings.bonus_per_point
    return Feedback(
        played=this,
        number=index + 1,
        total=len(run.trials),
        points=points,
        bonus=None if per_point is None else round(points * per_point, 2),
        chosen_key=trial.image_keys[trial.image_ids.index(this.choice)],
        target_key=trial.image_keys[trial.image_ids.index(this.target_image)],
        last=index + 1 == len(run.trials),
        currency=settings.currency,
    )


@dataclass(frozen=True)
class FinalScore:
    """What the done page of a game repeats: the points of every played round and the bonus
    (as bonuses.csv has them)."""

    rounds: int
    points: float
    bonus: float | None
    """``points`` times the study's bonus per point; None without a bonus."""
    currency: str


def final_score(session: Session, run: Run) -> FinalScore:
    rewards = list(session.scalars(select(Round.reward).where(Round.participant_id == run.id)))
    settings = _config(session, run)
    points = sum(rewards)
    per_point = settings.bonus_per_point
    bonus = None if per_point is None else round(points * per_point, 2)
    return FinalScore(len(rewards), points, bonus, settings.currency)


def _rounded(vector: np.ndarray | list[float]) -> list[float]:
    return [round(float(x), 6) for x in vector]
