"""The counterbalanced design: which classes, pairs, images and tokens each participant's
trials hold.

A participant's trials are a pure function of the study's settings and seed, their group
and their slot in it (0, 1, 2, ... in order of starting, see
``app.services.assignment.next_slot``), so the design can be listed before anyone starts
(``plan``) and re-derived from the seed. They are drawn when the participant starts and
stored whole; a reload shows the same trial.

Balance comes from rotation over slots, not from chance:

- Caption studies deal the study's classes (permuted once by the seed) out as one long
  cycle, ``trials_per_participant`` consecutive classes per slot: any number of
  consecutive participants of a group sees every class equally often (at most one apart),
  and each participant sees each class at most once more than any other.
- Token studies give each participant ONE held-out pair (the study's pairs, permuted once
  by the seed, rotated over slots; a team trained with a holdout has only its own pair).
  Their maps label every class but that pair, so nothing on their pages shows where a
  class they must interpret lies. Target class (the pair's animal or vehicle) and the
  target's screen position are crossed and balanced within each participant (at most one
  apart) and over slots.

The presentation order and the images are drawn per participant from the same seed.
"""

from __future__ import annotations

import secrets
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from agents import data
from app.models import Condition, Study
from app.services.errors import Invalid, Unavailable
from app.services.resources import Resources

CHECK_WORDS: tuple[str, ...] = ("apple", "river", "piano", "yellow", "window", "candle")
"""Words an attention-check caption trial asks the participant to type."""
SPEAK_SAMPLE = 200
"""Images per class averaged when a team without class_tokens needs a class's token."""
PREVIEW_LABELS = 8
"""Labeled points on the preview's made-up example map (as many as a trial's map)."""

# Independent random streams drawn from one study seed.
_SHARED, _ORDER, _IMAGES, _CHECKS, _PREVIEW = range(5)

T = TypeVar("T")
Pair = tuple[str, str]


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


@dataclass(frozen=True)
class PlanRow:
    """One participant slot of the design, as the admin page lists it."""

    group: str
    """The condition's name."""
    slot: int
    """The participant's slot within that group (0 for the first to start)."""
    pair: Pair | None
    """The held-out (animal, vehicle) pair this slot interprets; None for caption studies."""
    classes: list[str]
    """The target class of each non-attention trial, in presentation order."""


@dataclass(frozen=True)
class PairTrial:
    """A token trial's design: which class of the pair is the answer, and where it sits."""

    target: str
    distractor: str
    target_first: bool
    """True when the target is the first of the two pictures."""


def study_seed(study: Study) -> int:
    return int(study.config.get("seed", 0))


def design_rng(seed: int, group: int, slot: int, stream: int) -> np.random.Generator:
    """The random stream ``stream`` of one participant slot of one group."""
    return np.random.default_rng([seed, group, slot, stream])


def seeded_order(items: Sequence[T], seed: int) -> list[T]:
    """``items`` permuted once by the study seed: the same for every group and slot."""
    return _shuffled(list(items), np.random.default_rng([seed, _SHARED]))


def attention_slots(n_trials: int, n_checks: int, rng: np.random.Generator) -> set[int]:
    """Positions of attention checks among ``n_trials + n_checks`` trials (never first)."""
    total = n_trials + n_checks
    if n_checks == 0:
        return set()
    return {int(i) for i in rng.choice(np.arange(1, total), size=n_checks, replace=False)}


# --- the pure design: classes, pairs, targets and positions per slot -------------------


def caption_classes(classes: Sequence[str], trials: int, slot: int, seed: int) -> list[str]:
    """The classes of a slot's non-attention caption trials, before shuffling.

    Slot ``s`` takes items ``s * trials ... s * trials + trials - 1`` of the endless cycle
    through the seeded class order.
    """
    order = seeded_order(classes, seed)
    start = slot * trials
    return [order[(start + j) % len(order)] for j in range(trials)]


def held_out_pair(pairs: Sequence[Pair], slot: int, seed: int) -> Pair:
    """The one pair a slot interprets: the seeded pair order, rotated over slots."""
    order = seeded_order(pairs, seed)
    return order[slot % len(order)]


def pair_trials(pair: Pair, trials: int, slot: int, n_pairs: int) -> list[PairTrial]:
    """A slot's token trials before shuffling: target class and position crossed.

    Trial ``k`` takes the pair's classes in turn (``c0`` at even ``k``) and the target's
    positions in the pattern p, not p, not p, p (p = ``first_at_start``), so every prefix,
    and the whole, is balanced in class, in position and in their combination (at most
    one apart). When ``trials`` is odd one class and one position get the extra trial;
    which alternates over slots: the class so that every run of consecutive slots, and
    every pair's own participants, stay balanced; the position in the pattern 0, 1, 1, 0.
    """
    rotation, index = divmod(slot, n_pairs)
    animal_extra = (rotation + index) % 2 == 0
    first_extra = (slot + slot // 2) % 2 == 0
    # With trials % 4 == 3 the odd trial's position is the opposite of p0's.
    first_at_start = first_extra != (trials % 4 == 3)
    animal, vehicle = pair
    c0, c1 = (animal, vehicle) if animal_extra else (vehicle, animal)
    planned = []
    for k in range(trials):
        target, distractor = (c0, c1) if k % 2 == 0 else (c1, c0)
        flipped = (k % 2) != ((k // 2) % 2)
        planned.append(PairTrial(target, distractor, first_at_start != flipped))
    return planned


def caption_order(study: Study, group: int, slot: int) -> list[str]:
    """A slot's non-attention caption classes in presentation order."""
    seed = study_seed(study)
    classes = caption_classes(
        list(study.config["classes"]), study.trials_per_participant, slot, seed
    )
    return _shuffled(classes, design_rng(seed, group, slot, _ORDER))


def token_order(
    study: Study, group: int, slot: int, pairs: Sequence[Pair]
) -> tuple[Pair, list[PairTrial]]:
    """A slot's held-out pair and its non-attention token trials in presentation order."""
    seed = study_seed(study)
    pair = held_out_pair(pairs, slot, seed)
    planned = pair_trials(pair, study.trials_per_participant, slot, len(pairs))
    return pair, _shuffled(planned, design_rng(seed, group, slot, _ORDER))


def _shuffled(items: list[T], rng: np.random.Generator) -> list[T]:
    return [items[int(i)] for i in rng.permutation(len(items))]


def condition_pairs(study: Study, cond: Condition, res: Resources) -> list[Pair]:
    """The pairs a condition's participants interpret: the study's, or the team's holdout.

    Raises: NotFound when the condition's team is not installed.
    """
    if cond.source == "team" and cond.team_id is not None:
        holdout = res.team(cond.team_id).holdout
        if holdout is not None:
            return [(str(holdout[0]), str(holdout[1]))]
    return [(str(a), str(v)) for a, v in study.config["pairs"]]


def plan(study: Study, res: Resources, slots: int = 12) -> list[PlanRow]:
    """The first ``slots`` participant slots of every group, as they will be drawn.

    Raises: NotFound when a condition's team is not installed.
    """
    rows = []
    for cond in study.conditions:
        pairs = condition_pairs(study, cond, res) if study.kind == "token" else []
        for slot in range(slots):
            if study.kind == "caption":
                rows.append(
                    PlanRow(cond.name, slot, None, caption_order(study, cond.position, slot))
                )
            else:
                pair, planned = token_order(study, cond.position, slot, pairs)
                rows.append(PlanRow(cond.name, slot, pair, [t.target for t in planned]))
    return rows


# --- drawing a participant's trials -----------------------------------------------------


def participant_trials(study: Study, cond: Condition, slot: int, res: Resources) -> list[TrialSpec]:
    """Every trial of the participant in ``slot`` of group ``cond``, in presentation order."""
    if study.kind == "caption":
        return caption_trials(study, cond, slot, res)
    return token_trials(study, cond, slot, res)


def _image_drawer(res: Resources, split: str, rng: np.random.Generator) -> Callable[[str], str]:
    """Draws images of a class without repeats within a participant (until the class runs out)."""
    labels = res.split(split).labels
    # Per class: a permutation of its images, taken from the end; and how many are left.
    # (Kept as numpy arrays: a list of every index of a class cost a participant's start
    # about 2 ms per class shown.)
    pools: dict[str, tuple[np.ndarray, int]] = {}

    def draw(cls: str) -> str:
        order, left = pools.get(cls, (np.empty(0, dtype=np.int64), 0))
        if left == 0:
            (indices,) = np.nonzero(labels == data.CLASSES.index(cls))
            order, left = rng.permutation(indices), len(indices)
        pools[cls] = (order, left - 1)
        return f"{split}-{int(order[left - 1]):05d}"

    return draw


def _with_checks(planned: list[T], n_checks: int, rng: np.random.Generator) -> list[T | None]:
    """The planned trials with None at the attention checks' positions."""
    checks = attention_slots(len(planned), n_checks, rng)
    queue = iter(planned)
    return [None if i in checks else next(queue) for i in range(len(planned) + n_checks)]


# --- caption collection ------------------------------------------------------------------


def caption_trials(study: Study, cond: Condition, slot: int, res: Resources) -> list[TrialSpec]:
    """The slot's balanced classes in its own order, plus attention checks."""
    seed = study_seed(study)
    split = str(study.config["split"])
    classes = list(study.config["classes"])
    draw = _image_drawer(res, split, design_rng(seed, cond.position, slot, _IMAGES))
    rng = design_rng(seed, cond.position, slot, _CHECKS)
    trials: list[TrialSpec] = []
    for cls in _with_checks(caption_order(study, cond.position, slot), study.attention_checks, rng):
        if cls is None:
            check = classes[int(rng.integers(len(classes)))]
            word = CHECK_WORDS[int(rng.integers(len(CHECK_WORDS)))]
            trials.append(
                TrialSpec([draw(check)], attention=True, target_class=check, check_word=word)
            )
        else:
            trials.append(TrialSpec([draw(cls)], target_class=cls))
    return trials


# --- token interpretation ----------------------------------------------------------------


@dataclass(frozen=True)
class TokenSource:
    """Where a condition's tokens come from, resolved once per participant."""

    class_tokens: dict[str, np.ndarray]  # class -> (2,), the labeled nodes' positions
    team: Any | None
    team_id: str | None
    team_sha256: str | None
    pca_version: str
    pairs: list[Pair]
    speak_target: bool = False
    """True when the team has no per-class tokens: its speaker talks about the target image."""

    def target_token(self, res: Resources, cls: str, image_id: str) -> np.ndarray:
        """The unlabelled token: the class's token, or the team speaking about the image."""
        if not self.speak_target and cls in self.class_tokens:
            return self.class_tokens[cls]
        assert self.team is not None
        spoken = self.team.speak(res.image_features([image_id]))  # (1, comm_dim)
        return np.asarray(spoken, dtype=np.float64)[0, :2]

    def labeled(self, hidden: Pair) -> dict[str, list[float]]:
        """The labeled nodes of a map for a participant who interprets ``hidden``."""
        return {
            c: _rounded(self.class_tokens[c])
            for c in data.CLASSES
            if c not in hidden and c in self.class_tokens
        }


def token_source(study: Study, cond: Condition, res: Resources) -> TokenSource:
    """Resolve a condition into per-class tokens (the baseline or a registered team)."""
    pairs = condition_pairs(study, cond, res)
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


def _rounded(vector: Sequence[float] | np.ndarray) -> list[float]:
    return [round(float(x), 6) for x in vector[:2]]


def token_trials(study: Study, cond: Condition, slot: int, res: Resources) -> list[TrialSpec]:
    """The slot's held-out pair, target classes and positions as planned, plus attention
    checks; every map labels all classes but the held-out pair."""
    source = token_source(study, cond, res)
    seed = study_seed(study)
    pair, planned = token_order(study, cond.position, slot, source.pairs)
    labeled = source.labeled(pair)
    draw = _image_drawer(
        res, str(study.config["split"]), design_rng(seed, cond.position, slot, _IMAGES)
    )
    rng = design_rng(seed, cond.position, slot, _CHECKS)
    first_check = bool(rng.integers(2))
    trials = []
    for planned_trial in _with_checks(planned, study.attention_checks, rng):
        if planned_trial is None:
            check = _attention_pair(labeled, rng, target_first=first_check)
            first_check = not first_check
            trials.append(_token_spec(source, labeled, check, draw, res, attention=True))
        else:
            trials.append(_token_spec(source, labeled, planned_trial, draw, res))
    return trials


def _attention_pair(
    labeled: dict[str, list[float]], rng: np.random.Generator, target_first: bool
) -> PairTrial:
    """A labeled class and one of the other group (animal vs vehicle), both labeled on the
    map: the "?" will sit exactly on the target's point, an obvious answer."""
    shown = list(labeled)
    target = shown[int(rng.integers(len(shown)))]
    other = [c for c in shown if (c in data.VEHICLES) != (target in data.VEHICLES)]
    if not other:
        raise Invalid("an attention check needs labeled animals and vehicles on the map")
    return PairTrial(target, other[int(rng.integers(len(other)))], target_first)


def _token_spec(
    source: TokenSource,
    labeled: dict[str, list[float]],
    planned: PairTrial,
    draw: Callable[[str], str],
    res: Resources,
    attention: bool = False,
) -> TrialSpec:
    target, distractor = draw(planned.target), draw(planned.distractor)
    if attention:
        token = labeled[planned.target]
    else:
        token = _rounded(source.target_token(res, planned.target, target))
    return TrialSpec(
        [target, distractor] if planned.target_first else [distractor, target],
        attention=attention,
        target_image=target,
        target_class=planned.target,
        distractor_class=planned.distractor,
        team_id=source.team_id,
        team_sha256=source.team_sha256,
        pca_version=source.pca_version,
        labelled_tokens=labeled,
        token=token,
    )


# --- the MTurk preview ---------------------------------------------------------------------


def preview_map(study: Study) -> tuple[dict[str, list[float]], list[float]]:
    """A made-up example map for the preview page: classes at random positions (seeded by
    the study), so it matches no map of the study and nothing read from it helps in a trial.

    Returns: (labeled, token) for ``plot.communication_plot``.
    """
    rng = np.random.default_rng([study_seed(study), study.id, _PREVIEW])
    chosen = set(rng.choice(len(data.CLASSES), size=PREVIEW_LABELS, replace=False).tolist())
    labeled = {
        c: _rounded(rng.uniform(-1, 1, 2)) for i, c in enumerate(data.CLASSES) if i in chosen
    }
    return labeled, _rounded(rng.uniform(-1, 1, 2))
