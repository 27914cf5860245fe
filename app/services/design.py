"""The counterbalanced design: which classes, pairs, images and tokens each participant's
trials hold.

A participant's trials are a pure function of the study's settings and seed, their group
and their slot in it (0, 1, 2, ... in order of starting, see
``app.services.participation.assignment.next_slot``), so the design can be listed before
anyone starts (``plan``) and re-derived from the seed. They are drawn when the participant
starts (``app.services.start``) and stored whole; a reload shows the same trial.

Nothing a participant sees after a trial may make a later one predictable: game feedback
shows where the target was and its class, and a token participant who reads some maps
confidently knows some answers. So answers are balanced across participants, never
exactly within one (``balanced_levels``): the participants who share a design (same
group, same role pattern or held-out pair) are numbered in order of slot and taken in
blocks of m, m the levels of a variable; trial j of a block gets its own seeded random
permutation of the m levels over the block's members. Within a participant each trial's
level is uniform and independent of every other trial's; every complete block has each
level exactly once per trial index, so the totals of complete blocks balance exactly.

- Caption studies have no answers. They deal the study's classes (permuted once by the
  seed) out as one long cycle, ``trials_per_participant`` consecutive classes per slot:
  any number of consecutive participants of a group sees every class equally often (at
  most one apart), and each participant sees each class at most once more than any other.
- Token studies give each participant ONE held-out pair (the study's pairs, permuted once
  by the seed, rotated over slots; a team trained with a holdout has only its own pair).
  Their maps label every class but that pair, so nothing on their pages shows where a
  class they must interpret lies. The target class (the pair's animal or vehicle) and the
  target's screen position are balanced over the participants of the same pair (blocks of
  two), each by its own stream.
- Game studies give each round a role (the study's, or alternating blocks that even slots
  start as speakers and odd ones as listeners; participants of the same parity share a
  design, so every balance holds per role). The target's screen position is balanced
  over blocks of k. Per role, a team with a held-out pair gets half its rounds (at most
  one apart, alternating over the participants who share the design) showing both of the
  pair's classes ("Out" rounds, placed at random), the others seen classes only ("In"
  rounds). Every picture of a round is equally likely to be the target: in an Out round
  the target is the pair's animal, its vehicle or one of the k - 2 seen pictures (one
  variable of k levels; with k = 2 exactly the paper's Out trial, the pair's classes
  against each other); a seen target's class is balanced over the seen classes (blocks
  of eight, counted over the role's seen targets; all ten for a team trained on every
  class and the baseline). The other pictures are random classes (seen ones, but the
  pair's in an Out round) in random order.

The presentation order and the images are drawn per participant from the same seed.
"""

from __future__ import annotations

import secrets
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from agents import data
from app.models import Condition, Study
from app.services.assets.resources import Resources
from app.services.errors import Invalid, Unavailable

CHECK_WORDS: tuple[str, ...] = ("apple", "river", "piano", "yellow", "window", "candle")
"""Words an attention-check caption trial asks the participant to type."""
SPEAK_SAMPLE = 200
"""Images per class averaged when a team without class_tokens needs a class's token."""
PREVIEW_LABELS = 8
"""Labeled points on the preview's made-up example map (as many as a trial's map)."""

# Independent random streams drawn from one study seed.
_SHARED, _ORDER, _IMAGES, _CHECKS, _PREVIEW, _POSITIONS, _TARGETS, _OUT_TARGETS = range(8)
SPEAKER_ORDER = 8
"""The stream of a paired game's speaker screen orders (app.services.game.pairs)."""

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
    role: str | None = None
    words: list[str] | None = None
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
    roles: tuple[str, ...] = ()
    """Game studies: the participant's role in each round."""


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
    return _cycle(classes, slot * trials, trials, seed)


def _cycle(items: Sequence[str], start: int, count: int, seed: int) -> list[str]:
    """Items ``start ... start + count - 1`` of the endless cycle through the seeded order."""
    order = seeded_order(items, seed)
    return [order[(start + j) % len(order)] for j in range(count)]


def held_out_pair(pairs: Sequence[Pair], slot: int, seed: int) -> Pair:
    """The one pair a slot interprets: the seeded pair order, rotated over slots."""
    order = seeded_order(pairs, seed)
    return order[slot % len(order)]


def balanced_levels(m: int, count: int, unit: int, key: Sequence[int]) -> list[int]:
    """One participant's levels (0 .. m - 1) of one variable at trials 0 .. count - 1:
    balanced across participants, independent within one.

    ``unit`` numbers the participants who share a design (0, 1, 2, ... in order of slot);
    those of block ``unit // m`` share the stream ``(*key, block)``, which draws one random
    permutation of the m levels per trial, and each takes its own member's entry. So every
    complete block has each level exactly once per trial, and a participant's levels are
    independent and uniform: no count of the levels they met tells the next one.
    """
    block, member = divmod(unit, m)
    rng = np.random.default_rng([*key, block])
    return [int(rng.permutation(m)[member]) for _ in range(count)]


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
    """A slot's held-out pair and its non-attention token trials in presentation order.

    The target class and the target's position are balanced over the slots of the same
    pair (``balanced_levels``, blocks of two).
    """
    seed = study_seed(study)
    pair = held_out_pair(pairs, slot, seed)
    # The slots of one pair: those of the same slot % len(pairs) (see held_out_pair).
    shared, unit = slot % len(pairs), slot // len(pairs)
    key = (seed, group, shared)
    trials = study.trials_per_participant
    targets = balanced_levels(2, trials, unit, (*key, _TARGETS))
    places = balanced_levels(2, trials, unit, (*key, _POSITIONS))
    return pair, [
        PairTrial(pair[t], pair[1 - t], target_first=place == 0)
        for t, place in zip(targets, places, strict=True)
    ]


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
        holdout = condition_holdout(cond, res) if study.kind == "game" else None
        for slot in range(slots):
            if study.kind == "game":
                rounds = game_order(study, cond.position, slot, holdout)
                classes = [r.target for r in rounds]
                rows.append(
                    PlanRow(cond.name, slot, holdout, classes, tuple(r.role for r in rounds))
                )
            elif study.kind == "caption":
                rows.append(
                    PlanRow(cond.name, slot, None, caption_order(study, cond.position, slot))
                )
            else:
                pair, planned = token_order(study, cond.position, slot, pairs)
                rows.append(PlanRow(cond.name, slot, pair, [t.target for t in planned]))
    return rows


# --- drawing a participant's trials -----------------------------------------------------


def participant_images(
    study: Study, cond: Condition, slot: int, res: Resources
) -> Callable[[str], str]:
    """The image drawer of one participant slot: the study's split, the slot's own stream."""
    rng = design_rng(study_seed(study), cond.position, slot, _IMAGES)
    return _image_drawer(res, str(study.config["split"]), rng)


def _image_drawer(res: Resources, split: str, rng: np.random.Generator) -> Callable[[str], str]:
    """Draws study pictures (``app.services.assets.pools``) of a class without repeats within a
    participant (until the class runs out)."""
    labels = res.split(split).labels
    # Public pictures get a class no label has, so no class draws them.
    labels = np.where(res.study_pictures(split), labels, -1)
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
    classes = list(study.config["classes"])
    draw = participant_images(study, cond, slot, res)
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

    def labeled(self, hidden: Collection[str]) -> dict[str, list[float]]:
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
    team = condition_team(cond, res)
    tokens = {c: np.asarray(v, dtype=np.float64)[:2] for c, v in (team.class_tokens or {}).items()}
    never_seen = set(team.holdout or ())
    for cls in data.CLASSES:
        if cls not in tokens and cls not in never_seen:
            tokens[cls] = _mean_spoken_token(team, res, cls, study)
    pca = res.features.pca_sha256 if res.features is not None else ""
    speak = not team.class_tokens
    return TokenSource(tokens, team, team.id, team.sha256, str(pca), pairs, speak_target=speak)


def condition_team(cond: Condition, res: Resources) -> Any:
    """The team of a team condition, as it was when the study was created.

    Raises: Invalid for a condition without a team; NotFound when it is not installed;
        Unavailable when its checkpoint changed since.
    """
    if cond.team_id is None:
        raise Invalid(f"condition {cond.name!r} has neither a team nor the baseline")
    return registered_team(res, cond.team_id, cond.team_sha256)


def registered_team(res: Resources, team_id: str, sha256: str | None) -> Any:
    """The installed team ``team_id`` if its checkpoint is still ``sha256``.

    Raises: NotFound when it is not installed; Unavailable when its checkpoint changed.
    """
    team = res.team(team_id)
    if team.sha256 != sha256:
        raise Unavailable(
            f"team {team.id} changed since the study was created (checkpoint {team.sha256[:12]} "
            f"is not {str(sha256)[:12]}); restore it or create a new study"
        )
    return team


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
    draw = participant_images(study, cond, slot, res)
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


# --- reference games --------------------------------------------------------------------

ROLES: tuple[str, str] = ("speaker", "listener")
"""The participant's roles in a game round: they speak (the agent listens), or they listen."""


@dataclass(frozen=True)
class GameRound:
    """A game round's design: the participant's role, the classes shown, where the target is."""

    role: str
    target: str
    distractors: tuple[str, ...]
    """The other pictures' classes, in the order they fill the positions left."""
    target_position: int
    held_out: bool
    """The target's class is one of the team's held-out pair."""

    @property
    def classes(self) -> list[str]:
        """Every picture's class in screen order."""
        shown = list(self.distractors)
        shown.insert(self.target_position, self.target)
        return shown


def condition_holdout(cond: Condition, res: Resources) -> Pair | None:
    """The held-out pair of a condition's team; None for the baseline and all-class teams.

    Raises: NotFound when the condition's team is not installed.
    """
    if cond.team_id is None:  # the baseline; a human group without a fallback team
        return None
    holdout = res.team(cond.team_id).holdout
    return (str(holdout[0]), str(holdout[1])) if holdout is not None else None


def game_roles(study: Study, slot: int) -> list[str]:
    """The participant's role in each round: the study's, or blocks of ``block_rounds``."""
    roles = str(study.config["roles"])
    if roles != "alternate":
        return [roles] * study.trials_per_participant
    block = int(study.config["block_rounds"])
    return [ROLES[(slot + r // block) % 2] for r in range(study.trials_per_participant)]


def _game_unit(study: Study, slot: int) -> tuple[int, int]:
    """(design, unit): which participants share the slot's role pattern (alternating roles:
    the slots of its parity), and the slot's index among them."""
    if str(study.config["roles"]) == "alternate":
        return slot % 2, slot // 2
    return 0, slot


def game_order(study: Study, group: int, slot: int, holdout: Pair | None) -> list[GameRound]:
    """A slot's game rounds in presentation order (see the module docstring)."""
    seed = study_seed(study)
    k = int(study.config["candidates"])
    roles = game_roles(study, slot)
    shared, unit = _game_unit(study, slot)
    key = (seed, group, shared)
    positions = balanced_levels(k, len(roles), unit, (*key, _POSITIONS))
    rng = design_rng(seed, group, slot, _ORDER)
    rounds: dict[int, GameRound] = {}
    for r, role in enumerate(ROLES):
        mine = [i for i, played in enumerate(roles) if played == role]
        shown = _role_rounds(len(mine), unit, (*key, r), holdout, k, rng)
        for i, (target, others) in zip(mine, shown, strict=True):
            held = holdout is not None and target in holdout
            rounds[i] = GameRound(role, target, others, positions[i], held)
    return [rounds[i] for i in range(len(roles))]


def _role_rounds(
    n: int, unit: int, key: tuple[int, ...], holdout: Pair | None, k: int, rng: np.random.Generator
) -> list[tuple[str, tuple[str, ...]]]:
    """(target, distractors) of one role's ``n`` rounds, in playing order."""
    if holdout is None:
        targets = balanced_levels(len(data.CLASSES), n, unit, (*key, _TARGETS))
        return [_shown(data.CLASSES[t], (), data.CLASSES, k, rng) for t in targets]
    seen = [c for c in data.CLASSES if c not in holdout]
    n_out = n // 2 + (n % 2) * (unit % 2)
    out = {int(i) for i in rng.choice(n, size=n_out, replace=False)}
    # Which picture of an Out round is the target: 0 and 1 the pair's classes, else a seen one.
    picks = iter(balanced_levels(k, n_out, unit, (*key, _OUT_TARGETS)))
    # Enough seen targets for every round; the In rounds and the Out rounds that pick a seen
    # picture take them in turn.
    seen_targets = iter(seen[t] for t in balanced_levels(len(seen), n, unit, (*key, _TARGETS)))
    rounds = []
    for j in range(n):
        pick = next(picks) if j in out else None
        if pick is None:
            rounds.append(_shown(next(seen_targets), (), seen, k, rng))
        elif pick < 2:
            rounds.append(_shown(holdout[pick], (holdout[1 - pick],), seen, k, rng))
        else:
            rounds.append(_shown(next(seen_targets), holdout, seen, k, rng))
    return rounds


def _shown(
    target: str, fixed: Sequence[str], pool: Sequence[str], k: int, rng: np.random.Generator
) -> tuple[str, tuple[str, ...]]:
    """A round's target and its k - 1 distractors: ``fixed``, then random classes of
    ``pool`` (never the target), in random order (so where a class sits tells nothing)."""
    others = [c for c in pool if c != target]
    picked = [
        others[int(i)] for i in rng.choice(len(others), size=k - 1 - len(fixed), replace=False)
    ]
    return target, tuple(_shuffled([*fixed, *picked], rng))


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
