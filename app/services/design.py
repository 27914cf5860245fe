"""Trial generation: which images, tokens and answers each participant's trials hold.

Trials are drawn when a participant starts, from a ``np.random.Generator`` seeded by
the study's seed and the participant's row id, and stored whole; a reload shows the
same trial, and a study can be re-derived from its seed.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents import data
from app.models import Condition, Study
from app.services.errors import Invalid, Unavailable
from app.services.resources import Resources

CHECK_WORDS: tuple[str, ...] = ("apple", "river", "piano", "yellow", "window", "candle")
"""Words an attention-check caption trial asks the participant to type."""
SPEAK_SAMPLE = 200
"""Images per class averaged when a team without class_tokens needs a class's token."""


@dataclass
class TrialSpec:
    """One trial before it is stored: everything the server must remember."""

    image_ids: list[str]
    attention: bool = False
    target_image: str | None = None
    target_class: str | None = None
    distractor_class: str | None = None
    team_id: str | None = None
    team_sha256: str | None = None
    pca_version: str | None = None
    labelled_tokens: dict[str, list[float]] | None = None
    token: list[float] | None = None
    check_word: str | None = None
    image_keys: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.image_keys:
            self.image_keys = [secrets.token_urlsafe(12) for _ in self.image_ids]


def rng_for(study: Study, participant_id: int) -> np.random.Generator:
    return np.random.default_rng([int(study.config.get("seed", 0)), study.id, participant_id])


def attention_slots(n_trials: int, n_checks: int, rng: np.random.Generator) -> set[int]:
    """Positions of attention checks among ``n_trials + n_checks`` trials (never first)."""
    total = n_trials + n_checks
    if n_checks == 0:
        return set()
    return {int(i) for i in rng.choice(np.arange(1, total), size=n_checks, replace=False)}


def _random_image(res: Resources, split: str, cls: str, rng: np.random.Generator) -> str:
    labels = res.split(split).labels
    (indices,) = np.nonzero(labels == data.CLASSES.index(cls))
    return f"{split}-{int(rng.choice(indices)):05d}"


# --- caption collection ------------------------------------------------------------------


def caption_trials(study: Study, res: Resources, rng: np.random.Generator) -> list[TrialSpec]:
    """Images of the study's classes, balanced (shuffled round-robin), plus attention checks."""
    split = str(study.config["split"])
    classes = list(study.config["classes"])
    checks = attention_slots(study.trials_per_participant, study.attention_checks, rng)
    order = [classes[i % len(classes)] for i in rng.permutation(study.trials_per_participant)]
    trials: list[TrialSpec] = []
    for position in range(study.trials_per_participant + study.attention_checks):
        if position in checks:
            cls = classes[int(rng.integers(len(classes)))]
            word = CHECK_WORDS[int(rng.integers(len(CHECK_WORDS)))]
            image = _random_image(res, split, cls, rng)
            trials.append(TrialSpec([image], attention=True, target_class=cls, check_word=word))
        else:
            cls = order.pop()
            trials.append(TrialSpec([_random_image(res, split, cls, rng)], target_class=cls))
    return trials


# --- token interpretation ----------------------------------------------------------------


@dataclass(frozen=True)
class TokenSource:
    """Where a condition's tokens come from, resolved once per participant."""

    class_tokens: dict[str, np.ndarray]  # class -> (2,), the labelled nodes' positions
    team: Any | None
    team_id: str | None
    team_sha256: str | None
    pca_version: str
    pairs: list[tuple[str, str]]
    speak_target: bool = False
    """True when the team has no per-class tokens: its speaker talks about the target image."""

    def target_token(self, res: Resources, cls: str, image_id: str) -> np.ndarray:
        """The unlabelled token: the class's token, or the team speaking about the image."""
        if not self.speak_target and cls in self.class_tokens:
            return self.class_tokens[cls]
        assert self.team is not None
        spoken = self.team.speak(res.image_features([image_id]))  # (1, comm_dim)
        return np.asarray(spoken, dtype=np.float64)[0, :2]


def token_source(study: Study, cond: Condition, res: Resources) -> TokenSource:
    """Resolve a condition into per-class tokens (the baseline or a registered team)."""
    pairs = [(str(a), str(v)) for a, v in study.config["pairs"]]
    if cond.source == "baseline":
        base = res.baseline_tokens()
        tokens = {c: base.tokens[i] for i, c in enumerate(data.CLASSES)}
        return TokenSource(tokens, None, None, None, base.version, pairs)
    if cond.team_id is None:
        raise Invalid(f"condition {cond.name!r} has neither a team nor the baseline")
    team = res.team(cond.team_id)
    if team.sha256 != cond.team_sha256:
        raise Unavailable(
            f"team {team.id} changed since the study was created (checkpoint {team.sha256[:12]} "
            f"is not {str(cond.team_sha256)[:12]}); restore it or create a new study"
        )
    if team.holdout is not None:
        pairs = [(str(team.holdout[0]), str(team.holdout[1]))]
    tokens = {c: np.asarray(v, dtype=np.float64)[:2] for c, v in (team.class_tokens or {}).items()}
    never_seen = set(team.holdout or ())
    for cls in data.CLASSES:
        if cls not in tokens and cls not in never_seen:
            tokens[cls] = _mean_spoken_token(team, res, cls, study)
    pca = res.features.pca_sha256 if res.features is not None else ""
    speak = not team.class_tokens
    return TokenSource(tokens, team, team.id, team.sha256, str(pca), pairs, speak_target=speak)


def _mean_spoken_token(team: Any, res: Resources, cls: str, study: Study) -> np.ndarray:
    split = str(study.config["split"])
    (indices,) = np.nonzero(res.split(split).labels == data.CLASSES.index(cls))
    ids = [f"{split}-{int(i):05d}" for i in indices[:SPEAK_SAMPLE]]
    spoken = np.asarray(team.speak(res.image_features(ids)), dtype=np.float64)  # (n, comm_dim)
    return spoken[:, :2].mean(axis=0)  # (2,)


def token_trials(
    study: Study, cond: Condition, res: Resources, rng: np.random.Generator
) -> list[TrialSpec]:
    """Held-out pairs in balanced order; the target is either class of the pair at random."""
    source = token_source(study, cond, res)
    split = str(study.config["split"])
    checks = attention_slots(study.trials_per_participant, study.attention_checks, rng)
    pair_order = [
        source.pairs[i % len(source.pairs)] for i in rng.permutation(study.trials_per_participant)
    ]
    trials = []
    for position in range(study.trials_per_participant + study.attention_checks):
        if position in checks:
            hidden = source.pairs[int(rng.integers(len(source.pairs)))]
            trials.append(_attention_trial(source, hidden, res, split, rng))
            continue
        pair = pair_order.pop()
        target_cls, distractor_cls = (
            (pair[0], pair[1]) if rng.random() < 0.5 else (pair[1], pair[0])
        )
        target = _random_image(res, split, target_cls, rng)
        distractor = _random_image(res, split, distractor_cls, rng)
        token = source.target_token(res, target_cls, target)
        trials.append(
            _pair_trial(source, pair, target, distractor, target_cls, distractor_cls, token, rng)
        )
    return trials


def _pair_trial(
    source: TokenSource,
    hidden: tuple[str, str],
    target: str,
    distractor: str,
    target_cls: str,
    distractor_cls: str,
    token: np.ndarray,
    rng: np.random.Generator,
    attention: bool = False,
) -> TrialSpec:
    labelled = {
        c: [round(float(x), 6) for x in source.class_tokens[c]]
        for c in data.CLASSES
        if c not in hidden and c in source.class_tokens
    }
    images = [target, distractor] if rng.random() < 0.5 else [distractor, target]
    return TrialSpec(
        images,
        attention=attention,
        target_image=target,
        target_class=target_cls,
        distractor_class=distractor_cls,
        team_id=source.team_id,
        team_sha256=source.team_sha256,
        pca_version=source.pca_version,
        labelled_tokens=labelled,
        token=[round(float(x), 6) for x in token[:2]],
    )


def _attention_trial(
    source: TokenSource,
    hidden: tuple[str, str],
    res: Resources,
    split: str,
    rng: np.random.Generator,
) -> TrialSpec:
    """The unlabelled node sits exactly on a labelled node; the images are that class and one
    from the other group (animal vs vehicle): an obvious answer."""
    shown = [c for c in data.CLASSES if c not in hidden and c in source.class_tokens]
    target_cls = shown[int(rng.integers(len(shown)))]
    other = [c for c in shown if (c in data.VEHICLES) != (target_cls in data.VEHICLES)]
    distractor_cls = other[int(rng.integers(len(other)))]
    target = _random_image(res, split, target_cls, rng)
    distractor = _random_image(res, split, distractor_cls, rng)
    token = source.class_tokens[target_cls]
    return _pair_trial(
        source, hidden, target, distractor, target_cls, distractor_cls, token, rng, attention=True
    )
